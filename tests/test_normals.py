"""Normals of density fields: analytic sphere, a hash-grid field, differentiability, errors."""

from __future__ import annotations

import pytest
import torch

from warpnerf import normals as nm


def sphere(x: torch.Tensor, center: torch.Tensor | None = None) -> torch.Tensor:
    """sigma = 10 softplus(20 (0.5 - |x - c|)): outward normal (x - c) / |x - c|."""
    r = torch.linalg.vector_norm(x if center is None else x - center, dim=-1)
    return 10 * torch.nn.functional.softplus(20 * (0.5 - r))


def shell_points(n: int, device, dtype, seed=0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    r = 0.3 + 0.4 * torch.rand(n, 1, generator=g, dtype=torch.float64)
    return (d / d.norm(dim=1, keepdim=True) * r).to(device=device, dtype=dtype)


def angle_deg(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a, b = a.double(), b.double() / b.double().norm(dim=1, keepdim=True)
    return torch.rad2deg(torch.atan2(torch.linalg.cross(a, b).norm(dim=1), (a * b).sum(1)))


# Bounds about 3x the measured maxima in the module docstring of warpnerf.normals.
BOUNDS = {
    (torch.float32, "analytic", None): 2e-5,
    (torch.float32, "fd", 1e-2): 0.4,
    (torch.float32, "fd", 1e-3): 1.5e-2,
    (torch.float64, "analytic", None): 1e-10,
    (torch.float64, "fd", 1e-3): 4e-3,
    (torch.float64, "fd", 1e-4): 4e-5,
}


@pytest.mark.parametrize("key", list(BOUNDS), ids=lambda k: f"{str(k[0])[6:]}-{k[1]}-{k[2]}")
def test_sphere_normals(device, key):
    dtype, method, step = key
    x = shell_points(2048, device, dtype)
    if method == "analytic":
        n = nm.analytic_normals(sphere, x)
    else:
        n = nm.finite_difference_normals(sphere, x, step=step)
    assert n.dtype == dtype and n.shape == x.shape
    torch.testing.assert_close(n.norm(dim=1), torch.ones(2048, device=device, dtype=dtype))
    assert float(angle_deg(n, x).max()) < BOUNDS[key]


def test_fd_is_differentiable_wrt_field_parameters(device):
    center = torch.tensor([0.05, -0.02, 0.01], dtype=torch.float64, device=device)
    center.requires_grad_()
    x = shell_points(6, device, torch.float64, seed=1)
    assert torch.autograd.gradcheck(
        lambda c: nm.finite_difference_normals(lambda p: sphere(p, c), x, step=1e-3), (center,)
    )
    n = nm.analytic_normals(lambda p: sphere(p, center), x)
    assert not n.requires_grad  # create_graph=False: detached from the parameters
    torch.testing.assert_close(
        n, nm.finite_difference_normals(lambda p: sphere(p, center), x, step=1e-4).detach()
    )


def test_hash_grid_field(device):
    hashgrid = pytest.importorskip("warpnerf.twins.hashgrid")
    # The sphere stored in one dense 32^3 level of the hash-grid twin (rows x + y 33 + z 33^2).
    res = 32
    idx = torch.arange(res + 1, dtype=torch.float64)
    z, y, x = torch.meshgrid(idx, idx, idx, indexing="ij")
    verts = torch.stack([x, y, z], -1).reshape(-1, 3) / res * 2 - 1
    table = torch.zeros(1, 2**16, 1, dtype=torch.float64)
    rows = (x + y * (res + 1) + z * (res + 1) ** 2).reshape(-1).long()
    radial = torch.linalg.vector_norm(verts, dim=1)
    table[0, rows, 0] = 10 * torch.nn.functional.softplus(5 * (0.5 - radial))
    table = table.to(device)

    def sigma_fn(p):
        return hashgrid.hash_encode_torch((p + 1) / 2, table, res, res)[:, 0]

    p = shell_points(1000, device, torch.float64, seed=2)
    analytic = nm.analytic_normals(sigma_fn, p)
    fine = nm.finite_difference_normals(sigma_fn, p, step=1e-3)
    cell = nm.finite_difference_normals(sigma_fn, p, step=2 / res)
    # inside a cell the trilinear field is linear along each axis: central differences are exact
    assert float(angle_deg(analytic, fine).median()) < 1e-4
    assert float(angle_deg(analytic, p).mean()) < 4.0  # measured 2.1 (grid discretisation)
    assert float(angle_deg(cell, p).max()) < 1.5  # measured 0.6: one-cell steps smooth faces
    assert float(angle_deg(cell, p).mean()) < float(angle_deg(analytic, p).mean()) / 4


def test_zero_gradient_gives_zero_normal(device):
    x = shell_points(4, device, torch.float32)
    flat = nm.finite_difference_normals(lambda p: torch.ones_like(p[:, 0]), x)
    assert torch.equal(flat, torch.zeros_like(flat))


def test_gradient_functions_agree(device):
    x = shell_points(64, device, torch.float64, seed=3)
    torch.testing.assert_close(
        nm.finite_difference_gradient(sphere, x, step=1e-5),
        nm.analytic_gradient(sphere, x),
        rtol=1e-6,
        atol=1e-6,
    )


@pytest.mark.parametrize(
    "call,error,match",
    [
        (lambda x: nm.finite_difference_normals(sphere, x, step=0.0), ValueError, "step"),
        (lambda x: nm.finite_difference_normals(sphere, x, eps=-1.0), ValueError, "eps"),
        (lambda x: nm.finite_difference_normals(lambda p: p, x), ValueError, "sigma_fn"),
        (lambda x: nm.analytic_normals(lambda p: p[:, :1], x), ValueError, "sigma_fn"),
        (lambda x: nm.analytic_normals("sphere", x), TypeError, "sigma_fn"),
        (lambda x: nm.analytic_normals(lambda p: p.detach()[:, 0], x), ValueError, "sigma_fn"),
        (lambda x: nm.analytic_normals(sphere, x[:, :2]), ValueError, "points"),
        (lambda x: nm.analytic_normals(sphere, x.int()), TypeError, "points"),
        (lambda x: nm.finite_difference_normals(sphere, x * float("nan")), ValueError, "points"),
    ],
)
def test_bad_input(call, error, match):
    with pytest.raises(error, match=match):
        call(shell_points(5, "cpu", torch.float32))
