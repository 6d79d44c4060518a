"""Faster calls of the prior's UNet, each checked against the float32 eager call.

A guided prediction of the embedded prior (batch 4 at 16x16) runs about a thousand small
operators; in eager mode part of its time is Python and dispatch, not arithmetic. The runners
here all take ``(sample [B, C, h, w], timesteps [B] int, context [B, L, D])`` and return the
UNet's output ``[B, C, h, w]`` in the sample's dtype, under ``torch.no_grad``:

- ``EagerUNet``: the module as it is (the exact path, ``load_prior(..., fast=False)``).
- ``FrozenUNet`` (the CPU default): a TorchScript trace of the UNet, frozen (weights become
  constants, ``torch.jit.freeze``), one per input signature (latent side, text length, dtype);
  the batch size is free. It runs the same ATen kernels without the Python, so its outputs
  equal eager's but for the constant arithmetic that freezing folds. TorchScript is deprecated
  in torch 2.13: if tracing fails it warns once and runs eagerly.
- ``SplitFrozenUNet``: the frozen trace on the two halves of the batch at once, one core and
  one thread each, instead of two threads per operator. Opt-in (``fast="split"``).
- ``BFloat16UNet``: the frozen trace under bfloat16 autocast (matmuls and convolutions in
  bfloat16, normalisations in float32). Opt-in (``fast="bf16"``), and only where
  ``cpu_has_bf16_units()`` (AMX-BF16 or AVX512-BF16); elsewhere bfloat16 is emulated.
- ``CompiledUNet``: ``torch.compile`` (inductor; on the CPU it needs a C++ compiler). Opt-in
  (``fast="compile"``): on the CPU it is no faster than ``FrozenUNet`` and its first call
  takes minutes on a cold cache (inductor's on-disk caches carry compiled graphs across
  processes; dynamo still traces in each), again when the batch size first changes. If
  compilation fails it warns once and runs eagerly.
- ``CudaGraphUNet`` (the CUDA default): a float16 copy replayed from one CUDA graph per input
  shape. Untested here (no GPU on the machines this was written on).
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import os
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import torch

from warpnerf.precision import cpu_has_bf16_units  # noqa: F401 (re-exported)

#: The values ``load_prior(fast=...)`` accepts besides True / False.
FAST_MODES = ("eager", "frozen", "split", "bf16", "compile", "cuda-graph")


class _Sample(torch.nn.Module):
    """The UNet as a function of three tensors returning one (what tracing needs)."""

    def __init__(self, unet: torch.nn.Module) -> None:
        super().__init__()
        self.unet = unet

    def forward(self, sample: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
        return self.unet(sample, t, encoder_hidden_states=context, return_dict=False)[0]


class EagerUNet:
    """The UNet module called as it is: the exact float32 path."""

    name = "eager"

    def __init__(self, unet: torch.nn.Module) -> None:
        self.unet = unet

    def __call__(self, sample: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
        with torch.no_grad():
            return self.unet(sample, t, encoder_hidden_states=context, return_dict=False)[0]


class FrozenUNet:
    """Frozen TorchScript traces of the UNet, one per (latent side, text shape, dtype, device).

    Traces are kept in ``cache_dir`` across processes (``torch.jit.save``), keyed by the
    weights, the UNet's config, the signature and the torch / diffusers versions: loading one
    takes a tenth of tracing. They run on TorchScript's simple executor: the profiling one
    spends two slow first calls on optimisations that find nothing to fuse on the CPU.

    Args:
        unet: the module; its weights are captured at the first call of each signature.
        autocast: trace under ``torch.autocast`` to this dtype (``BFloat16UNet``); freezing
            then folds the casts of the weights, so they are stored in that dtype.
        cache_dir: where traces are kept (``default_cache_dir()``); None: not kept.
    """

    name = "frozen"

    def __init__(
        self,
        unet: torch.nn.Module,
        autocast: torch.dtype | None = None,
        cache_dir: Path | None = None,
    ) -> None:
        self.unet = unet
        self.autocast = autocast
        self.cache_dir = cache_dir
        self.failed: str | None = None
        self._traces: dict[tuple, torch.jit.ScriptModule] = {}

    def __call__(self, sample: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
        return self._module(sample, t, context)(sample, t, context)

    def _module(self, sample: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
        """The callable for this signature: its trace (loaded or made now), or eager's."""
        key = (tuple(sample.shape[1:]), tuple(context.shape[1:]), sample.dtype, sample.device)
        if self.failed is None and key not in self._traces:
            try:
                self._traces[key] = self._load_or_trace(key, sample, t, context)
            except Exception as err:  # noqa: BLE001 (TorchScript is deprecated: degrade, not fail)
                self.failed = _warn_fallback("tracing", err)
        if self.failed is not None:
            return EagerUNet(self.unet)
        return functools.partial(_run_trace, self._traces[key])

    def _load_or_trace(self, key: tuple, x, t, c) -> torch.jit.ScriptModule:
        """The cached trace of this signature, else a new one (then cached)."""
        if self.cache_dir is None:
            return self._trace(x, t, c)
        path = self.cache_dir / f"unet-{_trace_digest(self.unet, (*key, self.autocast))}.pt"
        if path.is_file():
            try:
                return torch.jit.load(str(path), map_location=x.device)
            except (RuntimeError, OSError, ValueError):
                pass  # an unreadable entry is traced again and replaced
        module = self._trace(x, t, c)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            torch.jit.save(module, str(tmp))
            os.replace(tmp, path)
        except OSError:
            pass  # a read-only cache only costs the next process a trace
        return module

    def _trace(self, x: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.jit.ScriptModule:
        on = self.autocast is not None  # the autocast cache would hide the casts from the trace
        cast = torch.autocast(x.device.type, self.autocast, enabled=on, cache_enabled=False)
        with torch.no_grad(), cast, warnings.catch_warnings():
            # diffusers branches on shapes (upsampling sizes); the trace keeps this signature's.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            traced = torch.jit.trace(_Sample(self.unet).eval(), (x, t, c), check_trace=False)
            return torch.jit.freeze(traced)


def _trace_digest(unet: torch.nn.Module, signature: tuple) -> str:
    """sha256 of everything a frozen trace depends on: versions, config, signature, weights."""
    import diffusers

    digest = hashlib.sha256()
    config = dict(getattr(unet, "config", {}))
    head = [torch.__version__, diffusers.__version__, repr(signature), config]
    digest.update(json.dumps(head, sort_keys=True, default=str).encode())
    for name, tensor in unet.state_dict().items():
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()[:32]


def cache_root() -> Path | None:
    """``$WARPNERF_CACHE_DIR`` (``off``: no cache), else ``$XDG_CACHE_HOME/warpnerf`` or
    ``~/.cache/warpnerf``."""
    root = os.environ.get("WARPNERF_CACHE_DIR")
    if root == "off":
        return None
    if not root:
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "warpnerf"
    return Path(root)


def default_cache_dir() -> Path | None:
    """Where ``FrozenUNet`` keeps its traces: ``cache_root()``'s ``unet`` folder."""
    root = cache_root()
    return None if root is None else root / "unet"


def _run_trace(module: torch.jit.ScriptModule, sample, t, context) -> torch.Tensor:
    """Call a frozen trace on TorchScript's simple executor (``FrozenUNet``)."""
    with torch.no_grad(), torch.jit.optimized_execution(False):
        return module(sample, t, context).to(sample.dtype)


class SplitFrozenUNet(FrozenUNet):
    """``FrozenUNet`` that runs the two halves of a batch on two cores, one thread each.

    With torch at two or more threads, a call sets one intra-op thread and runs the first half
    of the batch on a worker thread (the trace releases the GIL) while this thread runs the
    second: no per-operator barrier between threads, which is what stalls OpenMP's two-thread
    operators when other processes share the cores. The halves' kernels see batch B/2, so the
    outputs differ from eager's by float32 rounding. At one thread, or batch 1, it is
    ``FrozenUNet``.
    """

    name = "split"

    def __init__(self, unet: torch.nn.Module, cache_dir: Path | None = None) -> None:
        super().__init__(unet, cache_dir=cache_dir)
        self._worker: ThreadPoolExecutor | None = None

    def __call__(self, sample: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
        module = self._module(sample, t, context)
        threads, n = torch.get_num_threads(), sample.shape[0] // 2
        if threads < 2 or n == 0:
            return module(sample, t, context)
        if self._worker is None:
            self._worker = ThreadPoolExecutor(1, thread_name_prefix="warpnerf-unet")
        torch.set_num_threads(1)
        try:
            first = self._worker.submit(module, sample[:n], t[:n], context[:n])
            rest = module(sample[n:], t[n:], context[n:])
            return torch.cat([first.result(), rest])
        finally:
            torch.set_num_threads(threads)


class BFloat16UNet(FrozenUNet):
    """``FrozenUNet`` traced under bfloat16 autocast (for CPUs with bfloat16 units)."""

    name = "bf16"

    def __init__(self, unet: torch.nn.Module, cache_dir: Path | None = None) -> None:
        super().__init__(unet, autocast=torch.bfloat16, cache_dir=cache_dir)


class CompiledUNet:
    """``torch.compile`` of the UNet (inductor); on a failed compilation, one warning and eager.

    Args:
        unet: the module. options: inductor options (``torch.compile(options=...)``); the
            default ``{"freezing": True}`` folds the weights into the graph for inference.
    """

    name = "compile"

    def __init__(self, unet: torch.nn.Module, options: dict | None = None) -> None:
        self.eager = EagerUNet(unet)
        self.options = {"freezing": True} if options is None else dict(options)
        self._compiled = torch.compile(_Sample(unet).eval(), options=self.options)
        self.failed: str | None = None

    def __call__(self, sample: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
        if self.failed is None:
            try:
                with torch.no_grad():
                    return self._compiled(sample, t, context)
            except Exception as err:  # noqa: BLE001 (any compiler failure falls back)
                self.failed = _warn_fallback("torch.compile", err)
        return self.eager(sample, t, context)


def _warn_fallback(what: str, err: Exception) -> str:
    """Warn in one line that ``what`` of the UNet failed and it runs eagerly; the reason."""
    first = (str(err).strip().splitlines() or [""])[0]
    reason = f"{type(err).__name__}: {first}"
    message = f"{what} of the prior's UNet failed ({reason}); running eagerly"
    warnings.warn(message, RuntimeWarning, stacklevel=3)  # the caller of the runner
    return reason


class CudaGraphUNet:
    """A float16 copy of the UNet replayed from one CUDA graph per input shape (untested here).

    Inputs are copied into the graph's static buffers; the output is a fresh tensor in the
    sample's dtype, so the next replay does not overwrite what a caller holds.
    """

    name = "cuda-graph"

    def __init__(self, unet: torch.nn.Module, dtype: torch.dtype = torch.float16) -> None:
        self.unet = copy.deepcopy(unet).to(dtype)  # the loaded module stays as it is
        self.dtype = dtype
        self._pool = torch.cuda.graph_pool_handle()
        self._graphs: dict[tuple, tuple] = {}

    def __call__(self, sample: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
        key = (tuple(sample.shape), tuple(context.shape), sample.device)
        if key not in self._graphs:
            self._graphs[key] = self._capture(sample, t, context)
        graph, inputs, out = self._graphs[key]
        for static, value in zip(inputs, (sample, t, context), strict=True):
            static.copy_(value)
        graph.replay()
        return out.to(sample.dtype)

    def _capture(self, sample: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
        inputs = (sample.to(self.dtype).clone(), t.clone(), context.to(self.dtype).clone())
        run = functools.partial(_Sample(self.unet).eval(), *inputs)
        with torch.cuda.device(sample.device), torch.no_grad():
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                for _ in range(3):  # warm-up on a side stream, as CUDA graph capture requires
                    run()
            torch.cuda.current_stream().wait_stream(side)
            graph = torch.cuda.CUDAGraph()
            with torch.cuda.graph(graph, pool=self._pool):
                out = run()
        return graph, inputs, out


def resolve_mode(fast: bool | str, device: torch.device) -> str:
    """The runner mode that ``load_prior(..., fast=fast)`` means on ``device``.

    Args:
        fast: False: "eager" (exact); True: the device's fast path ("cuda-graph" on CUDA,
            else "frozen"); or one of ``FAST_MODES`` by name.

    Raises:
        ValueError: an unknown ``fast``; "cuda-graph" on a device that is not CUDA; "bf16" on
            a CPU without bfloat16 units.
    """
    if fast is False:
        return "eager"
    if fast is True:
        return "cuda-graph" if device.type == "cuda" else "frozen"
    if not isinstance(fast, str) or fast not in FAST_MODES:
        raise ValueError(f"fast must be True, False or one of {FAST_MODES}, got {fast!r}")
    if fast == "cuda-graph" and device.type != "cuda":
        raise ValueError(f"fast='cuda-graph' needs a CUDA device, got {device}")
    if fast == "bf16" and device.type == "cpu" and not cpu_has_bf16_units():
        raise ValueError(
            "fast='bf16' needs a CPU with bfloat16 units (amx_bf16 or avx512_bf16 in "
            "/proc/cpuinfo); this one would emulate bfloat16, slower than float32"
        )
    return fast


def make_runner(unet: torch.nn.Module, mode: str, cache_dir: Path | None = None):
    """The runner of a ``resolve_mode`` mode for ``unet`` (module docstring).

    Args:
        unet: the module. mode: a ``FAST_MODES`` name.
        cache_dir: where "frozen" / "bf16" keep traces; None: ``default_cache_dir()``.
    """
    cache_dir = cache_dir or default_cache_dir()
    runners = {
        "eager": EagerUNet,
        "frozen": functools.partial(FrozenUNet, cache_dir=cache_dir),
        "split": functools.partial(SplitFrozenUNet, cache_dir=cache_dir),
        "bf16": functools.partial(BFloat16UNet, cache_dir=cache_dir),
        "compile": CompiledUNet,
        "cuda-graph": CudaGraphUNet,
    }
    if mode not in runners:
        raise ValueError(f"mode must be one of {tuple(runners)}, got {mode!r}")
    return runners[mode](unet)
