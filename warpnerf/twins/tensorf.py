"""Plain PyTorch twin of TensoRF's VM factor sampling (``warpnerf.kernels.tensorf``).

Explicit gathers of the 4 plane corners and 2 line vertices per component, autograd for every
gradient. The reference the tests compare the Warp kernels against and the baseline a benchmark
would time, so it stays plain.

Conventions (shared with the kernels): points are clamped to ``[0, 1]^3``; ``N`` cells and
``N + 1`` vertices per axis; ``p = x N``, ``i0 = clamp(floor(p), 0, N - 1)``, ``f = p - i0``;
component m = 0: plane (x, y), line z; m = 1: plane (x, z), line y; m = 2: plane (y, z), line
x; ``planes[m, i_a, i_b, r]``, ``lines[m, i_c, r]``.
"""

from __future__ import annotations

import torch

COMPONENTS = ((0, 1, 2), (0, 2, 1), (1, 2, 0))
"""(a, b, c) per component: the plane's two axes and the line's axis."""


def vm_sample_torch(
    points: torch.Tensor, planes: torch.Tensor, lines: torch.Tensor, *, reduce: bool = False
) -> torch.Tensor:
    """VM features by torch ops; differentiable w.r.t. points, planes and lines by autograd.

    Args:
        points: [M, 3] float, points in the unit cube (clamped; zero gradient outside).
        planes: [3, N + 1, N + 1, R] plane factors.
        lines: [3, N + 1, R] line factors.
        reduce: return the sum over components and ranks ([M]) instead of every term.

    Returns:
        [M, 3 R] (component m, rank r at column m R + r) or, with ``reduce``, [M].
    """
    res = planes.shape[1] - 1
    scaled = points.clamp(0.0, 1.0) * res
    lower = torch.clamp(torch.floor(scaled.detach()), 0, res - 1)
    frac = scaled - lower
    lower = lower.long()
    terms = []
    for m, (a, b, c) in enumerate(COMPONENTS):
        ia, ib, ic = lower[:, a], lower[:, b], lower[:, c]
        fa, fb, fc = frac[:, a : a + 1], frac[:, b : b + 1], frac[:, c : c + 1]
        plane, line = planes[m], lines[m]
        p = (
            (1 - fa) * (1 - fb) * plane[ia, ib]
            + fa * (1 - fb) * plane[ia + 1, ib]
            + (1 - fa) * fb * plane[ia, ib + 1]
            + fa * fb * plane[ia + 1, ib + 1]
        )
        l = (1 - fc) * line[ic] + fc * line[ic + 1]
        terms.append(p * l)
    out = torch.cat(terms, dim=1)
    return out.sum(dim=1) if reduce else out
