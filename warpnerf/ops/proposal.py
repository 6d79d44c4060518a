"""Proposal-sampling ops: inverse-CDF resampling, interlevel envelopes and losses (torch).

``resample_intervals`` and ``envelope_indices`` launch the Warp kernels of
``warpnerf.kernels.proposal`` (math there) and are not differentiable: they return sample
positions and integer ranges. ``interlevel_loss`` and ``distortion_loss`` are plain torch on
top of them and differentiable in the weights: the interlevel loss in the proposal weights
(its target weights are detached by the caller, as in Mip-NeRF 360), the distortion loss in
the weights it is given.

``interlevel_loss`` is Mip-NeRF 360's (eq. 13): for target intervals ``[t_j, t_{j+1}]`` with
weights w_j and proposal intervals with weights ŵ, ``bound_j`` is the sum of the ŵ over the
proposal intervals overlapping interval j, and the loss is the mean over rays of
``sum_j max(w_j - bound_j, 0)^2 / (w_j + eps)``: zero when every target weight is covered by
the proposal's envelope (e.g. the proposal's weights equal the target's on the same bins).
"""

from __future__ import annotations

import torch

from warpnerf import _checks, _wp
from warpnerf.kernels import proposal as kernels
from warpnerf.ops.marching import _launch

#: Mip-NeRF 360's eps in the interlevel loss's denominator (float32 machine epsilon).
INTERLEVEL_EPS = 1.1920929e-07


def resample_intervals(
    t_starts: torch.Tensor,
    t_ends: torch.Tensor,
    weights: torch.Tensor,
    packed_info: torch.Tensor,
    num_edges: int,
    *,
    padding: float = 0.0,
    jitter: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw ``num_edges`` sorted t per ray by inverse CDF of its weighted bins (not differentiable).

    Args:
        t_starts, t_ends: [S] float32, each ray's bins in order (t_ends >= t_starts).
        weights: [S] float32 mass of each bin (negative values count as 0; detached).
        packed_info: [R, 2] int32 (first bin, count) of each ray, the packed layout (DESIGN.md);
            ``ray_indices`` are implied by it.
        num_edges: K >= 1 edges per ray that has bins (rays without bins get none).
        padding: >= 0 added to every bin's mass (nerfacto's histogram padding); with all
            weights 0 and no padding a ray falls back to uniform in t.
        jitter: None for the strata's midpoints (evaluation), or [E] float32 in [0, 1) with
            E = K * (rays with bins), one offset per edge (training, stratified).

    Returns:
        edges [E] float32 (K per ray with bins, rays in order, sorted within a ray) and
        edge_info [R, 2] int32 (first edge, count: K or 0) per ray.
    """
    _checks.check_tensor("t_starts", t_starts, shape=[None], dtypes=[torch.float32])
    n = t_starts.shape[0]
    _checks.check_tensor("t_ends", t_ends, shape=[n], dtypes=[torch.float32])
    _checks.check_tensor("weights", weights, shape=[n], dtypes=[torch.float32], finite=True)
    _checks.check_tensor("packed_info", packed_info, shape=[None, 2], dtypes=[torch.int32])
    device = _checks.check_same_device(
        t_starts=t_starts, t_ends=t_ends, weights=weights, packed_info=packed_info
    )
    _checks.check_tensor("t_starts", t_starts, finite=True)
    _checks.check_tensor("t_ends", t_ends, finite=True)
    k = _checks.check_int("num_edges", num_edges, low=1, high=1 << 16)
    padding = _checks.check_float("padding", padding, low=0.0)
    counts = packed_info[:, 1]
    if counts.numel() and int(counts.min()) < 0:
        raise ValueError("packed_info[:, 1] (bin counts) must be >= 0")
    total = int(counts.sum()) if counts.numel() else 0
    if total != n:
        raise ValueError(f"packed_info counts must sum to the {n} bins, got {total}")
    first = packed_info[:, 0]
    if not torch.equal(first, (torch.cumsum(counts, 0) - counts).to(torch.int32)):
        raise ValueError("packed_info[:, 0] must be the exclusive cumulative sum of the counts")
    out_counts = torch.where(counts > 0, k, 0).to(torch.int32)
    out_offsets = (torch.cumsum(out_counts, 0) - out_counts).to(torch.int32)
    n_edges = int(out_counts.sum()) if out_counts.numel() else 0
    if n_edges >= 2**31:
        raise ValueError("too many edges for int32 offsets: resample fewer rays at once")
    if jitter is not None:
        _checks.check_tensor("jitter", jitter, shape=[n_edges], dtypes=[torch.float32])
        _checks.check_same_device(t_starts=t_starts, jitter=jitter)
        if n_edges and not (float(jitter.min()) >= 0.0 and float(jitter.max()) < 1.0):
            raise ValueError("jitter must lie in [0, 1)")
    edges = torch.empty(n_edges, dtype=torch.float32, device=device)
    info = torch.stack([out_offsets, out_counts], 1)
    if n_edges:
        none = torch.empty(0, dtype=torch.float32, device=device)
        inputs = [_wp.to_wp(packed_info), _wp.to_wp(t_starts), _wp.to_wp(t_ends)]
        inputs += [_wp.to_wp(weights), padding, _wp.to_wp(none if jitter is None else jitter)]
        inputs += [int(jitter is not None), k, _wp.to_wp(out_offsets), _wp.to_wp(edges)]
        _launch(kernels.resample_kernel, packed_info.shape[0], inputs, device)
    return edges, info


def envelope_indices(
    t_edges: torch.Tensor, env_edges: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per target interval, the range [lo, hi) of proposal intervals overlapping it.

    Args:
        t_edges: [R, K + 1] float32 sorted edges of each ray's target intervals (K >= 1).
        env_edges: [R, M + 1] float32 sorted edges of its proposal intervals (M >= 1).

    Returns:
        lo, hi: [R, K] int32 (kernel docstring); not differentiable.
    """
    _checks.check_tensor("t_edges", t_edges, shape=[None, None], dtypes=[torch.float32])
    r = t_edges.shape[0]
    _checks.check_tensor("env_edges", env_edges, shape=[r, None], dtypes=[torch.float32])
    device = _checks.check_same_device(t_edges=t_edges, env_edges=env_edges)
    if t_edges.shape[1] < 2 or env_edges.shape[1] < 2:
        raise ValueError("t_edges and env_edges need at least 2 edges per ray (one interval)")
    shape = (r, t_edges.shape[1] - 1)
    lo = torch.empty(shape, dtype=torch.int32, device=device)
    hi = torch.empty(shape, dtype=torch.int32, device=device)
    inputs = [_wp.to_wp(t_edges.detach()), _wp.to_wp(env_edges.detach())]
    _launch(kernels.envelope_kernel, r, [*inputs, _wp.to_wp(lo), _wp.to_wp(hi)], device)
    return lo, hi


def envelope(
    t_edges: torch.Tensor, env_edges: torch.Tensor, env_weights: torch.Tensor
) -> torch.Tensor:
    """[R, K] sum of ``env_weights`` [R, M] over the proposal intervals overlapping each target
    interval (differentiable in ``env_weights``)."""
    _checks.check_tensor(
        "env_weights", env_weights, shape=[env_edges.shape[0], env_edges.shape[1] - 1]
    )
    lo, hi = envelope_indices(t_edges, env_edges)
    zero = env_weights.new_zeros(env_weights.shape[0], 1)
    cum = torch.cat([zero, torch.cumsum(env_weights, 1)], 1)
    hi = torch.maximum(hi, lo).long()  # only zero-width proposal intervals can make hi < lo
    return cum.gather(1, hi) - cum.gather(1, lo.long())


def interlevel_loss(
    t_edges: torch.Tensor,
    weights: torch.Tensor,
    env_edges: torch.Tensor,
    env_weights: torch.Tensor,
    eps: float = INTERLEVEL_EPS,
) -> torch.Tensor:
    """Mip-NeRF 360's interlevel loss of one proposal level, averaged over rays (module doc).

    Args:
        t_edges: [R, K + 1] target edges; weights: [R, K] target weights (pass them detached).
        env_edges: [R, M + 1] proposal edges; env_weights: [R, M] proposal weights (with grad).
        eps: > 0 in the denominator.

    Returns:
        A scalar (0 for R = 0).
    """
    _checks.check_tensor("weights", weights, shape=[t_edges.shape[0], t_edges.shape[1] - 1])
    eps = _checks.check_float("eps", eps, positive=True)
    if t_edges.shape[0] == 0:
        return env_weights.sum() * 0.0
    bound = envelope(t_edges, env_edges, env_weights)
    loss = (weights - bound).clamp_min(0.0) ** 2 / (weights + eps)
    return loss.sum(1).mean()


def distortion_loss(t_edges: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Mip-NeRF 360's distortion loss over contiguous intervals, averaged over rays (world t).

    ``sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (t_{i+1} - t_i)`` per ray (m: midpoints),
    the double sum in O(K) by prefix sums: ``2 sum_i w_i (m_i W_i - WM_i)`` with W, WM the
    exclusive cumulative sums of w and w m. Differentiable in ``weights``.

    Args:
        t_edges: [R, K + 1] sorted edges; weights: [R, K].
    """
    _checks.check_tensor("t_edges", t_edges, shape=[None, None], dtypes=[torch.float32])
    _checks.check_tensor("weights", weights, shape=[t_edges.shape[0], t_edges.shape[1] - 1])
    if t_edges.shape[0] == 0:
        return weights.sum() * 0.0
    mid = 0.5 * (t_edges[:, 1:] + t_edges[:, :-1])
    width = t_edges[:, 1:] - t_edges[:, :-1]
    w_cum = torch.cumsum(weights, 1) - weights
    wm_cum = torch.cumsum(weights * mid, 1) - weights * mid
    inter = 2.0 * (weights * (mid * w_cum - wm_cum)).sum(1)
    intra = (weights**2 * width).sum(1) / 3.0
    return (inter + intra).mean()
