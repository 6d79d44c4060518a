"""Multiresolution hash encoding (Instant-NGP) as a differentiable torch op over Warp kernels.

Public API: ``HashGridConfig`` (validated hyper-parameters); ``hash_encode(positions, table,
config)`` ``[N, 3] -> [N, L * F]``, a torch autograd op (gradients to the table and, only when
``positions.requires_grad``, to the positions); ``hash_encode_wp(positions, table, out, config,
tape=None)`` on ``wp.array``s, for chaining ops in one ``wp.Tape``; ``init_hash_table`` and the
``HashEncoding`` module owning the table.

Conventions (clamping to the unit cube, N_l cells and N_l + 1 vertices per axis, dense rows
where (N_l + 1)^3 <= T, the uint32 spatial hash above, the [L, T, F] table and level-major
[N, L * F] output) are documented once, in ``warpnerf.kernels.hashgrid``.

Execution: 1D launches over the points, level by level; the levels form two lanes that two host
threads run at once on the CPU (the backward: even and odd levels; the forward: pairs of levels,
alternating, written into a level-major scratch and transposed once). A lane writes only its own
levels' output columns and table-gradient rows and accumulates position gradients into its own
buffer (lane 1's is added at the end), so threaded and single-thread runs are bit-identical. The
table gradient is a hand-written scatter (8 adds per point and level), bit-identical to the
tape's adjoint of the forward kernel on the
CPU. Double backward is not supported (it raises).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import cached_property

import torch
import warp as wp

from warpnerf import _checks, _wp
from warpnerf.kernels import hashgrid as kernels

RESOLUTION_GUARD = 1e-9  # relative guard so floor(N_min b^l) does not round below an integer


@dataclass(frozen=True)
class HashGridConfig:
    """Hyper-parameters of the multiresolution hash encoding (validated on construction)."""

    num_levels: int = 16
    """L, number of resolution levels, in [1, 64]."""
    features_per_level: int = 2
    """F, features per level, one of 1, 2, 4, 8."""
    log2_hashmap_size: int = 16
    """log2 T, table entries per level, in [8, 24]; 16 keeps a CPU step cheap (2^19: ~1.6x)."""
    base_resolution: int = 16
    """N_min, cells per axis of the coarsest level, in [1, 2^20]."""
    max_resolution: int = 2048
    """N_max, cells per axis of the finest level, in [N_min, 2^20]."""

    def __post_init__(self) -> None:
        _checks.check_int("num_levels", self.num_levels, low=1, high=64)
        _checks.check_int("features_per_level", self.features_per_level)
        if self.features_per_level not in kernels.FEATURE_SIZES:
            raise ValueError(
                f"features_per_level must be one of {kernels.FEATURE_SIZES}, "
                f"got {self.features_per_level}"
            )
        _checks.check_int("log2_hashmap_size", self.log2_hashmap_size, low=8, high=24)
        _checks.check_int("base_resolution", self.base_resolution, low=1, high=1 << 20)
        _checks.check_int(
            "max_resolution", self.max_resolution, low=self.base_resolution, high=1 << 20
        )

    @property
    def table_size(self) -> int:
        """T = 2^log2_hashmap_size entries per level."""
        return 1 << self.log2_hashmap_size

    @property
    def output_dim(self) -> int:
        """L * F, the width of the encoded features."""
        return self.num_levels * self.features_per_level

    @property
    def num_params(self) -> int:
        """L * T * F, the number of table parameters (dense levels use only part of theirs)."""
        return self.num_levels * self.table_size * self.features_per_level

    @property
    def growth_factor(self) -> float:
        """b = exp((ln N_max - ln N_min) / (L - 1)); 1 when L = 1."""
        if self.num_levels == 1:
            return 1.0
        span = math.log(self.max_resolution) - math.log(self.base_resolution)
        return math.exp(span / (self.num_levels - 1))

    @cached_property
    def resolutions(self) -> tuple[int, ...]:
        """N_l = floor(N_min b^l) for each level, in float64 with a 1e-9 relative guard."""
        log_b = math.log(self.growth_factor)
        guard = 1.0 + RESOLUTION_GUARD
        return tuple(
            math.floor(self.base_resolution * math.exp(log_b * l) * guard)
            for l in range(self.num_levels)
        )

    @cached_property
    def hashed(self) -> tuple[bool, ...]:
        """Per level: True where (N_l + 1)^3 > T (spatial hash), False where dense."""
        return tuple((n + 1) ** 3 > self.table_size for n in self.resolutions)


def init_hash_table(
    config: HashGridConfig,
    generator: torch.Generator | None = None,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """A fresh ``[L, T, F]`` table, uniform(-1e-4, 1e-4) (Instant-NGP's init), drawn on the CPU
    from ``generator`` (a CPU generator: the same values on every device)."""
    shape = (config.num_levels, config.table_size, config.features_per_level)
    table = torch.empty(shape, dtype=dtype).uniform_(-1e-4, 1e-4, generator=generator)
    return table.to(device)


def _run_lanes(lane, device, threaded: bool) -> None:
    """``lane(0)`` and ``lane(1)``: at once on two host threads when ``threaded``, else in turn
    (the kernels' module loaded first, so the threads never race to compile it)."""
    _wp.load_module(kernels, str(device))
    if threaded:
        _wp.run_parallel([lambda: lane(0), lambda: lane(1)])
    else:
        lane(0)
        lane(1)


def _launch_levels(kernel, config: HashGridConfig, head: list, tail, threaded: bool) -> None:
    """Launch ``kernel`` once per level over all points (``head[0]``, the positions).

    Its inputs are ``[*head, level, N_l, hashed, T - 1, *tail(lane)]``. Lane 0 runs the even
    levels on the calling thread, lane 1 the odd ones on a worker thread when ``threaded`` (one
    after the other otherwise).
    """
    pos = head[0]

    def lane(k: int) -> None:
        for level in range(k, config.num_levels, 2):
            res, hashed = config.resolutions[level], int(config.hashed[level])
            args = [*head, level, res, hashed, config.table_size - 1, *tail(k)]
            wp.launch(kernel, dim=pos.shape[0], inputs=args, device=pos.device, record_tape=False)

    _run_lanes(lane, pos.device, threaded)


def _encode(pos: wp.array, table: wp.array, out: wp.array, config: HashGridConfig, threaded: bool):
    """Forward on vector views: pos [N] vec3, table [L, T] vecF, out [N, L] vecF (any strides).

    Levels go in pairs (``encode_level_pair``; a last odd level alone), and the pairs alternate
    between the two lanes: (0, 1), (4, 5), ... on lane 0 and (2, 3), (6, 7), ... on lane 1.
    """
    scalar, features = pos.dtype._wp_scalar_type_, config.features_per_level
    single, pair = (
        kernels.KERNELS["forward", scalar, features],
        kernels.KERNELS["pair", scalar, features],
    )
    levels, mask = config.num_levels, config.table_size - 1
    res, hashed = config.resolutions, [int(h) for h in config.hashed]

    def lane(k: int) -> None:
        for first in range(2 * k, levels, 4):
            if first + 1 < levels:
                args = [pos, table, first, res[first], hashed[first], res[first + 1]]
                args += [hashed[first + 1], mask, out]
                wp.launch(pair, dim=pos.shape[0], inputs=args, device=pos.device, record_tape=False)
            else:
                args = [pos, table, first, res[first], hashed[first], mask, out]
                wp.launch(
                    single, dim=pos.shape[0], inputs=args, device=pos.device, record_tape=False
                )

    _run_lanes(lane, pos.device, threaded)


def _encode_backward(
    pos: wp.array,
    table: wp.array,
    grad_out: wp.array,
    grad_table: wp.array | None,
    grad_pos: wp.array | None,
    config: HashGridConfig,
    threaded: bool,
) -> None:
    """Accumulate table and/or position gradients (None skips one) from grad_out [N, L] vecF."""
    scalar = pos.dtype._wp_scalar_type_
    kernel = kernels.KERNELS["backward", scalar, config.features_per_level]
    flags = [int(grad_table is not None), int(grad_pos is not None)]
    lane_grad_pos = [grad_pos, None]  # lane 1 accumulates into its own buffer, added at the end
    if grad_pos is not None and config.num_levels > 1:
        lane_grad_pos[1] = wp.zeros(pos.shape[0], dtype=pos.dtype, device=pos.device)
    tail = lambda k: [grad_out, grad_table, *flags, lane_grad_pos[k]]  # noqa: E731
    _launch_levels(kernel, config, [pos, table], tail, threaded)
    if lane_grad_pos[1] is not None:
        args = [grad_pos, lane_grad_pos[1]]
        accumulate = kernels.KERNELS["accumulate", scalar]
        wp.launch(accumulate, dim=pos.shape[0], inputs=args, device=pos.device, record_tape=False)


def _vector_view(array: wp.array, shape: tuple[int, int], features: int) -> wp.array:
    """View a contiguous float array (and its grad) as a 2D array of ``vector(features)``."""
    dtype = wp.types.vector(features, array.dtype)
    row = features * wp.types.type_size_in_bytes(array.dtype)
    strides = (shape[1] * row, row)
    grad = None
    if array.grad is not None:
        grad = wp.array(
            ptr=array.grad.ptr, dtype=dtype, shape=shape, strides=strides, device=array.device
        )
    return wp.array(
        ptr=array.ptr, dtype=dtype, shape=shape, strides=strides, device=array.device, grad=grad
    )


class _NoDoubleBackward(torch.autograd.Function):
    """Passes a gradient through; differentiating it again raises a clear error."""

    @staticmethod
    def forward(ctx, grad: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        return grad.clone()

    @staticmethod
    def backward(ctx, *grads):
        raise RuntimeError(
            "hash_encode does not support double backward (its backward is a hand-written "
            "Warp kernel that is not itself differentiable); use create_graph=False"
        )


_SCRATCH = threading.local()


def _scratch(shape: tuple[int, int, int], like: torch.Tensor) -> torch.Tensor:
    """A reused per-thread [L, N, F] buffer (its contents are garbage). Reuse matters: a fresh
    multi-megabyte tensor is fresh pages, and faulting them in cost as much as a level's launch.
    Only the forward's output staging uses it; nothing that outlives the call is kept in it."""
    key = (shape, like.dtype, like.device)
    cached = getattr(_SCRATCH, "buffer", None)
    if cached is None or cached[0] != key:
        _SCRATCH.buffer = (key, torch.empty(shape, dtype=like.dtype, device=like.device))
    return _SCRATCH.buffer[1]


def _level_major_view(tensor: torch.Tensor, features: int) -> wp.array:
    """A [N, L] ``vecF`` Warp view of a contiguous [L, N, F] tensor: index ``[i, level]`` as the
    kernels do, memory level-major, so one level's launch reads or writes consecutive rows."""
    levels, n = tensor.shape[0], tensor.shape[1]
    dtype = wp.types.vector(features, _wp.float_type(tensor.dtype))
    row = features * tensor.element_size()
    _wp.init()
    return wp.array(
        ptr=tensor.data_ptr(),
        dtype=dtype,
        shape=(n, levels),
        strides=(row, n * row),
        device=wp.device_from_torch(tensor.device),
    )


def _wp_view(tensor: torch.Tensor | None, features: int) -> wp.array | None:
    """Zero-copy view of a [..., features] float tensor as an array of vectors (None: None)."""
    if tensor is None:
        return None
    return _wp.to_wp(tensor, wp.types.vector(features, _wp.float_type(tensor.dtype)))


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, positions, table, config: HashGridConfig, threaded: bool):
        n, levels, features = positions.shape[0], config.num_levels, config.features_per_level
        # Level-major scratch, then one transposing copy: a level's launch then writes whole
        # cache lines instead of F values per line of an [N, L * F] row (measured 1.25x on the
        # forward at N = 2^17, L = 16, F = 2, the copy included).
        scratch = _scratch((levels, n, features), table)
        out_wp = _level_major_view(scratch, features)
        _encode(_wp_view(positions, 3), _wp_view(table, features), out_wp, config, threaded)
        ctx.save_for_backward(positions, table)
        ctx.config, ctx.threaded = config, threaded
        # An explicit copy: reshape() would return a view of the reused scratch when N or L is 1.
        out = torch.empty(n, levels * features, dtype=table.dtype, device=table.device)
        out.view(n, levels, features).copy_(scratch.permute(1, 0, 2))
        return out

    @staticmethod
    def backward(ctx, grad_out):
        positions, table = ctx.saved_tensors
        config, features = ctx.config, ctx.config.features_per_level
        grad_pos = torch.zeros_like(positions) if ctx.needs_input_grad[0] else None
        grad_table = torch.zeros_like(table) if ctx.needs_input_grad[1] else None
        grad_out = grad_out.reshape(positions.shape[0], config.num_levels, features)
        _encode_backward(
            _wp_view(positions, 3),
            _wp_view(table, features),
            _wp_view(grad_out, features),
            _wp_view(grad_table, features),
            _wp_view(grad_pos, 3),
            config,
            ctx.threaded,
        )
        if torch.is_grad_enabled():  # create_graph=True: make a second backward fail loudly
            grad_table = None if grad_table is None else _NoDoubleBackward.apply(grad_table, table)
            grad_pos = None if grad_pos is None else _NoDoubleBackward.apply(grad_pos, positions)
        return grad_pos, grad_table, None, None


def hash_encode(
    positions: torch.Tensor,
    table: torch.Tensor,
    config: HashGridConfig,
    *,
    num_threads: int = 2,
) -> torch.Tensor:
    """Multiresolution hash encoding of points (differentiable, not twice).

    Args:
        positions: [N, 3] float32/float64, points in the unit cube; clamped to it, so the
            gradient w.r.t. a coordinate outside [0, 1] is zero. NaN/inf raise ValueError.
        table: [L, T, F] with the dtype and device of ``positions``.
        config: the encoding's hyper-parameters (L, T, F must match ``table``).
        num_threads: host threads on the CPU (1 or 2; ignored on CUDA). Results do not depend
            on it, bit for bit.

    Returns:
        [N, L * F] features (level l at columns l F .. l F + F - 1). Gradients flow to
        ``table`` and, only when ``positions.requires_grad``, to ``positions``.

    Raises:
        TypeError, ValueError: bad arguments (named in the message), before any launch.
    """
    if not isinstance(config, HashGridConfig):
        raise TypeError(f"config must be a HashGridConfig, got {type(config).__name__}")
    _checks.check_int("num_threads", num_threads, low=1, high=2)
    _checks.check_tensor("positions", positions, shape=[None, 3], dtypes=_checks.FLOATS)
    shape = [config.num_levels, config.table_size, config.features_per_level]
    _checks.check_tensor("table", table, shape=shape, dtypes=[positions.dtype])
    device = _checks.check_same_device(positions=positions, table=table)
    _checks.check_tensor("positions", positions, finite=True)
    threaded = num_threads == 2 and device.type == "cpu"
    return _HashEncode.apply(positions, table, config, threaded)


def _check_wp_array(name: str, array, dtypes: tuple, shape: tuple[int | None, ...]) -> None:
    if not isinstance(array, wp.array):
        raise TypeError(f"{name} must be a wp.array, got {type(array).__name__}")
    if array.dtype not in dtypes:
        raise TypeError(
            f"{name} must have dtype in {[wp.types.type_repr(d) for d in dtypes]}, "
            f"got {wp.types.type_repr(array.dtype)}"
        )
    if len(array.shape) != len(shape) or any(
        want is not None and want != got for want, got in zip(shape, array.shape, strict=True)
    ):
        raise ValueError(f"{name} must have shape {shape} (None: any), got {array.shape}")
    if not array.is_contiguous:
        raise ValueError(f"{name} must be contiguous")


def hash_encode_wp(
    positions: wp.array,
    table: wp.array,
    out: wp.array,
    config: HashGridConfig,
    tape: wp.Tape | None = None,
) -> wp.array:
    """Hash-encode on Warp arrays; with ``tape``, record the backward for ``tape.backward()``.

    Without a tape the levels run on two host threads (CPU); with one, on the calling thread,
    and the hand-written backward is recorded with ``tape.record_func``: it accumulates into
    ``table.grad`` and ``positions.grad`` where those exist, from ``out.grad``.

    Args:
        positions: [N] ``wp.vec3`` (or ``wp.vec3d``), points in the unit cube (clamped).
        table: [L, T, F] float32 (float64) array, contiguous.
        out: [N, L * F] float32 (float64) array, contiguous, overwritten with the features;
            it must have a gradient buffer when ``tape`` is given.
        config: the encoding's hyper-parameters.
        tape: the active ``wp.Tape`` to record the backward on, or None.

    Returns:
        ``out``.
    """
    if not isinstance(config, HashGridConfig):
        raise TypeError(f"config must be a HashGridConfig, got {type(config).__name__}")
    _check_wp_array("positions", positions, (wp.vec3f, wp.vec3d), (None,))
    scalar = positions.dtype._wp_scalar_type_
    n, levels, features = positions.shape[0], config.num_levels, config.features_per_level
    _check_wp_array("table", table, (scalar,), (levels, config.table_size, features))
    _check_wp_array("out", out, (scalar,), (n, config.output_dim))
    for name, array in (("table", table), ("out", out)):
        if array.device != positions.device:
            raise ValueError(f"{name} is on {array.device} but positions is on {positions.device}")
    if tape is not None and out.grad is None:
        raise ValueError("out must have a gradient buffer (requires_grad=True) when tape is given")
    if n and not bool(torch.isfinite(wp.to_torch(positions, requires_grad=False)).all()):
        raise ValueError("positions must be finite (no NaN or inf)")

    table_v = _vector_view(table, (levels, config.table_size), features)
    out_v = _vector_view(out, (n, levels), features)
    _encode(positions, table_v, out_v, config, threaded=tape is None and positions.device.is_cpu)
    if tape is not None:

        def backward() -> None:
            _encode_backward(
                positions, table_v, out_v.grad, table_v.grad, positions.grad, config, threaded=False
            )

        tape.record_func(backward, [a for a in (positions, table, out) if a.grad is not None])
    return out


class HashEncoding(torch.nn.Module):
    """A hash-grid encoding owning its ``[L, T, F]`` table parameter.

    Args:
        config: the encoding's hyper-parameters.
        generator: the random generator for the table's uniform(-1e-4, 1e-4) init.
    """

    def __init__(
        self, config: HashGridConfig | None = None, generator: torch.Generator | None = None
    ):
        super().__init__()
        self.config = config if config is not None else HashGridConfig()
        self.table = torch.nn.Parameter(init_hash_table(self.config, generator))

    @property
    def output_dim(self) -> int:
        """L * F."""
        return self.config.output_dim

    def forward(self, positions: torch.Tensor) -> torch.Tensor:
        """[N, 3] points in the unit cube -> [N, L * F] features."""
        return hash_encode(positions, self.table, self.config)
