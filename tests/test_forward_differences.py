"""Forward-difference gradients and normals (``warpnerf.normals``) against analytic answers.

The leading error of (f(x + h e_k) - f(x)) / h is (h / 2) f_kk(x), so on a smooth function
with a known Hessian the difference minus that term is O(h^2): that checks both the order and
the constant, which a plain "error < C h" bound would not.
"""

from __future__ import annotations

import pytest
import torch

from warpnerf import normals as nm

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def smooth(x: torch.Tensor) -> torch.Tensor:
    """f = sin(x) cos(2y) + exp(z / 2) + xyz."""
    return torch.sin(x[:, 0]) * torch.cos(2 * x[:, 1]) + torch.exp(0.5 * x[:, 2]) + x.prod(1)


def smooth_gradient(x: torch.Tensor) -> torch.Tensor:
    a, b, c = x.unbind(1)
    return torch.stack(
        [
            torch.cos(a) * torch.cos(2 * b) + b * c,
            -2 * torch.sin(a) * torch.sin(2 * b) + a * c,
            0.5 * torch.exp(0.5 * c) + a * b,
        ],
        1,
    )


def smooth_hessian_diagonal(x: torch.Tensor) -> torch.Tensor:
    a, b, c = x.unbind(1)
    return torch.stack(
        [
            -torch.sin(a) * torch.cos(2 * b),
            -4 * torch.sin(a) * torch.cos(2 * b),
            0.25 * torch.exp(0.5 * c),
        ],
        1,
    )


def points(n: int, dtype=torch.float64, device="cpu", seed=0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1).to(device, dtype)


def sphere(x: torch.Tensor, center: torch.Tensor | None = None) -> torch.Tensor:
    """sigma = 10 softplus(20 (0.5 - |x - c|)): outward normal (x - c) / |x - c|."""
    r = torch.linalg.vector_norm(x if center is None else x - center, dim=-1)
    return 10 * torch.nn.functional.softplus(20 * (0.5 - r))


@pytest.mark.parametrize("step", [1e-2, 3e-3, 1e-3])
def test_gradient_error_is_the_first_order_term(device, step):
    x = points(500, device=device)
    fd = nm.forward_difference_gradient(smooth, x, smooth(x), step=step)
    exact = smooth_gradient(x)
    leading = 0.5 * step * smooth_hessian_diagonal(x)
    # Lagrange remainder h^2/6 f_kkk(xi) with |f_kkk| <= 8 sin(1) < 6.8 on [-1, 1]^3: below
    # 1.13 h^2 (measured 1.117 h^2); rounding adds ~1e-16 / h.
    assert float((fd - exact - leading).abs().max()) < 1.4 * step**2 + 1e-12 / step
    assert float((fd - exact).abs().max()) > 0.1 * step  # the O(h) term is really there


def test_gradient_error_halves_with_the_step():
    x = points(500)
    errors = [
        float(
            (nm.forward_difference_gradient(smooth, x, smooth(x), step=h) - smooth_gradient(x))
            .abs()
            .max()
        )
        for h in (4e-3, 2e-3, 1e-3)
    ]
    for coarse, fine in zip(errors[:-1], errors[1:], strict=True):
        assert 1.8 < coarse / fine < 2.2


@pytest.mark.parametrize(
    "dtype,step,bound", [(torch.float32, 1e-3, 1.0), (torch.float64, 1e-4, 0.1)]
)
def test_normals_of_a_sphere(device, dtype, step, bound):
    """Angle to the true normal x/|x| on shells of radius 0.3-0.7; measured maxima (degrees):
    h = 1e-2: 3.6, h = 1e-3: 0.37 (float32 and float64 alike: the O(h) bias), float64
    h = 1e-4: 0.037 (float32 at 1e-4: 0.083, rounding). Central differences: 0.12 at 1e-2."""
    g = torch.Generator().manual_seed(2)
    d = torch.randn(2048, 3, generator=g, dtype=torch.float64)
    r = 0.3 + 0.4 * torch.rand(2048, 1, generator=g, dtype=torch.float64)
    x = (d / d.norm(dim=1, keepdim=True) * r).to(device, dtype)
    n = nm.forward_difference_normals(sphere, x, sphere(x), step=step)
    assert n.dtype == dtype and n.shape == x.shape
    torch.testing.assert_close(n.norm(dim=1), torch.ones(2048, device=device, dtype=dtype))
    truth = x.double() / x.double().norm(dim=1, keepdim=True)
    cross = torch.linalg.cross(n.double(), truth).norm(dim=1)
    angle = torch.rad2deg(torch.atan2(cross, (n.double() * truth).sum(1)))
    assert float(angle.max()) < bound


def test_sigma_fn_is_called_once_on_3m_points():
    calls = []

    def counting(p):
        calls.append(p.shape)
        return smooth(p)

    x = points(7)
    nm.forward_difference_gradient(counting, x, smooth(x))
    assert calls == [torch.Size([21, 3])]


def test_gradcheck_wrt_parameters_and_points():
    x = points(5, seed=3)
    center = torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64, requires_grad=True)
    scale = torch.tensor(1.3, dtype=torch.float64, requires_grad=True)

    def field(p, c, s):
        return s * sphere(p, c)

    def normals_of(c, s):
        return nm.forward_difference_normals(lambda p: field(p, c, s), x, field(x, c, s), step=1e-3)

    def gradient_of(p):
        return nm.forward_difference_gradient(
            lambda q: field(q, center.detach(), 1.0), p, field(p, center.detach(), 1.0)
        )

    assert torch.autograd.gradcheck(normals_of, (center, scale))
    assert torch.autograd.gradcheck(gradient_of, (x.clone().requires_grad_(True),))
    # the sample's own sigma carries gradient: the scale reaches the gradient through both terms
    grad = nm.forward_difference_gradient(
        lambda p: field(p, center, scale), x, field(x, center, scale)
    )
    (d_scale,) = torch.autograd.grad(grad.sum(), scale)
    unit = nm.forward_difference_gradient(lambda p: sphere(p, center), x, sphere(x, center))
    torch.testing.assert_close(d_scale, unit.sum().detach())


def test_empty_points():
    x = torch.zeros(0, 3)
    assert nm.forward_difference_gradient(smooth, x, smooth(x)).shape == (0, 3)
    assert nm.forward_difference_normals(smooth, x, smooth(x)).shape == (0, 3)


def test_bad_input_names_the_argument():
    x = points(4)
    sigma = smooth(x)
    cases = [
        (dict(points=x[:, :2]), ValueError, "points"),
        (dict(points=x.to(torch.int64)), TypeError, "points"),
        (dict(points=torch.full((4, 3), float("nan"))), ValueError, "points"),
        (dict(sigma=sigma[:3]), ValueError, "sigma"),
        (dict(sigma=sigma.to(torch.int64)), TypeError, "sigma"),
        (dict(sigma_fn="sphere"), TypeError, "sigma_fn"),
        (dict(sigma_fn=lambda p: p), ValueError, "sigma_fn"),
        (dict(step=0.0), ValueError, "step"),
        (dict(step="1e-3"), TypeError, "step"),
    ]
    for fn in (nm.forward_difference_gradient, nm.forward_difference_normals):
        for change, error, name in cases:
            args = dict(sigma_fn=smooth, points=x, sigma=sigma, step=1e-3) | change
            with pytest.raises(error, match=name):
                fn(args["sigma_fn"], args["points"], args["sigma"], step=args["step"])
    with pytest.raises(ValueError, match="eps"):
        nm.forward_difference_normals(smooth, x, sigma, eps=0.0)
