"""TensoRF's vector-matrix (VM) factor sampling as a differentiable torch op over Warp kernels.

Public API: ``vm_sample(points, planes, lines, reduce=False)``: points ``[M, 3]`` in the unit
cube, plane factors ``[3, N + 1, N + 1, R]`` and line factors ``[3, N + 1, R]`` ->
``[M, 3 R]`` features (``reduce=False``: every component-rank term ``P_mr(a, b) L_mr(c)``,
component-major) or ``[M]`` (``reduce=True``: their sum, TensoRF's density feature). A torch
autograd op: gradients to both factors and, only when ``points.requires_grad``, to the points.
``init_vm_factors`` draws a fresh pair of factors.

The conventions (clamping to the unit cube, N cells and N + 1 vertices per axis, the three
components' axes, the factor layouts) are documented once, in ``warpnerf.kernels.tensorf``.

Execution: one launch over the points for the forward and one for the backward, zero-copy on
the tensors' device (``wp.from_torch``). The backward is a hand-written kernel (Warp's tape
cannot differentiate the rank loop, whose trip count is a runtime value); it scatter-adds the
factor gradients with atomics, exact and deterministic on the CPU where a launch is one thread.
Double backward is not supported (it raises).
"""

from __future__ import annotations

import torch
import warp as wp

from warpnerf import _checks, _wp
from warpnerf.kernels import tensorf as kernels


def init_vm_factors(
    resolution: int,
    rank: int,
    scale: float,
    generator: torch.Generator | None = None,
    *,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str = "cpu",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Fresh ``planes [3, N + 1, N + 1, R]`` and ``lines [3, N + 1, R]``, ``scale * N(0, 1)``
    (TensoRF's init), drawn on the CPU from ``generator`` (the same values on every device)."""
    _checks.check_int("resolution", resolution, low=1)
    _checks.check_int("rank", rank, low=1)
    _checks.check_float("scale", scale, low=0.0)
    v = resolution + 1
    planes = torch.randn(3, v, v, rank, generator=generator, dtype=dtype) * scale
    lines = torch.randn(3, v, rank, generator=generator, dtype=dtype) * scale
    return planes.to(device), lines.to(device)


class _NoDoubleBackward(torch.autograd.Function):
    """Passes a gradient through; differentiating it again raises a clear error."""

    @staticmethod
    def forward(ctx, grad: torch.Tensor, *inputs: torch.Tensor) -> torch.Tensor:
        return grad.clone()

    @staticmethod
    def backward(ctx, *grads):
        raise RuntimeError(
            "vm_sample does not support double backward (its backward is a hand-written Warp "
            "kernel that is not itself differentiable); use create_graph=False"
        )


def _chunked(tensor: torch.Tensor, k: int) -> wp.array:
    """Zero-copy view of a [..., R] float tensor as a [..., R / K] array of ``vector(K)``."""
    scalar = _wp.float_type(tensor.dtype)
    shape = (*tensor.shape[:-1], tensor.shape[-1] // k, k)
    return _wp.to_wp(tensor.reshape(shape), wp.types.vector(k, scalar))


def _dummy(dtype, ndim: int, device: str) -> wp.array:
    """A one-element array standing in for an output or gradient a launch does not touch."""
    return wp.zeros((1,) * ndim, dtype=dtype, device=device)


class _VMSample(torch.autograd.Function):
    @staticmethod
    def forward(ctx, points, planes, lines, reduce: bool):
        n, rank = points.shape[0], planes.shape[3]
        res, k = planes.shape[1] - 1, kernels.chunk_size(rank)
        scalar = _wp.float_type(planes.dtype)
        device = _wp.wp_device(planes.device)
        out = torch.empty((n,) if reduce else (n, 3 * rank), dtype=planes.dtype,
                          device=planes.device)  # fmt: skip
        if n:
            vec = wp.types.vector(k, scalar)
            out_sum = _wp.to_wp(out) if reduce else _dummy(scalar, 1, device)
            out_terms = _dummy(vec, 2, device) if reduce else _chunked(out, k)
            args = [
                _wp.to_wp(points, wp.types.vector(3, scalar)),
                _chunked(planes, k),
                _chunked(lines, k),
                res,
                int(reduce),
                out_sum,
                out_terms,
            ]
            kernel = kernels.KERNELS["forward", scalar, k]
            wp.launch(kernel, dim=n, inputs=args, device=device, record_tape=False)
        ctx.save_for_backward(points, planes, lines)
        ctx.reduce = reduce
        return out

    @staticmethod
    def backward(ctx, grad_out):
        points, planes, lines = ctx.saved_tensors
        want_points = ctx.needs_input_grad[0]
        want_factors = ctx.needs_input_grad[1] or ctx.needs_input_grad[2]
        grad_points = torch.zeros_like(points) if want_points else None
        grad_planes = torch.zeros_like(planes) if want_factors else None
        grad_lines = torch.zeros_like(lines) if want_factors else None
        n, rank = points.shape[0], planes.shape[3]
        if n and (want_points or want_factors):
            k = kernels.chunk_size(rank)
            scalar = _wp.float_type(planes.dtype)
            vec, vec3 = wp.types.vector(k, scalar), wp.types.vector(3, scalar)
            device = _wp.wp_device(planes.device)
            grad_out = grad_out.contiguous()  # y.sum()'s gradient has zero strides
            args = [
                _wp.to_wp(points, vec3),
                _chunked(planes, k),
                _chunked(lines, k),
                planes.shape[1] - 1,
                int(ctx.reduce),
                _wp.to_wp(grad_out) if ctx.reduce else _dummy(scalar, 1, device),
                _dummy(vec, 2, device) if ctx.reduce else _chunked(grad_out, k),
                _chunked(grad_planes, k) if want_factors else _dummy(vec, 4, device),
                _chunked(grad_lines, k) if want_factors else _dummy(vec, 3, device),
                int(want_factors),
                int(want_points),
                _wp.to_wp(grad_points, vec3) if want_points else _dummy(vec3, 1, device),
            ]
            kernel = kernels.KERNELS["backward", scalar, k]
            wp.launch(kernel, dim=n, inputs=args, device=device, record_tape=False)
        if torch.is_grad_enabled():  # create_graph=True: make a second backward fail loudly
            guard = _NoDoubleBackward.apply
            grad_points = None if grad_points is None else guard(grad_points, points)
            grad_planes = None if grad_planes is None else guard(grad_planes, planes)
            grad_lines = None if grad_lines is None else guard(grad_lines, lines)
        if not ctx.needs_input_grad[1]:
            grad_planes = None
        if not ctx.needs_input_grad[2]:
            grad_lines = None
        return grad_points, grad_planes, grad_lines, None


def vm_sample(
    points: torch.Tensor,
    planes: torch.Tensor,
    lines: torch.Tensor,
    *,
    reduce: bool = False,
) -> torch.Tensor:
    """Sample the VM factors at points (differentiable, not twice).

    Args:
        points: [M, 3] float32/float64, points in the unit cube; clamped to it, so the gradient
            w.r.t. a coordinate outside [0, 1] is zero. NaN/inf raise ValueError.
        planes: [3, N + 1, N + 1, R] plane factors, N >= 1, with the dtype and device of
            ``points``.
        lines: [3, N + 1, R] line factors, same dtype and device.
        reduce: return the sum over components and ranks ([M]) instead of every term.

    Returns:
        [M, 3 R] (component m, rank r at column m R + r) or, with ``reduce``, [M]. Gradients
        flow to ``planes`` and ``lines`` and, only when ``points.requires_grad``, to ``points``.

    Raises:
        TypeError, ValueError: bad arguments (named in the message), before any launch.
    """
    _checks.check_tensor("points", points, shape=[None, 3], dtypes=_checks.FLOATS)
    _checks.check_tensor("planes", planes, shape=[3, None, None, None], dtypes=[points.dtype])
    v, rank = planes.shape[1], planes.shape[3]
    if v < 2 or planes.shape[2] != v or rank < 1:
        raise ValueError(
            f"planes must have shape [3, N + 1, N + 1, R] with N >= 1, R >= 1, "
            f"got {list(planes.shape)}"
        )
    _checks.check_tensor("lines", lines, shape=[3, v, rank], dtypes=[points.dtype])
    if not isinstance(reduce, bool):
        raise TypeError(f"reduce must be a bool, got {type(reduce).__name__}")
    _checks.check_same_device(points=points, planes=planes, lines=lines)
    _checks.check_tensor("points", points, finite=True)
    return _VMSample.apply(points.contiguous(), planes.contiguous(), lines.contiguous(), reduce)
