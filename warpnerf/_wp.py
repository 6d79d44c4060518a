"""The one place where warpnerf meets Warp's runtime: initialisation, devices, zero-copy views.

Every functional op goes through these helpers so that device mapping and the torch interop
pattern that passes gradcheck (detached, contiguous inputs; caller-owned gradient buffers)
live in one place.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from types import ModuleType

import torch
import warp as wp

# warpnerf's output is its own: Warp's start-up banner and module-load lines are noise there.
wp.config.log_level = wp.LOG_WARNING
# On x86-64 every CPU kernel entry points one static per-module pointer at its own stack frame
# for tile memory. Two host threads launching kernels of one module race on it; in debug mode
# that crashes the process (measured: SIGSEGV in the two-lane hash encoding). warpnerf uses no
# tiles, so keep tile storage static and the kernel entries free of shared writes.
wp.config.enable_tiles_in_stack_memory = False

_init_lock = threading.Lock()
_initialised = False
_loaded: set[tuple[str, str]] = set()
_workers: dict[int, ThreadPoolExecutor] = {}  # worker pools by size, made on first use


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


def load_module(module: ModuleType, device: str) -> None:
    """Compile (or load from the kernel cache) a kernel module once per device.

    Call it before host threads launch kernels of the module, so that they never race to
    compile it.
    """
    init()
    key = (module.__name__, str(device))
    if key in _loaded:
        return
    with _init_lock:
        if key not in _loaded:
            wp.load_module(module, device=device)
            _loaded.add(key)


def run_parallel(tasks: Sequence[Callable[[], None]]) -> None:
    """Run tasks at once: the first on the calling thread, the others on worker threads.

    A CPU launch releases the GIL, so two tasks that each launch kernels use both cores. Only
    for tasks that write disjoint outputs (Warp's CPU atomics are not atomic across threads)
    and never while a ``wp.Tape`` records (the tape is process-global). Load the kernels'
    module first (``load_module``). Exceptions of any task are re-raised after all finished.
    """
    if len(tasks) <= 1:
        for task in tasks:
            task()
        return
    with _init_lock:
        size = len(tasks) - 1
        if size not in _workers:
            _workers[size] = ThreadPoolExecutor(size, thread_name_prefix="warpnerf")
        pool = _workers[size]
    futures = [pool.submit(task) for task in tasks[1:]]
    try:
        tasks[0]()
    finally:
        for future in futures:
            future.result()
