"""Plain PyTorch twin of the multiresolution hash encoding (``warpnerf.kernels.hashgrid``).

Written in the vectorised style of nerfstudio's torch ``HashEncoding`` (all levels at once,
one gather per cell corner, autograd for every gradient). It is the reference the tests compare
the Warp kernels against and the baseline the benchmarks time, so it stays plain: no tuning.

Conventions (shared with the kernels): positions are clamped to ``[0, 1]^3``; level ``l`` has
``N_l = floor(N_min * b^l)`` cells (``b = exp((ln N_max - ln N_min) / (L - 1))``) and
``N_l + 1`` vertices per axis; ``p = x * N_l``, ``i0 = clamp(floor(p), 0, N_l - 1)``,
``frac = p - i0``; dense rows ``x + y (N_l + 1) + z (N_l + 1)^2`` where ``(N_l + 1)^3 <= T``,
hashed rows ``(x ^ y * 2654435761 ^ z * 805459861) mod T`` elsewhere.
"""

from __future__ import annotations

import math

import torch

PRIMES = (1, 2654435761, 805459861)

# Relative guard on floor(N_min * b^l): a geometric series that should land on an integer (the
# last level is N_max by construction) must not drop to the integer below through rounding.
RESOLUTION_GUARD = 1e-9


def level_resolutions(num_levels: int, base_resolution: int, max_resolution: int) -> list[int]:
    """Cells per axis of each level: ``N_l = floor(N_min * b^l)`` (computed in float64).

    Args:
        num_levels: L >= 1 (with L = 1 the only level has N_min cells).
        base_resolution: N_min, cells per axis of the coarsest level.
        max_resolution: N_max >= N_min, cells per axis of the finest level.

    Returns:
        L integers, non-decreasing, first N_min and last N_max.
    """
    if num_levels == 1:
        return [base_resolution]
    log_b = (math.log(max_resolution) - math.log(base_resolution)) / (num_levels - 1)
    return [
        math.floor(base_resolution * math.exp(log_b * l) * (1.0 + RESOLUTION_GUARD))
        for l in range(num_levels)
    ]


def _corner_rows(corner: torch.Tensor, res: torch.Tensor, table_size: int) -> torch.Tensor:
    """Table rows of integer vertices ``corner [N, L, 3]`` on levels of ``res [L]`` cells."""
    side = res + 1
    dense = corner[..., 0] + corner[..., 1] * side + corner[..., 2] * side * side
    hashed = corner[..., 0] * PRIMES[0]
    hashed = hashed ^ (corner[..., 1] * PRIMES[1])
    hashed = hashed ^ (corner[..., 2] * PRIMES[2])
    hashed = hashed & (table_size - 1)
    return torch.where(side**3 > table_size, hashed, dense)


def hash_encode_torch(
    positions: torch.Tensor,
    table: torch.Tensor,
    base_resolution: int = 16,
    max_resolution: int = 2048,
) -> torch.Tensor:
    """Hash-encode points with torch ops; differentiable w.r.t. table and positions by autograd.

    Args:
        positions: [N, 3] float, points in the unit cube (clamped; zero gradient outside).
        table: [L, T, F] float, the feature table (T a power of two).
        base_resolution: N_min.
        max_resolution: N_max.

    Returns:
        [N, L * F] features, level-major (level l at columns l F .. l F + F - 1).
    """
    num_levels, table_size, features = table.shape
    res = torch.tensor(
        level_resolutions(num_levels, base_resolution, max_resolution), device=positions.device
    )
    scaled = positions.clamp(0.0, 1.0)[:, None, :] * res.to(positions.dtype)[:, None]
    corner = torch.minimum(torch.floor(scaled), (res - 1).to(positions.dtype)[:, None])
    frac = scaled - corner
    corner = corner.long()
    level_offset = torch.arange(num_levels, device=positions.device) * table_size
    flat = table.reshape(num_levels * table_size, features)

    out = torch.zeros(
        positions.shape[0], num_levels, features, dtype=table.dtype, device=table.device
    )
    for dz in (0, 1):
        for dy in (0, 1):
            for dx in (0, 1):
                offset = torch.tensor([dx, dy, dz], device=positions.device)
                rows = _corner_rows(corner + offset, res, table_size) + level_offset
                wx = frac[..., 0] if dx else 1.0 - frac[..., 0]
                wy = frac[..., 1] if dy else 1.0 - frac[..., 1]
                wz = frac[..., 2] if dz else 1.0 - frac[..., 2]
                weight = wx * (wy * wz)
                out = out + weight[..., None] * flat[rows]
    return out.reshape(positions.shape[0], num_levels * features)
