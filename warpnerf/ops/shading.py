"""Lambertian shading with a random per-batch light: differentiable torch ops and Warp launchers.

``lambertian_shade`` computes rgb = albedo * (ambient + (1 - ambient) * relu(n_hat . l_hat)) per
point (a sample or a ray), normalising the normals inside (they may arrive unnormalised, e.g.
-grad sigma; a zero normal gives ambient only). ``textureless_shade`` is the same for a white
surface (albedo = 1), DreamFusion's "textureless" render. Gradients flow to albedo and normals;
the light directions get none (they are sampled). ambient = 0.35 is the benchmark's shading.

The kernels are straight-line, so their backward is Warp's generated adjoint: an ``adjoint=True``
launch in the torch op, and a ``tape.record_func`` entry in the Warp-level launchers.
"""

from __future__ import annotations

import torch
import warp as wp
from torch.autograd.function import once_differentiable

from warpnerf import _checks, _wp
from warpnerf.kernels import shading as kernels


def _check_inputs(albedo, normals, light_dirs, batch_index, ambient, eps):
    """Validate every argument (albedo may be None); returns (ambient, eps) as floats."""
    _checks.check_tensor("normals", normals, shape=[None, 3], dtypes=_checks.FLOATS)
    n, dtype, device = normals.shape[0], normals.dtype, normals.device
    _checks.check_tensor("normals", normals, finite=True)
    if albedo is not None:
        _checks.check_tensor("albedo", albedo, shape=[n, 3], dtypes=[dtype], device=device)
        _checks.check_tensor("albedo", albedo, finite=True)
    _checks.check_tensor("light_dirs", light_dirs, shape=[None, 3], dtypes=[dtype], device=device)
    if light_dirs.shape[0] < 1:
        raise ValueError("light_dirs must have at least one row [B >= 1, 3]")
    _checks.check_tensor("light_dirs", light_dirs, finite=True)
    if float(light_dirs.detach().norm(dim=1).min()) <= 1e-12:
        raise ValueError("light_dirs must have non-zero rows (directions)")
    _checks.check_tensor("batch_index", batch_index, shape=[n], dtypes=[torch.int32], device=device)
    if n:
        lo, hi = torch.stack(torch.aminmax(batch_index)).tolist()
        if lo < 0 or hi >= light_dirs.shape[0]:
            raise ValueError(
                f"batch_index must be in [0, {light_dirs.shape[0] - 1}], got [{lo}, {hi}]"
            )
    ambient = _checks.check_float("ambient", ambient, low=0.0, high=1.0)
    eps = _checks.check_float("eps", eps, positive=True)
    return ambient, eps


def _launch(kernel, tensors: list, ambient: float, eps: float, out, adj=None) -> None:
    """Forward launch, or (``adj`` = (adj_inputs, adj_out)) the generated adjoint launch."""
    scalar = tensors[0].dtype
    inputs = [*tensors, scalar(ambient), scalar(eps)]
    kwargs = dict(dim=out.shape[0], inputs=inputs, outputs=[out], device=out.device)
    if adj is not None:
        adj_inputs = [*adj[0], scalar(0.0), scalar(0.0)]
        kwargs.update(adj_inputs=adj_inputs, adj_outputs=[adj[1]], adjoint=True)
    if out.shape[0]:
        wp.launch(kernel, record_tape=False, **kwargs)


class _Shade(torch.autograd.Function):
    """Shared by both variants: ``albedo`` None selects the textureless kernel."""

    @staticmethod
    def forward(ctx, albedo, normals, light_dirs, batch_index, ambient, eps):
        rgb = torch.empty_like(normals)
        wps = [_wp.to_wp(t) for t in (normals, light_dirs, batch_index)]
        if albedo is not None:
            wps.insert(0, _wp.to_wp(albedo))
        kernel = kernels.textureless_kernel if albedo is None else kernels.lambertian_kernel
        _launch(kernel, wps, ambient, eps, _wp.to_wp(rgb))
        ctx.save_for_backward(albedo, normals, light_dirs, batch_index, rgb)
        ctx.ambient, ctx.eps = ambient, eps
        return rgb

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rgb):
        albedo, normals, light_dirs, batch_index, rgb = ctx.saved_tensors
        g_normals = torch.zeros_like(normals)
        wps = [_wp.to_wp(t) for t in (normals, light_dirs, batch_index)]
        adj = [_wp.to_wp(g_normals), None, None]
        g_albedo = None
        if albedo is not None:
            g_albedo = torch.zeros_like(albedo)
            wps.insert(0, _wp.to_wp(albedo))
            adj.insert(0, _wp.to_wp(g_albedo))
        kernel = kernels.textureless_kernel if albedo is None else kernels.lambertian_kernel
        adj_out = _wp.to_wp(g_rgb.contiguous())
        _launch(kernel, wps, ctx.ambient, ctx.eps, _wp.to_wp(rgb), adj=(adj, adj_out))
        return g_albedo, g_normals, None, None, None, None


def lambertian_shade(
    albedo: torch.Tensor,
    normals: torch.Tensor,
    light_dirs: torch.Tensor,
    batch_index: torch.Tensor,
    *,
    ambient: float = 0.35,
    eps: float = 1e-6,
) -> torch.Tensor:
    """Lambertian shading of points lit by their batch element's light.

    Args:
        albedo: [N, 3] surface color, float32 or float64.
        normals: [N, 3] normals, any length (normalised inside as n / sqrt(|n|^2 + eps^2)).
        light_dirs: [B, 3] directions towards the light (normalised inside; no gradient).
        batch_index: [N] int32 in [0, B): the batch element (light) of each point.
        ambient: ambient fraction in [0, 1].
        eps: > 0, smooths the normalisation at n = 0.

    Returns:
        rgb [N, 3] = albedo * (ambient + (1 - ambient) * max(0, n_hat . l_hat)); differentiable
        w.r.t. albedo and normals (the relu's gradient is 0 at exactly 0).
    """
    ambient, eps = _check_inputs(albedo, normals, light_dirs, batch_index, ambient, eps)
    return _Shade.apply(albedo, normals, light_dirs.detach(), batch_index, ambient, eps)


def textureless_shade(
    normals: torch.Tensor,
    light_dirs: torch.Tensor,
    batch_index: torch.Tensor,
    *,
    ambient: float = 0.35,
    eps: float = 1e-6,
) -> torch.Tensor:
    """``lambertian_shade`` of a white surface: rgb [N, 3] with the shading factor in all three
    channels; differentiable w.r.t. normals. Arguments as in ``lambertian_shade``."""
    ambient, eps = _check_inputs(None, normals, light_dirs, batch_index, ambient, eps)
    return _Shade.apply(None, normals, light_dirs.detach(), batch_index, ambient, eps)


def _shade_wp(albedo, normals, light_dirs, batch_index, ambient, eps, tape):
    views = dict(normals=normals, light_dirs=light_dirs, batch_index=batch_index)
    if albedo is not None:
        views["albedo"] = albedo
    for name, arr in views.items():
        if not isinstance(arr, wp.array):
            raise TypeError(f"{name} must be a wp.array, got {type(arr).__name__}")
    if tape is not None and not isinstance(tape, wp.Tape):
        raise TypeError(f"tape must be a wp.Tape or None, got {type(tape).__name__}")
    t = {name: wp.to_torch(arr, requires_grad=False) for name, arr in views.items()}
    ambient, eps = _check_inputs(
        t.get("albedo"), t["normals"], t["light_dirs"], t["batch_index"], ambient, eps
    )
    if albedo is None:
        kernel, differentiable = kernels.textureless_kernel, [normals]
    else:
        kernel, differentiable = kernels.lambertian_kernel, [albedo, normals]
    inputs = [*differentiable, light_dirs, batch_index]
    rgb = wp.empty(
        normals.shape, dtype=normals.dtype, device=normals.device, requires_grad=tape is not None
    )
    _launch(kernel, inputs, ambient, eps, rgb)
    if tape is not None:

        def backward() -> None:  # the light and batch_index get no gradient
            adj = [a.grad for a in differentiable] + [None, None]
            _launch(kernel, inputs, ambient, eps, rgb, adj=(adj, rgb.grad))

        with_grad = [a for a in differentiable if a.grad is not None]
        tape.record_func(backward=backward, arrays=[*with_grad, rgb])
    return rgb


def lambertian_shade_wp(
    albedo: wp.array,
    normals: wp.array,
    light_dirs: wp.array,
    batch_index: wp.array,
    *,
    ambient: float = 0.35,
    eps: float = 1e-6,
    tape: wp.Tape | None = None,
) -> wp.array:
    """Warp-level ``lambertian_shade`` for chaining inside one ``wp.Tape``.

    Args as ``lambertian_shade`` but Warp arrays: albedo, normals [N, 3] and light_dirs [B, 3]
    as 2D float arrays, batch_index [N] int32. With ``tape`` given, the adjoint launch is
    recorded with ``tape.record_func`` (accumulating into albedo.grad / normals.grad where they
    exist) and the returned rgb [N, 3] has a gradient buffer.
    """
    return _shade_wp(albedo, normals, light_dirs, batch_index, ambient, eps, tape)


def textureless_shade_wp(
    normals: wp.array,
    light_dirs: wp.array,
    batch_index: wp.array,
    *,
    ambient: float = 0.35,
    eps: float = 1e-6,
    tape: wp.Tape | None = None,
) -> wp.array:
    """Warp-level ``textureless_shade``; arguments as ``lambertian_shade_wp`` without albedo."""
    return _shade_wp(None, normals, light_dirs, batch_index, ambient, eps, tape)
