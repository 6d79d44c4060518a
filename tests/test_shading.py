"""Lambertian and textureless shading: Warp op against the twin, gradients, edge cases, errors."""

from __future__ import annotations

import pytest
import torch
import warp as wp

from warpnerf import _wp
from warpnerf.ops.compositing import composite, composite_wp
from warpnerf.ops.shading import (
    lambertian_shade,
    lambertian_shade_wp,
    textureless_shade,
    textureless_shade_wp,
)
from warpnerf.twins import shading as twin

# float32: one dot product of 3 terms, two reciprocal square roots and a multiply-add, in a
# different order than torch: a few ulps of values <= 1, so 1e-6 absolute/relative suffices.
F32 = dict(rtol=1e-6, atol=1e-6)
# gradients of the normalisation scale with 1/|n| (|n| >= 0.1 below): 1e-5 keeps 10x headroom.
F32_GRAD = dict(rtol=1e-5, atol=1e-5)


def make_points(n, n_batch, *, device, dtype=torch.float32, seed=0):
    g = torch.Generator().manual_seed(seed)
    normals = torch.randn(n, 3, generator=g, dtype=dtype) * 5  # unnormalised, like -grad sigma
    normals = normals + 0.1 * normals.sign()  # keep |n| away from 0 (see F32_GRAD)
    return dict(
        albedo=torch.rand(n, 3, generator=g, dtype=dtype).to(device),
        normals=normals.to(device),
        light_dirs=torch.randn(n_batch, 3, generator=g, dtype=dtype).to(device),
        batch_index=torch.randint(0, n_batch, (n,), generator=g, dtype=torch.int32).to(device),
    )


@pytest.mark.parametrize("ambient", [0.0, 0.35, 1.0])
def test_forward_backward_match_twin(device, ambient):
    p = make_points(200, 4, device=device)
    albedo, normals = p["albedo"].requires_grad_(), p["normals"].requires_grad_()
    g = torch.randn(200, 3, generator=torch.Generator().manual_seed(1)).to(device)
    full = (albedo, normals, p["light_dirs"], p["batch_index"])
    for op, ref, args in (
        (lambertian_shade, twin.lambertian_shade, full),
        (textureless_shade, twin.textureless_shade, full[1:]),
    ):
        leaves = args[:-2]
        out, want = op(*args, ambient=ambient), ref(*args, ambient=ambient)
        torch.testing.assert_close(out, want, **F32)
        got, ref_grads = torch.autograd.grad(out, leaves, g), torch.autograd.grad(want, leaves, g)
        for a, b in zip(got, ref_grads, strict=True):
            torch.testing.assert_close(a, b, **F32_GRAD)


def test_gradcheck_float64(device):
    p = make_points(12, 3, device=device, dtype=torch.float64, seed=2)
    albedo, normals = p["albedo"].requires_grad_(), p["normals"].requires_grad_()
    light, index = p["light_dirs"], p["batch_index"]
    assert torch.autograd.gradcheck(
        lambda a, n: lambertian_shade(a, n, light, index, ambient=0.2), (albedo, normals)
    )
    assert torch.autograd.gradcheck(
        lambda n: textureless_shade(n, light, index, ambient=0.6), (normals,)
    )


def test_textureless_is_white_albedo(device):
    p = make_points(50, 2, device=device, seed=3)
    white = lambertian_shade(torch.ones_like(p["albedo"]), *list(p.values())[1:])
    assert torch.equal(textureless_shade(*list(p.values())[1:]), white)


def test_scale_invariance_and_known_values(device):
    light = torch.tensor([[0.0, 0.0, 2.0]], device=device)  # not unit: normalised inside
    normals = torch.tensor([[0.0, 0.0, 3.0], [0.0, 3.0, 3.0], [1.0, 0.0, 0.0]], device=device)
    index = torch.zeros(3, dtype=torch.int32, device=device)
    out = textureless_shade(normals, light, index, ambient=0.35)
    cos = torch.tensor([1.0, 0.5**0.5, 0.0], device=device)
    torch.testing.assert_close(out[:, 0], 0.35 + 0.65 * cos, **F32)
    torch.testing.assert_close(textureless_shade(normals * 1e3, light, index), out, **F32)


def test_light_behind_gives_ambient_only(device):
    p = make_points(64, 1, device=device, seed=4)
    normals = p["normals"].requires_grad_()
    light = -normals.detach().mean(0, keepdim=True)
    behind = (normals.detach() @ light[0]) < 0
    albedo = p["albedo"].requires_grad_()
    out = lambertian_shade(albedo, normals, light, p["batch_index"], ambient=0.35)
    torch.testing.assert_close(out[behind], 0.35 * albedo.detach()[behind], **F32)
    g_albedo, g_normals = torch.autograd.grad(out.sum(), [albedo, normals])
    assert torch.equal(g_normals[behind], torch.zeros_like(g_normals[behind]))
    torch.testing.assert_close(g_albedo[behind], torch.full_like(g_albedo[behind], 0.35))


def test_relu_kink_and_zero_normal_gradients(device):
    # n . l == 0 exactly (the kink) and n == 0: shade = ambient, gradient to n is 0 (relu'(0) = 0,
    # as torch.relu), and the eps-smoothed normalisation stays finite at n = 0.
    light = torch.tensor([[0.0, 0.0, 1.0]], device=device)
    normals = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0]], device=device, requires_grad=True)
    index = torch.zeros(2, dtype=torch.int32, device=device)
    out = textureless_shade(normals, light, index, ambient=0.35)
    torch.testing.assert_close(out, torch.full((2, 3), 0.35, device=device), rtol=0, atol=0)
    (grad,) = torch.autograd.grad(out.sum(), [normals])
    assert torch.equal(grad, torch.zeros_like(grad))
    (want,) = torch.autograd.grad(twin.textureless_shade(normals, light, index).sum(), [normals])
    assert torch.equal(want, torch.zeros_like(want))
    # |n| ~ eps: the smoothed normalisation n / sqrt(|n|^2 + eps^2) matches the twin, value and
    # gradient (float64: the gradient there is O(1 / eps))
    tiny = torch.tensor([[0.0, 0.0, 0.0], [1e-7, 0.0, 1e-7], [0.0, 1e-6, 2e-6]], device=device)
    tiny = tiny.double().requires_grad_()
    args = (light.double(), torch.zeros(3, dtype=torch.int32, device=device))
    out, want = textureless_shade(tiny, *args), twin.textureless_shade(tiny, *args)
    torch.testing.assert_close(out, want, rtol=1e-12, atol=1e-12)
    assert (
        float(out[1, 0].detach() - out[0, 0].detach()) > 0.05
    )  # the eps-scale normal already shades
    (got,), (ref,) = torch.autograd.grad(out.sum(), [tiny]), torch.autograd.grad(want.sum(), [tiny])
    torch.testing.assert_close(got, ref, rtol=1e-9, atol=1e-3)
    assert bool(torch.isfinite(got).all())


def test_wp_launchers_in_one_tape_match_torch_ops(device):
    # composite (per-ray albedo) -> Lambertian shading of the rays, recorded in ONE wp.Tape.
    g = torch.Generator().manual_seed(5)
    counts = torch.tensor([3, 0, 5, 2], dtype=torch.int32)
    first = (torch.cumsum(counts, 0) - counts).to(torch.int32)
    n = int(counts.sum())
    starts = torch.rand(n, generator=g)
    args = dict(
        sigmas=torch.rand(n, generator=g) * 5,
        features=torch.rand(n, 3, generator=g),
        t_starts=starts,
        t_ends=starts + 0.3,
        ray_indices=torch.repeat_interleave(torch.arange(4, dtype=torch.int32), counts),
        packed_info=torch.stack([first, counts], dim=1),
    )
    args = {k: v.to(device) for k, v in args.items()}
    normals = torch.randn(4, 3, generator=g).to(device).requires_grad_()
    light = torch.randn(2, 3, generator=g).to(device)
    index = torch.tensor([0, 1, 1, 0], dtype=torch.int32, device=device)
    sig, feat = args["sigmas"].requires_grad_(), args["features"].requires_grad_()
    upstream = torch.randn(4, 3, generator=g).to(device)
    rgb = lambertian_shade(composite(**args).color, normals, light, index)
    gray = textureless_shade(normals, light, index)
    want = torch.autograd.grad([rgb, gray], [sig, feat, normals], [upstream, upstream])

    grads = [torch.zeros_like(x) for x in (sig, feat, normals)]
    wps = {k: _wp.to_wp(v) for k, v in args.items()}
    wps["sigmas"] = _wp.to_wp(sig, grad=grads[0])
    wps["features"] = _wp.to_wp(feat, grad=grads[1])
    n_wp = _wp.to_wp(normals, grad=grads[2])
    light_wp, index_wp = _wp.to_wp(light), _wp.to_wp(index)
    tape = wp.Tape()
    with tape:
        ray = composite_wp(**wps, tape=tape)
        rgb_wp = lambertian_shade_wp(ray.color, n_wp, light_wp, index_wp, tape=tape)
        gray_wp = textureless_shade_wp(n_wp, light_wp, index_wp, tape=tape)
    torch.testing.assert_close(wp.to_torch(rgb_wp).detach(), rgb.detach(), rtol=0, atol=0)
    torch.testing.assert_close(wp.to_torch(gray_wp).detach(), gray.detach(), rtol=0, atol=0)
    tape.backward(grads={rgb_wp: _wp.to_wp(upstream), gray_wp: _wp.to_wp(upstream)})
    for got, ref in zip(grads, want, strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)  # same kernels, same order


BAD = [
    (dict(ambient=1.5), ValueError, "ambient"),
    (dict(ambient=-0.1), ValueError, "ambient"),
    (dict(ambient="0.3"), TypeError, "ambient"),
    (dict(eps=0.0), ValueError, "eps"),
    (dict(albedo=torch.rand(7, 3)), ValueError, "albedo"),
    (dict(albedo=torch.rand(8, 3, dtype=torch.float64)), TypeError, "albedo"),
    (dict(normals=torch.rand(8, 4)), ValueError, "normals"),
    (dict(normals=torch.full((8, 3), float("nan"))), ValueError, "normals"),
    (dict(normals=torch.rand(8, 3, dtype=torch.float16)), TypeError, "normals"),
    (dict(light_dirs=torch.zeros(2, 3)), ValueError, "light_dirs"),
    (dict(light_dirs=torch.rand(0, 3)), ValueError, "light_dirs"),
    (dict(batch_index=torch.zeros(8, dtype=torch.int64)), TypeError, "batch_index"),
    (dict(batch_index=torch.full((8,), 2, dtype=torch.int32)), ValueError, "batch_index"),
    (dict(batch_index=torch.full((8,), -1, dtype=torch.int32)), ValueError, "batch_index"),
    (dict(light_dirs=torch.rand(2, 3, device="meta")), ValueError, "light_dirs"),
]


@pytest.mark.parametrize("case", range(len(BAD)))
def test_bad_input(case):
    change, error, match = BAD[case]
    p = make_points(8, 2, device="cpu", seed=6)
    kwargs = {k: v for k, v in change.items() if k in ("ambient", "eps")}
    tensors = {**p, **{k: v for k, v in change.items() if k in p}}
    with pytest.raises(error, match=match):
        lambertian_shade(**tensors, **kwargs)
    if "albedo" not in change:
        tensors.pop("albedo")
        with pytest.raises(error, match=match):
            textureless_shade(**tensors, **kwargs)


def test_bad_wp_arguments():
    p = make_points(8, 2, device="cpu", seed=7)
    wps = {k: _wp.to_wp(v) for k, v in p.items()}
    with pytest.raises(TypeError, match="normals must be a wp.array"):
        lambertian_shade_wp(**{**wps, "normals": p["normals"]})
    with pytest.raises(ValueError, match="ambient"):
        textureless_shade_wp(wps["normals"], wps["light_dirs"], wps["batch_index"], ambient=2.0)
    with pytest.raises(TypeError, match="tape"):
        lambertian_shade_wp(**wps, tape=object())
