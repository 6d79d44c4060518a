"""Surface normals of a density field: n = -grad(sigma) / |grad(sigma)|.

Two ways to get grad(sigma) for any ``sigma_fn(points [M, 3]) -> [M]``:

- ``finite_difference_gradient``: central differences, 6 evaluations per point in ONE batched
  call of ``sigma_fn`` on [6M, 3] points. Plain torch ops on sigma_fn's outputs, so the result
  is differentiable w.r.t. the field's parameters (and the points) with only a first-order
  backward through the field. This is the default for training (an orientation or shading loss
  needs d(normal)/d(params), and the hash encoding has no double backward).
- ``analytic_gradient``: ``torch.autograd.grad(sigma, x, create_graph=False)``, for a sigma_fn
  differentiable in x (the hash encoding provides position gradients). 1 forward + 1 backward,
  exact up to rounding, but the result is detached from the field's parameters: use it for
  evaluation, export and visualisation.

Measured (``tests/test_normals.py`` asserts bounds a few times above these): 4096 points on
shells of radius 0.3-0.7 around an analytic sphere sigma = 10 softplus(20 (0.5 - |x|)), true
normal x/|x|, angle by atan2(|a x b|, a . b):

==============================  ==========================  ==================
method                          angular error, float32      float64
==============================  ==========================  ==================
analytic (autograd)             max 5e-6 deg                max 1e-14 deg
central differences, h = 1e-2   max 0.12 deg (O(h^2) bias)  max 0.12 deg
central differences, h = 1e-3   max 4e-3 deg                max 1e-3 deg
central differences, h = 1e-4   max 0.03 deg (rounding)     max 1e-5 deg
==============================  ==========================  ==================

In float32 the rounding error grows like eps_32 |sigma| / (h |grad sigma|) and the bias like h^2,
so h = 1e-3 (the default) is the sweet spot for a smooth field in the unit cube. On a grid field
the picture changes: for the same sphere stored in a dense 32^3 trilinear grid (the hash-grid
twin with one level), the analytic gradient is discontinuous at cell faces (max 6.7 deg, mean
2.1 deg), central differences with h = 1e-3 equal it inside cells, and h = one cell (1/16 here)
averages across faces: max 0.6 deg, mean 0.2 deg. So for a trained hash grid, h of about the
finest level's cell that carries the surface gives the smoother normals.

Cost (hash-grid torch twin, L = 8, T = 2^16, + linear head, 16384 points, CPU, medians,
relative to one forward evaluation of the field): central differences 7x forward only and 14x
with the backward to the parameters (6 evaluations per point); analytic 1.7x (1 forward +
1 backward to the points), with no gradient to the parameters. Finite differences are the
default for training because they need no double backward; analytic normals are the cheap,
exact choice for evaluation and export.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from warpnerf import _checks

SigmaFn = Callable[[torch.Tensor], torch.Tensor]


def _check_points(points: torch.Tensor) -> None:
    _checks.check_tensor("points", points, shape=[None, 3], dtypes=_checks.FLOATS, finite=True)


def _call(sigma_fn: SigmaFn, points: torch.Tensor) -> torch.Tensor:
    if not callable(sigma_fn):
        raise TypeError(f"sigma_fn must be callable, got {type(sigma_fn).__name__}")
    sigma = sigma_fn(points)
    if not isinstance(sigma, torch.Tensor) or sigma.shape != (points.shape[0],):
        got = list(sigma.shape) if isinstance(sigma, torch.Tensor) else type(sigma).__name__
        raise ValueError(f"sigma_fn must map points [M, 3] to densities [M], got {got}")
    return sigma


def normals_from_gradient(grad: torch.Tensor, *, eps: float = 1e-12) -> torch.Tensor:
    """Unit normals [M, 3] = -grad / max(|grad|, eps) (zero where the gradient vanishes)."""
    _checks.check_tensor("grad", grad, shape=[None, 3], dtypes=_checks.FLOATS)
    eps = _checks.check_float("eps", eps, positive=True)
    length = torch.linalg.vector_norm(grad, dim=-1, keepdim=True).clamp_min(eps)
    return -grad / length


def finite_difference_gradient(
    sigma_fn: SigmaFn, points: torch.Tensor, *, step: float = 1e-3
) -> torch.Tensor:
    """grad(sigma) [M, 3] by central differences (sigma(x + h e_k) - sigma(x - h e_k)) / 2h.

    Args:
        sigma_fn: densities of points [6M, 3] -> [6M]; called once.
        points: [M, 3] float32/float64, finite.
        step: h > 0, in the units of ``points``.

    Returns:
        [M, 3], differentiable through sigma_fn (parameters and points), first order only.
    """
    _check_points(points)
    step = _checks.check_float("step", step, positive=True)
    offsets = torch.eye(3, dtype=points.dtype, device=points.device) * step
    shifted = torch.cat([points[None] + offsets[:, None], points[None] - offsets[:, None]])
    sigma = _call(sigma_fn, shifted.reshape(-1, 3)).reshape(2, 3, points.shape[0])
    return ((sigma[0] - sigma[1]) / (2.0 * step)).T


def analytic_gradient(sigma_fn: SigmaFn, points: torch.Tensor) -> torch.Tensor:
    """grad(sigma) [M, 3] by autograd w.r.t. the points (``create_graph=False``).

    Args:
        sigma_fn: densities [M, 3] -> [M], differentiable w.r.t. its input.
        points: [M, 3] float32/float64, finite.

    Returns:
        [M, 3], detached (no gradient to the field's parameters).
    """
    _check_points(points)
    x = points.detach().requires_grad_(True)
    with torch.enable_grad():
        sigma = _call(sigma_fn, x)
        if not sigma.requires_grad:
            raise ValueError("sigma_fn's output does not depend differentiably on the points")
        (grad,) = torch.autograd.grad(sigma, x, torch.ones_like(sigma), create_graph=False)
    return grad


def finite_difference_normals(
    sigma_fn: SigmaFn, points: torch.Tensor, *, step: float = 1e-3, eps: float = 1e-12
) -> torch.Tensor:
    """Unit normals [M, 3] = -grad/|grad| with central differences (differentiable)."""
    grad = finite_difference_gradient(sigma_fn, points, step=step)
    return normals_from_gradient(grad, eps=eps)


def analytic_normals(
    sigma_fn: SigmaFn, points: torch.Tensor, *, eps: float = 1e-12
) -> torch.Tensor:
    """Unit normals [M, 3] = -grad/|grad| with autograd position gradients (detached)."""
    return normals_from_gradient(analytic_gradient(sigma_fn, points), eps=eps)


def forward_difference_gradient(
    sigma_fn: SigmaFn, points: torch.Tensor, sigma: torch.Tensor, *, step: float = 1e-3
) -> torch.Tensor:
    """grad(sigma) [M, 3] by forward differences (sigma(x + h e_k) - sigma(x)) / h.

    Half the cost of central differences when sigma(x) is already known (a renderer has it):
    3 evaluations per point in ONE call of ``sigma_fn`` on [3M, 3] points. First-order
    accurate (bias O(h) instead of O(h^2)), which is plenty for shading.

    Args:
        sigma_fn: densities of points [3M, 3] -> [3M]; called once.
        points: [M, 3] float32/float64, finite.
        sigma: [M] the densities at ``points`` (differentiable; its graph is kept).
        step: h > 0, in the units of ``points``.

    Returns:
        [M, 3], differentiable through sigma_fn and ``sigma``, first order only.
    """
    _check_points(points)
    _checks.check_tensor("sigma", sigma, shape=[points.shape[0]], dtypes=_checks.FLOATS)
    h = _checks.check_float("step", step, positive=True)
    offsets = h * torch.eye(3, dtype=points.dtype, device=points.device)
    shifted = (points[None, :, :] + offsets[:, None, :]).reshape(-1, 3)
    ahead = _call(sigma_fn, shifted).reshape(3, -1)
    return ((ahead - sigma[None, :]) / h).transpose(0, 1)


def forward_difference_normals(
    sigma_fn: SigmaFn,
    points: torch.Tensor,
    sigma: torch.Tensor,
    *,
    step: float = 1e-3,
    eps: float = 1e-12,
) -> torch.Tensor:
    """Unit normals [M, 3] = -grad/|grad| with forward differences (differentiable)."""
    grad = forward_difference_gradient(sigma_fn, points, sigma, step=step)
    return normals_from_gradient(grad, eps=eps)
