"""The one place where warpnerf meets Warp's runtime: initialisation, devices, zero-copy views.

Every functional op goes through these helpers so that device mapping and the torch interop
pattern that passes gradcheck (detached, contiguous inputs; caller-owned gradient buffers)
live in one place.
"""

from __future__ import annotations

import threading

import torch
import warp as wp

# warpnerf's output is its own: Warp's start-up banner and module-load lines are noise there.
wp.config.log_level = wp.LOG_WARNING

_init_lock = threading.Lock()
_initialised = False


def init() -> None:
    """Initialise Warp once per process, quietly; safe to call any number of times."""
    global _initialised
    if _initialised:
        return
    with _init_lock:
        if not _initialised:
            wp.init()
            _initialised = True


def wp_device(device: torch.device | str) -> str:
    """The Warp device name ("cpu" or "cuda:N") for a torch device."""
    device = torch.device(device)
    if device.type == "cpu":
        return "cpu"
    if device.type == "cuda":
        return f"cuda:{device.index if device.index is not None else torch.cuda.current_device()}"
    raise ValueError(f"device must be a CPU or CUDA device, got {device}")


def to_wp(
    tensor: torch.Tensor,
    dtype=None,
    *,
    requires_grad: bool = False,
    grad: torch.Tensor | None = None,
) -> wp.array:
    """A zero-copy Warp view of ``tensor`` (detached and made contiguous first).

    Args:
        tensor: the torch tensor to view.
        dtype: the Warp dtype of one element (e.g. ``wp.vec3`` views the last axis of size 3).
        requires_grad: give the array a gradient buffer (allocated by Warp unless ``grad`` is set).
        grad: a caller-owned torch tensor to use as the array's gradient buffer.
    """
    init()
    base = tensor.detach()
    if not base.is_contiguous():
        base = base.contiguous()
    if grad is not None:
        return wp.from_torch(base, dtype=dtype, requires_grad=True, grad=grad)
    return wp.from_torch(base, dtype=dtype, requires_grad=requires_grad)


def float_type(dtype: torch.dtype):
    """The Warp scalar type for a torch float dtype (float32 or float64)."""
    if dtype == torch.float32:
        return wp.float32
    if dtype == torch.float64:
        return wp.float64
    raise TypeError(f"expected float32 or float64, got {dtype}")
