"""Ray marching into packed samples, ray-box intersection, occupancy-grid kernels (torch ops).

None of these ops is differentiable: they return tensors that do not require grad. Sample
positions come from ``t_starts``/``t_ends``; gradients flow through the field evaluated there.

``march_rays`` requires unit directions (|d| within 1e-3 of 1), so ``t`` is the distance from the
origin and sample points are ``o + t * d``. It builds the packed layout of DESIGN.md in three
steps: a count launch (samples per ray, capped), an exclusive scan (``wp.utils.array_scan``) into
first indices, and a fill launch. On the CPU, rays are interleaved over two Python threads (ray
2i on one, 2i+1 on the other, which balances image-coherent rays) from ``SPLIT_MIN_RAYS`` rays on:
each thread writes only its own rays' counts and samples, so the split is race-free.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import NamedTuple

import torch
import warp as wp

from warpnerf import _checks, _wp
from warpnerf.kernels import march as _march_k
from warpnerf.kernels import occupancy as _occupancy_k

#: Split a CPU march over two Python threads from this many rays on (0 disables the split).
SPLIT_MIN_RAYS = 512 if (os.cpu_count() or 1) >= 2 else 0
#: Largest number of steps across the box (keeps lattice indices exact in float32).
MAX_STEPS = 1 << 24
#: How far from 1 a direction's norm may be.
UNIT_TOLERANCE = 1e-3
#: log2 of the cells per side of the coarse blocks empty space is skipped by (two levels).
COARSE_SHIFT = 2
DEFAULT_AABB = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)


class PackedSamples(NamedTuple):
    """Samples of many rays in the packed layout (DESIGN.md)."""

    ray_indices: torch.Tensor  #: [S] int32, sorted: the ray of each sample
    t_starts: torch.Tensor  #: [S] start of each sample interval along its ray
    t_ends: torch.Tensor  #: [S] end of each sample interval (> t_starts)
    packed_info: torch.Tensor  #: [R, 2] int32: (first sample, count) per ray


def _launch(kernel, dim, inputs: list, device: torch.device | str) -> None:
    """Launch a kernel on the Warp device of a torch device (nothing for an empty launch)."""
    if (dim if isinstance(dim, int) else min(dim)) > 0:
        _wp.init()
        wp.launch(kernel, dim=dim, inputs=inputs, device=_wp.wp_device(device), record_tape=False)


def parse_aabb(aabb) -> tuple[float, ...]:
    """The box as six floats (x0, y0, z0, x1, y1, z1), checked: finite and min < max per axis."""
    if isinstance(aabb, torch.Tensor):
        _checks.check_tensor("aabb", aabb, shape=[6], dtypes=_checks.FLOATS, finite=True)
        aabb = aabb.tolist()
    if not isinstance(aabb, Sequence) or len(aabb) != 6:
        raise ValueError(f"aabb must be 6 numbers (x0, y0, z0, x1, y1, z1), got {aabb!r}")
    box = tuple(_checks.check_float(f"aabb[{i}]", v) for i, v in enumerate(aabb))
    if any(box[i] >= box[i + 3] for i in range(3)):
        raise ValueError(f"aabb must have min < max on every axis, got {box}")
    return box


def _rays(origins, directions) -> tuple[torch.dtype, torch.device]:
    _checks.check_tensor("origins", origins, shape=[None, 3], dtypes=_checks.FLOATS, finite=True)
    shape, dtypes = [origins.shape[0], 3], [origins.dtype]
    _checks.check_tensor(
        "directions", directions, shape=shape, dtypes=dtypes, device=origins.device
    )
    _checks.check_tensor("directions", directions, finite=True)
    return origins.dtype, origins.device


def _wp_types(dtype: torch.dtype):
    return (wp.vec3f, wp.float32) if dtype == torch.float32 else (wp.vec3d, wp.float64)


def ray_aabb_intersect(
    origins: torch.Tensor,
    directions: torch.Tensor,
    aabb=DEFAULT_AABB,
    near: float = 0.0,
    far: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Slab-method intersection of rays with an axis-aligned box (not differentiable).

    Zero direction components (rays parallel to a face) and origins inside the box are handled;
    the interval is clamped to [near, far], so a ray starting inside begins at ``near``.

    Args:
        origins: [N, 3] float32/float64 ray origins.
        directions: [N, 3] ray directions, same dtype (any nonzero length; t is in its units).
        aabb: the box (x0, y0, z0, x1, y1, z1): a sequence or a [6] tensor.
        near: lower clamp of t (>= 0).
        far: upper clamp of t (> near), or None for no clamp.

    Returns:
        t_near [N], t_far [N] (both 0 for rays that miss), hit [N] bool (t_near < t_far).
    """
    dtype, device = _rays(origins, directions)
    box = parse_aabb(aabb)
    near, far = _near_far(near, far)
    vec, scal = _wp_types(dtype)
    n = origins.shape[0]
    t_near = torch.empty(n, dtype=dtype, device=device)
    t_far = torch.empty(n, dtype=dtype, device=device)
    hit = torch.empty(n, dtype=torch.uint8, device=device)
    inputs = [_wp.to_wp(origins, vec), _wp.to_wp(directions, vec), vec(*box[:3]), vec(*box[3:])]
    inputs += [scal(near), scal(far), _wp.to_wp(t_near), _wp.to_wp(t_far), _wp.to_wp(hit)]
    _launch(_march_k.ray_aabb_kernel, n, inputs, device)
    return t_near, t_far, hit.view(torch.bool)


def _near_far(near, far) -> tuple[float, float]:
    near = _checks.check_float("near", near, low=0.0)
    if far is None:
        return near, math.inf
    far = _checks.check_float("far", far)
    if far <= near:
        raise ValueError(f"far must be > near ({near}), got {far}")
    return near, far


def _check_march(origins, directions, occupancy, aabb, step_size, cone_angle, max_step_size):
    """Validate march_rays' inputs; returns (box, occupancy as contiguous uint8, max step)."""
    _rays(origins, directions)
    if origins.shape[0]:
        err = float((torch.linalg.vector_norm(directions, dim=1) - 1.0).abs().max())
        if err > UNIT_TOLERANCE:
            raise ValueError(f"directions must be unit vectors (|d| within {UNIT_TOLERANCE} of 1)")
    _checks.check_tensor("occupancy", occupancy, dtypes=[torch.uint8, torch.bool])
    if occupancy.dim() != 3 or min(occupancy.shape) < 1:
        raise ValueError(
            f"occupancy must have shape [X, Y, Z] (each >= 1), got {list(occupancy.shape)}"
        )
    _checks.check_same_device(origins=origins, occupancy=occupancy)
    box = parse_aabb(aabb)
    step = _checks.check_float("step_size", step_size, positive=True)
    diagonal = math.dist(box[:3], box[3:])
    if diagonal / step > MAX_STEPS:
        raise ValueError(f"step_size must be >= box diagonal / 2^24 = {diagonal / MAX_STEPS:.3g}")
    _checks.check_float("cone_angle", cone_angle, low=0.0)
    step_max = 1e10 if max_step_size is None else max_step_size
    _checks.check_float("max_step_size", step_max, low=step)
    occ = occupancy.contiguous()
    return box, (occ.view(torch.uint8) if occ.dtype == torch.bool else occ), step_max


def march_rays(
    origins: torch.Tensor,
    directions: torch.Tensor,
    occupancy: torch.Tensor,
    aabb=DEFAULT_AABB,
    step_size: float = 2 * math.sqrt(3) / 1024,
    *,
    cone_angle: float = 0.0,
    max_step_size: float | None = None,
    max_samples: int = 1024,
    near: float = 0.0,
    far: float | None = None,
) -> PackedSamples:
    """March rays through the occupied cells of a grid into packed samples (not differentiable).

    Intervals follow the lattice ``t_near + k * step_size`` (or cone steps ``dt = clamp(t *
    cone_angle, step_size, max_step_size)`` when ``cone_angle > 0``), the last one clipped to
    ``t_far``; an interval is a sample when its midpoint lies in a cell whose mask is nonzero.
    Empty cells are skipped without changing the result. Rays that miss the box get no samples.

    Args:
        origins: [R, 3] float32/float64 ray origins.
        directions: [R, 3] unit directions, same dtype and device.
        occupancy: [X, Y, Z] uint8 or bool mask; cell (i, j, k) covers
            ``aabb_min + ([i, j, k] + [0, 1)^3) * (aabb_max - aabb_min) / [X, Y, Z]``.
        aabb: the box (x0, y0, z0, x1, y1, z1) the grid covers.
        step_size: the fixed step (> 0), and the smallest step with cone stepping.
        cone_angle: >= 0; 0 for a fixed step.
        max_step_size: the largest cone step (>= step_size); None for no bound.
        max_samples: >= 1; each ray keeps its first ``max_samples`` samples.
        near: lower clamp of t (>= 0).
        far: upper clamp of t (> near), or None.

    Returns:
        PackedSamples: t_starts/t_ends in the dtype of ``origins``, on its device.
    """
    box, occ, step_max = _check_march(
        origins, directions, occupancy, aabb, step_size, cone_angle, max_step_size
    )
    _checks.check_int("max_samples", max_samples, low=1, high=2**31 - 1)
    near, far = _near_far(near, far)
    n, dtype, device = origins.shape[0], origins.dtype, origins.device
    steps = math.dist(box[:3], box[3:]) / step_size + 2
    if n * min(max_samples, steps) >= 2**31:
        raise ValueError("too many possible samples for int32 indices: march fewer rays at once")
    counts = torch.empty(n, dtype=torch.int32, device=device)
    offsets = torch.empty(n, dtype=torch.int32, device=device)
    if n == 0:
        empty = torch.empty(0, dtype=dtype, device=device)
        return PackedSamples(
            counts.clone(), empty, empty.clone(), torch.stack([offsets, counts], 1)
        )
    vec, scal = _wp_types(dtype)
    lo = torch.tensor(box[:3], dtype=dtype).tolist()
    hi = torch.tensor(box[3:], dtype=dtype).tolist()
    res = occ.shape
    scale = [res[a] / (hi[a] - lo[a]) for a in range(3)]
    cell = [(hi[a] - lo[a]) / res[a] for a in range(3)]
    dev = _wp.wp_device(device)
    _wp.init()
    coarse = _coarse_mask(occ, COARSE_SHIFT)  # blocks of 4^3 cells, then of 16^3
    coarse2 = _coarse_mask(coarse, COARSE_SHIFT)
    params = [_wp.to_wp(origins, vec), _wp.to_wp(directions, vec), _wp.to_wp(occ)]
    params += [_wp.to_wp(coarse), _wp.to_wp(coarse2), COARSE_SHIFT]
    params += [vec(*lo), vec(*hi), vec(*scale), vec(*cell), scal(near), scal(far)]
    params += [scal(step_size), scal(cone_angle), scal(step_max), max_samples]
    counts_wp, offsets_wp = _wp.to_wp(counts), _wp.to_wp(offsets)
    resume = [wp.empty(n, dtype=wp.int32, device=dev), wp.empty(n, dtype=scal, device=dev)]
    none_i = wp.empty(0, dtype=wp.int32, device=dev)
    none_t = wp.empty(0, dtype=scal, device=dev)
    _launch_split(n, dev, params, [0, offsets_wp, counts_wp, *resume, none_i, none_t, none_t])
    wp.utils.array_scan(counts_wp, offsets_wp, inclusive=False)
    total = int(offsets[-1]) + int(counts[-1])
    ray_indices = torch.empty(total, dtype=torch.int32, device=device)
    t_starts = torch.empty(total, dtype=dtype, device=device)
    t_ends = torch.empty(total, dtype=dtype, device=device)
    if total:
        outs = [_wp.to_wp(ray_indices), _wp.to_wp(t_starts), _wp.to_wp(t_ends)]
        _launch_split(n, dev, params, [1, offsets_wp, counts_wp, *resume, *outs])
    return PackedSamples(ray_indices, t_starts, t_ends, torch.stack([offsets, counts], 1))


def _coarse_mask(occupancy: torch.Tensor, shift: int) -> torch.Tensor:
    """[ceil(X/b), ceil(Y/b), ceil(Z/b)] uint8, b = 2^shift: 1 where a block has an occupied cell.

    ``occupancy`` must be a contiguous uint8 [X, Y, Z] tensor (march_rays' checked mask).
    """
    shape = [-(-size >> shift) for size in occupancy.shape]
    coarse = torch.empty(shape, dtype=torch.uint8, device=occupancy.device)
    inputs = [_wp.to_wp(occupancy), shift, _wp.to_wp(coarse)]
    _launch(_march_k.coarse_kernel, shape, inputs, occupancy.device)
    return coarse


def _launch_split(n: int, device: str, params: list, tail: list) -> None:
    """Launch march_kernel over n rays: interleaved over two threads on a large CPU launch."""
    kernel = _march_k.march_kernel
    if device != "cpu" or SPLIT_MIN_RAYS <= 0 or n < SPLIT_MIN_RAYS:
        _launch(kernel, n, [*params, 0, 1, *tail], device)
        return
    _wp.load_module(_march_k, device)
    _wp.run_parallel(
        [
            lambda: _launch(kernel, n - n // 2, [*params, 0, 2, *tail], device),
            lambda: _launch(kernel, n // 2, [*params, 1, 2, *tail], device),
        ]
    )


def _cells(name: str, cells: torch.Tensor, n_cells: int) -> None:
    _checks.check_tensor(name, cells, shape=[None], dtypes=[torch.int32])
    if cells.numel() and (int(cells.min()) < 0 or int(cells.max()) >= n_cells):
        raise ValueError(f"{name} must be cell indices in [0, {n_cells - 1}]")


def occupancy_cell_points(
    cells: torch.Tensor, jitter: torch.Tensor, aabb, resolution: int
) -> torch.Tensor:
    """World points ``aabb_min + (ijk + jitter) * cell_size`` of cells of an R^3 grid.

    Args:
        cells: [M] int32 flat cell indices ``(i * R + j) * R + k``.
        jitter: [M, 3] float32 offsets inside the cell, in [0, 1).
        aabb: the grid's box (x0, y0, z0, x1, y1, z1).
        resolution: R >= 1.

    Returns:
        [M, 3] float32 points.
    """
    res = _checks.check_int("resolution", resolution, low=1, high=1024)
    _cells("cells", cells, res**3)
    _checks.check_tensor("jitter", jitter, shape=[cells.shape[0], 3], dtypes=[torch.float32])
    _checks.check_same_device(cells=cells, jitter=jitter)
    box = parse_aabb(aabb)
    lo = torch.tensor(box[:3], dtype=torch.float32).tolist()
    hi = torch.tensor(box[3:], dtype=torch.float32).tolist()
    size = wp.vec3f(*[(hi[a] - lo[a]) / res for a in range(3)])
    points = torch.empty(cells.shape[0], 3, dtype=torch.float32, device=cells.device)
    inputs = [_wp.to_wp(cells), _wp.to_wp(jitter, wp.vec3f), wp.vec3f(*lo), size, res]
    inputs.append(_wp.to_wp(points, wp.vec3f))
    _launch(_occupancy_k.cell_points_kernel, cells.shape[0], inputs, cells.device)
    return points


def occupancy_ema_update_(
    density: torch.Tensor, cells: torch.Tensor, sigma: torch.Tensor, decay: float
) -> None:
    """In place: ``density[c] = max(density[c] * decay, sigma)`` for each chosen cell c.

    Args:
        density: [N] float32 per-cell densities (modified).
        cells: [M] int32, strictly increasing (hence distinct: no two threads write one cell).
        sigma: [M] float32 finite densities measured in those cells.
        decay: in [0, 1].
    """
    _checks.check_tensor("density", density, shape=[None], dtypes=[torch.float32])
    if not density.is_contiguous():
        raise ValueError("density must be contiguous (it is updated in place)")
    _cells("cells", cells, density.shape[0])
    if cells.numel() > 1 and not bool((cells[1:] > cells[:-1]).all()):
        raise ValueError("cells must be strictly increasing (distinct cells, one write each)")
    _checks.check_tensor(
        "sigma", sigma, shape=[cells.shape[0]], dtypes=[torch.float32], finite=True
    )
    _checks.check_same_device(density=density, cells=cells, sigma=sigma)
    decay = _checks.check_float("decay", decay, low=0.0, high=1.0)
    inputs = [_wp.to_wp(cells), _wp.to_wp(sigma), decay, _wp.to_wp(density)]
    _launch(_occupancy_k.ema_kernel, cells.shape[0], inputs, density.device)


def occupancy_binarize(density: torch.Tensor, threshold: float) -> torch.Tensor:
    """The mask ``density > threshold`` as uint8 (1 = occupied), same shape as ``density``."""
    _checks.check_tensor("density", density, dtypes=[torch.float32])
    threshold = _checks.check_float("threshold", threshold)
    flat = density.contiguous().view(-1)
    mask = torch.empty(flat.shape, dtype=torch.uint8, device=density.device)
    inputs = [_wp.to_wp(flat), threshold, _wp.to_wp(mask)]
    _launch(_occupancy_k.binarize_kernel, flat.shape[0], inputs, density.device)
    return mask.view(density.shape)
