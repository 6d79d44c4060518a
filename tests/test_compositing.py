"""Compositing: the packed Warp op against the padded torch twin, gradients, properties, errors."""

from __future__ import annotations

import pytest
import torch
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st

from warpnerf import _wp
from warpnerf.ops import compositing
from warpnerf.ops.compositing import composite, composite_wp
from warpnerf.packing import packed_to_padded, padded_to_packed
from warpnerf.twins.composite import composite_padded

# float32 forward: each output is a sum of at most K = 16 products of values in [0, 1] computed
# in a different order (the kernel sequentially, the twin with cumprod and vectorised sums), so
# the difference is a few ulps of 1: 1e-5 absolute and relative leave 10x headroom.
F32 = dict(rtol=1e-5, atol=1e-5)
# float32 gradients: dL/dsigma uses suffix = total - prefix (cancellation of O(1) terms), and
# upstream gradients are O(1) normals, so errors are a few 1e-7 * |total|: 1e-4 keeps headroom.
F32_GRAD = dict(rtol=1e-4, atol=1e-4)


def make_packed(n_rays, max_count, n_ch, *, device, dtype=torch.float32, seed=0, sigma_max=20.0):
    """Random packed samples with some zero-sample rays; returns a dict of op arguments."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, max_count + 1, (n_rays,), generator=g, dtype=torch.int32)
    counts[::3] = 0  # rays 0, 3, 6, ... have no samples
    first = (torch.cumsum(counts, 0) - counts).to(torch.int32)
    n = int(counts.sum())
    deltas = torch.rand(n, generator=g, dtype=dtype) * 0.2
    starts = torch.rand(n, generator=g, dtype=dtype) * 2.0
    args = dict(
        sigmas=torch.rand(n, generator=g, dtype=dtype) * sigma_max,
        features=torch.rand(n, n_ch, generator=g, dtype=dtype),
        t_starts=starts,
        t_ends=starts + deltas,
        ray_indices=torch.repeat_interleave(torch.arange(n_rays, dtype=torch.int32), counts),
        packed_info=torch.stack([first, counts], dim=1),
    )
    return {k: v.to(device) for k, v in args.items()}


def twin(args, background, stop_eps=1e-4, **_):
    """The padded twin on the packed args; weights returned packed again."""
    pi = args["packed_info"]
    pad = {k: packed_to_padded(args[k], pi)[0] for k in ("sigmas", "features", "t_starts")}
    t_ends, mask = packed_to_padded(args["t_ends"], pi)
    color, opacity, depth, weights = composite_padded(
        pad["sigmas"], pad["features"], pad["t_starts"], t_ends, mask, background, stop_eps
    )
    return color, opacity, depth, padded_to_packed(weights, mask)[0]


def background_for(kind, n_rays, n_ch, device, dtype=torch.float32, seed=1):
    g = torch.Generator().manual_seed(seed)
    if kind == "none":
        return None
    shape = (n_ch,) if kind == "shared" else (n_rays, n_ch)
    return torch.rand(shape, generator=g, dtype=dtype).to(device)


@pytest.mark.parametrize("n_ch", [1, 3, 4, 6])
@pytest.mark.parametrize("bg_kind", ["none", "shared", "per_ray"])
def test_forward_matches_padded_twin(device, n_ch, bg_kind):
    args = make_packed(40, 16, n_ch, device=device)
    bg = background_for(bg_kind, 40, n_ch, device)
    out = composite(**args, background=bg)
    ref = twin(args, torch.zeros(n_ch, device=device) if bg is None else bg)
    for got, want in zip(out, ref, strict=True):
        torch.testing.assert_close(got, want, **F32)
    empty = args["packed_info"][:, 1] == 0
    assert bool(empty.any())
    assert torch.equal(out.opacity[empty], torch.zeros_like(out.opacity[empty]))
    want_bg = torch.zeros(n_ch, device=device) if bg is None else bg
    torch.testing.assert_close(out.color[empty], want_bg.expand(40, n_ch)[empty], rtol=0, atol=0)


def test_all_rays_empty(device):
    args = make_packed(5, 0, 3, device=device)
    assert args["sigmas"].numel() == 0
    bg = torch.tensor([0.2, 0.5, 0.9], device=device, requires_grad=True)
    out = composite(**args, background=bg)
    assert torch.equal(out.color, bg.detach().expand(5, 3))
    assert torch.equal(out.opacity, torch.zeros(5, device=device))
    out.color.sum().backward()
    assert torch.equal(bg.grad, torch.full((3,), 5.0, device=device))


@pytest.mark.parametrize(
    "n_ch,bg_kind", [(1, "shared"), (2, "per_ray"), (3, "per_ray"), (4, "shared"), (6, "per_ray")]
)
def test_backward_matches_padded_twin(device, n_ch, bg_kind):
    args = make_packed(40, 16, n_ch, device=device, seed=3)
    bg = background_for(bg_kind, 40, n_ch, device).requires_grad_()
    leaves = [args["sigmas"].requires_grad_(), args["features"].requires_grad_(), bg]
    g = torch.Generator().manual_seed(4)
    out = composite(**args, background=bg)
    upstream = [torch.randn(o.shape, generator=g).to(device) for o in out]
    got = torch.autograd.grad(out, leaves, upstream)
    want = torch.autograd.grad(twin(args, bg), leaves, upstream)
    for a, b in zip(got, want, strict=True):
        torch.testing.assert_close(a, b, **F32_GRAD)


def test_backward_color_only_and_t_not_differentiated(device):
    args = make_packed(20, 12, 3, device=device, seed=5)
    sig = args["sigmas"].requires_grad_()
    (want,) = torch.autograd.grad(twin(args, torch.zeros(3, device=device))[0].sum(), [sig])
    t_starts = args["t_starts"].requires_grad_()
    out = composite(**args)
    g_sig, g_t = torch.autograd.grad(out.color.sum(), [sig, t_starts], allow_unused=True)
    torch.testing.assert_close(g_sig, want, **F32_GRAD)  # opacity/depth/weights unused: None
    assert g_t is None  # the marcher is not differentiable: t_starts/t_ends get no gradient
    (g_op,) = torch.autograd.grad(composite(**args).opacity.sum(), [sig])  # color unused
    (want,) = torch.autograd.grad(twin(args, torch.zeros(3, device=device))[1].sum(), [sig])
    torch.testing.assert_close(g_op, want, **F32_GRAD)


@pytest.mark.parametrize(
    "bg_kind,stop_eps,sigma_max,n_ch",
    [("shared", 0.0, 8.0, 2), ("per_ray", 1e-4, 8.0, 5), ("shared", 0.3, 30.0, 3)],
)
def test_gradcheck_float64(device, bg_kind, stop_eps, sigma_max, n_ch):
    # With stop_eps = 0.3 and sigma up to 30 some rays stop early (asserted below); the gaps
    # between consecutive transmittances are far larger than gradcheck's 1e-6 perturbation, so no
    # stop decision flips and the truncated samples' zero gradient is checked too.
    args = make_packed(5, 5, n_ch, device=device, dtype=torch.float64, seed=6, sigma_max=sigma_max)
    bg = background_for(bg_kind, 5, n_ch, device, torch.float64).requires_grad_()
    sig, feat = args.pop("sigmas").requires_grad_(), args.pop("features").requires_grad_()
    out = composite(sig, feat, **args, background=bg, stop_eps=stop_eps)
    assert bool((out.weights == 0).any()) == (stop_eps == 0.3)

    def fn(s, f, b):
        return tuple(composite(s, f, **args, background=b, stop_eps=stop_eps))

    assert torch.autograd.gradcheck(fn, (sig, feat, bg), eps=1e-6, atol=1e-8)


def test_extreme_sigmas(device):
    args = make_packed(6, 6, 3, device=device, seed=7)
    args["t_ends"] = args["t_starts"] + 0.1  # sigma * delta >= 1e3: alpha == 1 exactly
    n = args["sigmas"].shape[0]
    for sigma in (0.0, 1e4, 1e30):
        sig = torch.full((n,), sigma, device=device, requires_grad=True)
        feat = args["features"].clone().requires_grad_()
        a = {**args, "sigmas": sig, "features": feat}
        bg = torch.full((3,), 0.5, device=device)
        out = composite(**a, background=bg)
        first = args["packed_info"][:, 0].long()
        full = args["packed_info"][:, 1] > 0
        if sigma == 0.0:
            assert torch.equal(out.weights, torch.zeros(n, device=device))
            assert torch.equal(out.color, bg.expand(6, 3))
        else:  # alpha -> 1: the first sample takes all the weight, the rest are stopped
            torch.testing.assert_close(out.opacity[full], torch.ones_like(out.opacity[full]))
            torch.testing.assert_close(out.color[full], args["features"][first[full]], **F32)
            assert float(out.weights.detach().sum()) == pytest.approx(float(full.sum()))
        upstream = [torch.ones_like(o) for o in out]
        got = torch.autograd.grad(out, [sig, feat], upstream)
        want = torch.autograd.grad(twin(a, bg), [sig, feat], upstream)
        for x, y in zip(got, want, strict=True):
            assert bool(torch.isfinite(x).all())
            torch.testing.assert_close(x, y, **F32_GRAD)


@settings(max_examples=40, deadline=None)
@given(
    counts=st.lists(st.integers(0, 10), min_size=1, max_size=6),
    n_ch=st.integers(1, 6),
    sigma_max=st.sampled_from([0.0, 1.0, 30.0, 1e3]),
    stop_eps=st.sampled_from([0.0, 1e-4, 0.05]),
    seed=st.integers(0, 2**16),
)
def test_properties(counts, n_ch, sigma_max, stop_eps, seed):
    g = torch.Generator().manual_seed(seed)
    counts_t = torch.tensor(counts, dtype=torch.int32)
    first = (torch.cumsum(counts_t, 0) - counts_t).to(torch.int32)
    n = int(counts_t.sum())
    starts = torch.rand(n, generator=g) * 3
    args = dict(
        sigmas=torch.rand(n, generator=g) * sigma_max,
        features=torch.rand(n, n_ch, generator=g),
        t_starts=starts,
        t_ends=starts + torch.rand(n, generator=g) * 0.5,
        ray_indices=torch.repeat_interleave(torch.arange(len(counts), dtype=torch.int32), counts_t),
        packed_info=torch.stack([first, counts_t], dim=1),
    )
    out = composite(**args, stop_eps=stop_eps)
    assert bool((out.weights >= 0).all())
    assert bool((out.opacity >= 0).all()) and bool((out.opacity <= 1 + 1e-6).all())
    # transmittance in float64, independently of both implementations
    alpha = 1 - torch.exp(-(args["sigmas"] * (args["t_ends"] - args["t_starts"])).double())
    for r, (f0, c) in enumerate(args["packed_info"].tolist()):
        w = out.weights[f0 : f0 + c].double()
        assert float(w.sum()) == pytest.approx(float(out.opacity[r]), abs=1e-5)
        implied = 1 - torch.cumsum(w, 0)  # T_{i+1} as the op implies it
        assert bool((implied[1:] <= implied[:-1] + 1e-7).all()) and bool((implied >= -1e-6).all())
        trans = torch.cumprod(torch.cat([torch.ones(1).double(), 1 - alpha[f0 : f0 + c]]), 0)[:-1]
        stopped = trans < stop_eps * 0.5
        assert bool((w[stopped] == 0).all())  # early stop respected
        live = trans >= stop_eps * 2
        torch.testing.assert_close(
            w[live], (trans * alpha[f0 : f0 + c])[live], rtol=1e-4, atol=1e-6
        )
    for got, want in zip(out, twin(args, torch.zeros(n_ch), stop_eps), strict=True):
        torch.testing.assert_close(got, want, **F32)  # packed and padded layouts agree


def test_composite_wp_in_tape_matches_torch_op(device):
    args = make_packed(30, 12, 4, device=device, seed=8)
    bg = background_for("shared", 30, 4, device).requires_grad_()
    leaves = [args["sigmas"].requires_grad_(), args["features"].requires_grad_(), bg]
    out = composite(**args, background=bg)
    g = torch.Generator().manual_seed(9)
    upstream = [torch.randn(o.shape, generator=g).to(device) for o in out]
    want = torch.autograd.grad(out, leaves, upstream)

    grads = [torch.zeros_like(x) for x in leaves]
    wps = {k: _wp.to_wp(v) for k, v in args.items()}
    wps["sigmas"] = _wp.to_wp(args["sigmas"], grad=grads[0])
    wps["features"] = _wp.to_wp(args["features"], grad=grads[1])
    bg_wp = _wp.to_wp(bg.view(1, 4), grad=grads[2].view(1, 4))
    tape = wp.Tape()
    with tape:
        res = composite_wp(**wps, background=bg_wp, tape=tape)
    for got, ref in zip(res, out, strict=True):
        torch.testing.assert_close(wp.to_torch(got).detach(), ref.detach(), rtol=0, atol=0)
    tape.backward(grads={a: _wp.to_wp(u) for a, u in zip(res, upstream, strict=True)})
    for got, ref in zip(grads, want, strict=True):
        torch.testing.assert_close(got, ref, rtol=1e-6, atol=1e-6)  # same kernel, same inputs
    tape.backward(grads={a: _wp.to_wp(u) for a, u in zip(res, upstream, strict=True)})
    for got, ref in zip(grads, want, strict=True):
        torch.testing.assert_close(got, 2 * ref, rtol=1e-6, atol=1e-6)  # adjoints accumulate
    tape.zero()
    assert float(grads[0].abs().sum()) == 0.0


def test_composite_wp_on_column_views_of_one_field_array(device):
    # a field writes [S, 1 + C] (density, features): composite_wp takes strided column views,
    # and the tape's gradient lands in the right columns of the field's gradient buffer
    args = make_packed(12, 8, 3, device=device, seed=13)
    field = torch.cat([args.pop("sigmas")[:, None], args.pop("features")], 1).requires_grad_()
    out = composite(field[:, 0], field[:, 1:], **args)
    (want,) = torch.autograd.grad(out.color.sum() + 2 * out.opacity.sum(), [field])
    grad = torch.zeros_like(field)
    field_wp = _wp.to_wp(field, grad=grad)
    wps = {k: _wp.to_wp(v) for k, v in args.items()}
    tape = wp.Tape()
    res = composite_wp(field_wp[:, 0], field_wp[:, 1:], **wps, tape=tape)
    opacity_grad = wp.full(res.opacity.shape, 2.0, dtype=wp.float32, device=res.opacity.device)
    tape.backward(grads={res.color: wp.ones_like(res.color), res.opacity: opacity_grad})
    torch.testing.assert_close(grad, want, rtol=1e-6, atol=1e-6)


def test_two_threads_match_one(monkeypatch):
    monkeypatch.setattr(compositing, "SPLIT_MIN_RAYS", 4)
    args = make_packed(33, 10, 3, device="cpu", seed=10)
    bg = torch.rand(3).requires_grad_()
    leaves = [args["sigmas"].requires_grad_(), args["features"].requires_grad_(), bg]
    results = []
    for threads in (1, 2):
        out = composite(**args, background=bg, num_threads=threads)
        results.append((out, torch.autograd.grad(out.color.sum() + out.depth.sum(), leaves)))
    (out1, g1), (out2, g2) = results
    for a, b in zip([*out1, *g1[:2]], [*out2, *g2[:2]], strict=True):
        assert torch.equal(a, b)  # per-ray work is independent of the split
    torch.testing.assert_close(g1[2], g2[2])  # the shared background's sum is split in two


def _bad(args, **changes):
    return {**args, **changes}


BAD_INPUTS = [
    (lambda a: _bad(a, sigmas=a["sigmas"][:-1]), ValueError, "sigmas|features"),
    (lambda a: _bad(a, sigmas=a["sigmas"].double()), TypeError, "features"),
    (lambda a: _bad(a, sigmas=a["sigmas"].half()), TypeError, "sigmas"),
    (lambda a: _bad(a, sigmas=a["sigmas"].clone().fill_(float("nan"))), ValueError, "sigmas"),
    (lambda a: _bad(a, sigmas=-a["sigmas"] - 1), ValueError, "sigmas"),
    (lambda a: _bad(a, features=a["features"][:, :0]), ValueError, "features"),
    (lambda a: _bad(a, features=a["features"][0]), ValueError, "features"),
    (lambda a: _bad(a, t_ends=a["t_starts"] - 0.1), ValueError, "t_ends"),
    (lambda a: _bad(a, t_starts=a["t_starts"].clone().fill_(float("inf"))), ValueError, "t_starts"),
    (lambda a: _bad(a, ray_indices=a["ray_indices"].long()), TypeError, "ray_indices"),
    (lambda a: _bad(a, packed_info=a["packed_info"].long()), TypeError, "packed_info"),
    (lambda a: _bad(a, packed_info=a["packed_info"][:, :1]), ValueError, "packed_info"),
    (
        lambda a: _bad(a, packed_info=a["packed_info"] * torch.tensor([1, 2], dtype=torch.int32)),
        ValueError,
        "packed_info counts must sum",
    ),
    (lambda a: _bad(a, packed_info=a["packed_info"].flip(0)), ValueError, "packed_info"),
    (lambda a: _bad(a, ray_indices=a["ray_indices"].flip(0)), ValueError, "ray_indices"),
    (lambda a: _bad(a, background=torch.zeros(2)), ValueError, "background"),
    (lambda a: _bad(a, background=torch.zeros(3, dtype=torch.float64)), TypeError, "background"),
    (lambda a: _bad(a, background=torch.full((3,), float("nan"))), ValueError, "background"),
    (lambda a: _bad(a, stop_eps=1.5), ValueError, "stop_eps"),
    (lambda a: _bad(a, num_threads=3), ValueError, "num_threads"),
    (lambda a: _bad(a, features=a["features"].numpy()), TypeError, "features"),
]


@pytest.mark.parametrize("case", range(len(BAD_INPUTS)))
def test_bad_input(case):
    args = make_packed(8, 6, 3, device="cpu", seed=11)
    change, error, match = BAD_INPUTS[case]
    with pytest.raises(error, match=match):
        composite(**change(args))


def test_bad_device_and_wp_arguments():
    args = make_packed(8, 6, 3, device="cpu", seed=12)
    with pytest.raises(ValueError, match="background must be on device"):
        composite(**args, background=torch.zeros(3, device="meta"))
    wps = {k: _wp.to_wp(v) for k, v in args.items()}
    with pytest.raises(TypeError, match="features must be a wp.array"):
        composite_wp(**{**wps, "features": args["features"]})
    with pytest.raises(ValueError, match="background must be a 2D"):
        composite_wp(**wps, background=_wp.to_wp(torch.zeros(3)))
    with pytest.raises(TypeError, match="tape"):
        composite_wp(**wps, tape="tape")
