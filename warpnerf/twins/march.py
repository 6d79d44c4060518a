"""Plain torch twin of ``warpnerf.kernels.march``: ray-box intersection and ray marching.

The arithmetic is the kernels' operation for operation (see that module's docstring), so the
samples agree bit for bit. Marching is written the obvious way: with a fixed step, every lattice
interval of every ray is built at once ([rays, steps] tensors, in chunks of rays), its midpoint is
looked up in the mask, and the first ``max_samples`` kept intervals of each ray survive; with cone
stepping, a loop over steps runs vectorised across rays. There is no empty-space skipping (in the
kernels it is an optimisation that does not change the result). Not differentiable.
"""

from __future__ import annotations

import torch


def _slab_fold(o, d, inv_d, lo, hi, t_in, t_out):
    """Fold one axis' slab [lo, hi] into (t_in, t_out); all [N] tensors (lo, hi scalars)."""
    inf = torch.full_like(t_in, float("inf"))
    inside = (o >= lo) & (o <= hi)
    t1 = (lo - o) * inv_d
    t2 = (hi - o) * inv_d
    parallel = d == 0
    new_in = torch.where(
        parallel, torch.where(inside, t_in, inf), torch.maximum(t_in, torch.minimum(t1, t2))
    )
    new_out = torch.where(
        parallel, torch.where(inside, t_out, -inf), torch.minimum(t_out, torch.maximum(t1, t2))
    )
    return new_in, new_out


def _ray_box(origins, directions, lo, hi, near, far):
    """Unclamped-by-hit entry/exit of rays [N, 3] through [lo, hi] (tensors [3]), in [near, far]."""
    n = origins.shape[0]
    inv_d = torch.where(directions != 0, 1.0 / directions, torch.zeros_like(directions))
    t_in = torch.full((n,), near, dtype=origins.dtype, device=origins.device)
    t_out = torch.full((n,), far, dtype=origins.dtype, device=origins.device)
    for a in range(3):
        o, d, v = origins[:, a], directions[:, a], inv_d[:, a]
        t_in, t_out = _slab_fold(o, d, v, lo[a], hi[a], t_in, t_out)
    return t_in, t_out


def ray_aabb_intersect(
    origins: torch.Tensor,
    directions: torch.Tensor,
    aabb: torch.Tensor,
    near: float = 0.0,
    far: float = float("inf"),
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab-method intersection of rays with a box.

    Args:
        origins: [N, 3] ray origins.
        directions: [N, 3] ray directions (need not be unit here).
        aabb: [6] (x0, y0, z0, x1, y1, z1), same dtype as ``origins``.
        near: lower clamp of t.
        far: upper clamp of t.

    Returns:
        t_near [N], t_far [N] (0 and 0 for a miss), hit [N] bool (``t_near < t_far``).
    """
    t_in, t_out = _ray_box(origins, directions, aabb[:3], aabb[3:], near, far)
    hit = t_in < t_out
    zero = torch.zeros_like(t_in)
    return torch.where(hit, t_in, zero), torch.where(hit, t_out, zero), hit


def _occupied(origins, directions, t_mid, lo, scale, occupancy):
    """Whether o + d * t_mid ([N, K] midpoints) lies in an occupied cell; [N, K] bool."""
    p = origins[:, None, :] + directions[:, None, :] * t_mid[..., None]
    idx = torch.floor((p - lo) * scale).to(torch.int64)
    nx, ny, nz = occupancy.shape
    ix = idx[..., 0].clamp(0, nx - 1)
    iy = idx[..., 1].clamp(0, ny - 1)
    iz = idx[..., 2].clamp(0, nz - 1)
    return occupancy.reshape(-1)[(ix * ny + iy) * nz + iz] != 0


def _fixed_intervals(origins, directions, t_lo, t_hi, step, occ_args):
    """All lattice intervals [N, K] (t0, t1) of rays and whether each is kept (before the cap)."""
    hit = t_lo < t_hi
    span = torch.where(hit, (t_hi - t_lo) / step, torch.zeros_like(t_lo))
    k_max = int(span.max()) + 2 if span.numel() else 1
    k = torch.arange(k_max, dtype=origins.dtype, device=origins.device)
    t0 = t_lo[:, None] + k[None, :] * step
    t1 = torch.minimum(t_lo[:, None] + (k + 1)[None, :] * step, t_hi[:, None])
    valid = hit[:, None] & (t0 < t_hi[:, None]) & (t1 > t0)
    keep = valid & _occupied(origins, directions, (t0 + t1) * 0.5, *occ_args)
    return t0, t1, keep


def _cone_intervals(origins, directions, t_lo, t_hi, step, cone, step_max, cap, occ_args):
    """Cone-stepped intervals, one loop iteration per step for all rays at once."""
    t0 = t_lo.clone()
    active = t_lo < t_hi
    kept = torch.zeros_like(t_lo, dtype=torch.int64)
    starts, ends, keeps = [], [], []
    while bool(active.any()):
        t_next = t0 + torch.clamp(t0 * cone, step, step_max)
        active = active & (t0 < t_hi) & (t_next > t0) & (kept < cap)
        t1 = torch.minimum(t_next, t_hi)
        keep = active & _occupied(origins, directions, ((t0 + t1) * 0.5)[:, None], *occ_args)[:, 0]
        starts.append(t0)
        ends.append(t1)
        keeps.append(keep)
        kept = kept + keep
        t0 = torch.where(active, t_next, t0)
    if not starts:
        empty = t_lo[:, None][:, :0]
        return empty, empty, empty.to(torch.bool)
    return torch.stack(starts, 1), torch.stack(ends, 1), torch.stack(keeps, 1)


def march_rays(
    origins: torch.Tensor,
    directions: torch.Tensor,
    occupancy: torch.Tensor,
    aabb: torch.Tensor,
    step_size: float,
    *,
    cone_angle: float = 0.0,
    max_step_size: float = 1e10,
    max_samples: int = 1024,
    near: float = 0.0,
    far: float = float("inf"),
    chunk: int = 1024,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """March rays through an occupancy mask (no checks; see ``warpnerf.ops.marching``).

    Args:
        origins: [N, 3] float ray origins.
        directions: [N, 3] unit directions, same dtype.
        occupancy: [X, Y, Z] uint8/bool mask over the box.
        aabb: [6] box (x0, y0, z0, x1, y1, z1), same dtype as ``origins``.
        step_size: the fixed step, and the smallest step with cone stepping.
        cone_angle: 0 for a fixed step, else dt = clamp(t * cone_angle, step_size, max_step_size).
        max_step_size: the largest cone step.
        max_samples: keep the first ``max_samples`` samples of each ray.
        near: lower clamp of t.
        far: upper clamp of t.
        chunk: rays per vectorised block (memory bound only).

    Returns:
        ray_indices [S] int32, t_starts [S], t_ends [S], packed_info [N, 2] int32.
    """
    dt = origins.dtype
    lo, hi = aabb[:3], aabb[3:]
    res = torch.tensor(occupancy.shape, dtype=torch.float64)
    scale = (res / (hi.double() - lo.double()).cpu()).to(dtype=dt, device=origins.device)
    occ_args = (lo, scale, occupancy)
    step, cone = torch.tensor(step_size, dtype=dt), torch.tensor(cone_angle, dtype=dt)
    step_max = torch.tensor(max_step_size, dtype=dt)
    ray_ids, starts, ends, counts = [], [], [], []
    for first in range(0, origins.shape[0], chunk):
        o, d = origins[first : first + chunk], directions[first : first + chunk]
        t_lo, t_hi = _ray_box(o, d, lo, hi, near, far)
        if cone_angle > 0:
            t0, t1, keep = _cone_intervals(
                o, d, t_lo, t_hi, step, cone, step_max, max_samples, occ_args
            )
        else:
            t0, t1, keep = _fixed_intervals(o, d, t_lo, t_hi, step, occ_args)
        keep = keep & (torch.cumsum(keep, 1) <= max_samples)
        ray_ids.append(torch.nonzero(keep)[:, 0].to(torch.int32) + first)
        starts.append(t0[keep])
        ends.append(t1[keep])
        counts.append(keep.sum(1).to(torch.int32))
    if not counts:
        empty = origins.new_zeros((0,))
        info = torch.zeros((0, 2), dtype=torch.int32, device=origins.device)
        return empty.to(torch.int32), empty, empty.clone(), info
    count = torch.cat(counts)
    first_ids = (torch.cumsum(count, 0) - count).to(torch.int32)
    return (
        torch.cat(ray_ids),
        torch.cat(starts),
        torch.cat(ends),
        torch.stack([first_ids, count], 1),
    )
