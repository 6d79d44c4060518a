"""Plain torch twins of ``warpnerf.kernels.proposal`` and a direct interlevel loss.

Same arithmetic as the kernels (see that module's docstring): the CDF is ``torch.cumsum``
(float64 accumulation, float32 results on the CPU, as the kernel does it), the bin search is
``torch.searchsorted``, so the edges agree bit for bit. ``interlevel_loss_direct`` computes the
Mip-NeRF 360 envelope by testing every pair of intervals for overlap, O(K M) per ray: a
reference that shares no code with the searchsorted/merge path.
"""

from __future__ import annotations

import torch

from warpnerf.packing import packed_to_padded


def resample(
    t_starts: torch.Tensor,
    t_ends: torch.Tensor,
    weights: torch.Tensor,
    packed_info: torch.Tensor,
    num_edges: int,
    padding: float = 0.0,
    jitter: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse-CDF edges of packed bins (the kernel's twin; float32).

    Returns:
        edges [E] (K per ray with bins, rays in order), edge_info [R, 2] int32 (offset, count).
    """
    counts = packed_info[:, 1].long()
    k = num_edges
    out_counts = torch.where(counts > 0, k, 0)
    out_offsets = torch.cumsum(out_counts, 0) - out_counts
    info = torch.stack([out_offsets, out_counts], 1).to(torch.int32)
    hit = torch.nonzero(counts > 0).squeeze(1)
    if hit.numel() == 0:
        return torch.empty(0, dtype=torch.float32, device=t_starts.device), info
    ts, mask = packed_to_padded(t_starts, packed_info)
    te, _ = packed_to_padded(t_ends, packed_info)
    w, _ = packed_to_padded(weights, packed_info)
    ts, te, w, mask = ts[hit], te[hit], w[hit], mask[hit]
    n = counts[hit]
    pad = torch.tensor(padding, dtype=torch.float32)
    mass = torch.where(mask, w.clamp_min(0.0) + pad, torch.zeros_like(w))
    cdf = torch.cumsum(mass, 1)
    total = cdf.gather(1, (n - 1)[:, None])
    empty = total[:, 0] == 0
    if bool(empty.any()):
        widths = torch.where(mask, te - ts, torch.zeros_like(ts))
        cdf = torch.where(empty[:, None], torch.cumsum(widths, 1), cdf)
        total = cdf.gather(1, (n - 1)[:, None])
    steps = torch.arange(k, dtype=torch.float32, device=ts.device)
    if jitter is None:
        j = torch.full((hit.numel(), k), 0.5, dtype=torch.float32, device=ts.device)
    else:
        j = jitter.view(hit.numel(), k)
    u = (steps + j) / torch.tensor(float(k), dtype=torch.float32)
    y = u * total
    idx = torch.searchsorted(cdf, y, right=True)
    idx = torch.minimum(idx, (n - 1)[:, None])
    c_cur = cdf.gather(1, idx)
    c_prev = torch.where(idx > 0, cdf.gather(1, (idx - 1).clamp_min(0)), torch.zeros_like(c_cur))
    denom = c_cur - c_prev
    safe = torch.where(denom > 0, denom, torch.ones_like(denom))
    f = torch.where(denom > 0, ((y - c_prev) / safe).clamp(0.0, 1.0), torch.zeros_like(denom))
    t0 = ts.gather(1, idx)
    t1 = te.gather(1, idx)
    edges = t0 + f * (t1 - t0)
    return edges.reshape(-1), info


def envelope_indices(
    t_edges: torch.Tensor, env_edges: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """lo, hi [R, K] int32 of the kernel (``searchsorted`` on each ray's sorted edges)."""
    lo = torch.searchsorted(env_edges[:, 1:].contiguous(), t_edges[:, :-1].contiguous(), right=True)
    hi = torch.searchsorted(env_edges[:, :-1].contiguous(), t_edges[:, 1:].contiguous())
    return lo.to(torch.int32), hi.to(torch.int32)


def interlevel_loss_direct(
    t_edges: torch.Tensor,
    weights: torch.Tensor,
    env_edges: torch.Tensor,
    env_weights: torch.Tensor,
    eps: float = 1e-7,
) -> torch.Tensor:
    """Mean over rays of ``sum_j max(w_j - bound_j, 0)^2 / (w_j + eps)``, all pairs tested.

    Args:
        t_edges: [R, K + 1] sorted edges of the target intervals; weights [R, K].
        env_edges: [R, M + 1] sorted edges of the proposal intervals; env_weights [R, M].
    """
    t0, t1 = t_edges[:, :-1, None], t_edges[:, 1:, None]
    e0, e1 = env_edges[:, None, :-1], env_edges[:, None, 1:]
    overlap = (e1 > t0) & (e0 < t1)  # [R, K, M]
    bound = (overlap.to(env_weights.dtype) * env_weights[:, None, :]).sum(-1)
    loss = (weights - bound).clamp_min(0.0) ** 2 / (weights + eps)
    return loss.sum(-1).mean()
