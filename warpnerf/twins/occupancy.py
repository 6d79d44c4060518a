"""Plain torch twin of ``warpnerf.kernels.occupancy`` and of the grid's update rule.

Same arithmetic as the kernels (flat cell index ``(i * R + j) * R + k``), so results agree bit for
bit. ``update`` is the whole deterministic part of ``OccupancyGrid.update_cells``: points of the
chosen cells, the field there, the max-EMA, the threshold and the empty-mask fallback.
"""

from __future__ import annotations

from collections.abc import Callable

import torch


def cell_points(
    cells: torch.Tensor, jitter: torch.Tensor, aabb: torch.Tensor, resolution: int
) -> torch.Tensor:
    """World points [M, 3] ``lo + ((i, j, k) + jitter) * cell_size`` of flat cells [M]."""
    c = cells.to(torch.int64)
    r = resolution
    ijk = torch.stack([c // (r * r), (c // r) % r, c % r], 1).to(torch.float32)
    lo = aabb[:3].to(torch.float32)
    size = ((aabb[3:].double() - aabb[:3].double()) / r).to(torch.float32)
    return lo + (ijk + jitter) * size


def ema_update(
    density: torch.Tensor, cells: torch.Tensor, sigma: torch.Tensor, decay: float
) -> torch.Tensor:
    """A new density [N] with ``density[c] = max(density[c] * decay, sigma)`` at the cells."""
    out = density.clone()
    c = cells.to(torch.int64)
    out[c] = torch.maximum(density[c] * decay, sigma)
    return out


def threshold(density: torch.Tensor, occ_threshold: float, step_size: float) -> float:
    """min(mean density, occ_threshold / step_size): sigma * step_size > occ_threshold passes."""
    return min(float(density.mean()), occ_threshold / step_size)


def binarize(density: torch.Tensor, thresh: float) -> torch.Tensor:
    """uint8 mask of ``density > thresh``."""
    return (density > torch.tensor(thresh, dtype=torch.float32)).to(torch.uint8)


def update(
    density: torch.Tensor,
    cells: torch.Tensor,
    jitter: torch.Tensor,
    sigma_fn: Callable[[torch.Tensor], torch.Tensor],
    aabb: torch.Tensor,
    resolution: int,
    step_size: float,
    decay: float = 0.95,
    occ_threshold: float = 0.01,
) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """One grid update on given cells and jitter.

    Returns:
        new density [R^3], mask [R, R, R] uint8, and whether the empty-mask fallback fired
        (no cell above the threshold: every cell is marked occupied).
    """
    points = cell_points(cells, jitter, aabb, resolution)
    sigma = sigma_fn(points).reshape(-1).to(torch.float32)
    new = ema_update(density, cells, sigma, decay)
    mask = binarize(new, threshold(new, occ_threshold, step_size))
    fallback = not bool(mask.any())
    if fallback:
        mask = torch.ones_like(mask)
    return new, mask.view(resolution, resolution, resolution), fallback
