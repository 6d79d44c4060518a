"""The packed-samples layout shared by the marcher, the compositor and the field (DESIGN.md).

``ray_indices [S]`` int32 (sorted), ``t_starts [S]``, ``t_ends [S]`` and per ray
``packed_info [R, 2]`` int32 = (first sample, count); a ray's samples are contiguous and rays
are in order. This module checks that layout and converts it to and from the padded layout
``[R, L, ...]`` + mask ``[R, L]`` that plain torch code (the twins) works in. Pure torch.
"""

from __future__ import annotations

import torch

from warpnerf import _checks


def check_packed(ray_indices: torch.Tensor, packed_info: torch.Tensor, n_samples: int) -> None:
    """Check the packed-samples layout (DESIGN.md) and raise ValueError/TypeError naming the part.

    Args:
        ray_indices: [S] int32, sorted, the ray of each sample.
        packed_info: [R, 2] int32, (first sample, count) per ray.
        n_samples: S.
    """
    _checks.check_tensor("ray_indices", ray_indices, shape=[n_samples], dtypes=[torch.int32])
    _checks.check_tensor("packed_info", packed_info, shape=[None, 2], dtypes=[torch.int32])
    _checks.check_same_device(ray_indices=ray_indices, packed_info=packed_info)
    first = packed_info[:, 0].long()
    count = packed_info[:, 1].long()
    if count.numel() and int(count.min()) < 0:
        raise ValueError("packed_info[:, 1] (sample counts) must be >= 0")
    total = int(count.sum()) if count.numel() else 0
    if total != n_samples:
        raise ValueError(
            f"packed_info counts must sum to the number of samples {n_samples}, got {total}"
        )
    if not torch.equal(first, torch.cumsum(count, 0) - count):
        raise ValueError(
            "packed_info[:, 0] must be the exclusive cumulative sum of the counts "
            "(each ray's samples contiguous, rays in order)"
        )
    if n_samples == 0:
        return
    # The segments tile [0, S). If ray_indices is non-decreasing and each non-empty segment
    # starts and ends with its ray's index, every sample in segment r holds r.
    rays = torch.nonzero(count > 0).squeeze(1)
    ends = torch.stack([first[rays], first[rays] + count[rays] - 1])
    steps_ok = n_samples == 1 or int((ray_indices[1:] - ray_indices[:-1]).min()) >= 0
    if not (steps_ok and torch.equal(ray_indices[ends].long(), rays.expand(2, -1))):
        raise ValueError(
            "ray_indices must be sorted and hold ray r exactly at the samples packed_info gives r"
        )


def packed_to_padded(
    values: torch.Tensor, packed_info: torch.Tensor, max_len: int | None = None, fill: float = 0.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-sample values [S, ...] to a padded [R, L, ...] tensor (differentiable in ``values``).

    Args:
        values: [S, ...] per-sample values in the packed layout.
        packed_info: [R, 2] int32/int64 (first sample, count) per ray.
        max_len: L (>= every count); None for the largest count.
        fill: the value of padding entries.

    Returns:
        padded [R, L, ...] and mask [R, L] bool (True at real samples, a prefix of each row).
    """
    _checks.check_tensor("values", values)
    _checks.check_tensor(
        "packed_info", packed_info, shape=[None, 2], dtypes=[torch.int32, torch.int64]
    )
    _checks.check_same_device(values=values, packed_info=packed_info)
    first, count = packed_info[:, 0].long(), packed_info[:, 1].long()
    longest = int(count.max()) if count.numel() else 0
    if count.numel() and (int(count.min()) < 0 or int(first.min()) < 0):
        raise ValueError("packed_info must hold (first, count) >= 0 per ray")
    if count.numel() and int((first + count).max()) > values.shape[0]:
        raise ValueError(f"packed_info points past the {values.shape[0]} samples in values")
    length = longest if max_len is None else _checks.check_int("max_len", max_len, low=longest)
    steps = torch.arange(length, device=values.device)
    mask = steps[None, :] < count[:, None]
    padded = values.new_full((count.shape[0], length, *values.shape[1:]), fill)
    padded[mask] = values[(first[:, None] + steps[None, :])[mask]]
    return padded, mask


def padded_to_packed(padded: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A padded [R, L, ...] tensor and its mask [R, L] to packed values [S, ...] and packed_info.

    Samples keep their order (ray by ray, then along the row); differentiable in ``padded``.

    Returns:
        values [S, ...] and packed_info [R, 2] int32 (first sample, count).
    """
    _checks.check_tensor("padded", padded)
    if padded.dim() < 2:
        raise ValueError(f"padded must have shape [R, L, ...], got {list(padded.shape)}")
    _checks.check_tensor("mask", mask, shape=list(padded.shape[:2]), dtypes=[torch.bool])
    _checks.check_same_device(padded=padded, mask=mask)
    count = mask.sum(1)
    info = torch.stack([torch.cumsum(count, 0) - count, count], 1).to(torch.int32)
    return padded[mask], info
