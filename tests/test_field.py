"""The generation field: trunc_exp, the density activations and blob, heads, bf16, config, grads.

References are independent of ``NeRFField``'s own forward: closed forms (exp, log1p(exp), the
blob, a zeroed output layer) and a plain-torch composition of the hash-grid twin, the box
mapping and the module's MLP, compared forward and backward (autograd on both sides).
"""

from __future__ import annotations

import json
import math

import pytest
import torch

from warpnerf import configs, precision
from warpnerf.field import AlbedoHead, FieldConfig, LatentHead, NeRFField, trunc_exp
from warpnerf.ops.hash_encoding import HashGridConfig
from warpnerf.twins.hashgrid import hash_encode_torch

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL = HashGridConfig(num_levels=4, log2_hashmap_size=10, max_resolution=64)
BOX = (-2.0, -1.0, -0.5, 2.0, 1.0, 1.5)  # not a cube, not centred: exercises the box mapping


def make_field(device="cpu", *, seed=0, table_scale=0.5, head=None, **overrides) -> NeRFField:
    """A small field whose table is far from its 1e-4 init, so the MLP sees varied features
    (the blob of density 10 and radius 0.5 unless told otherwise)."""
    torch.manual_seed(seed)
    options = dict(encoding=SMALL, hidden=16, bf16=False, blob_density=10.0, blob_radius=0.5)
    cfg = FieldConfig(**(options | overrides))
    field = NeRFField(cfg, torch.Generator().manual_seed(seed), head=head).to(device)
    with torch.no_grad():
        table = field.encoding.table
        noise = torch.rand(table.shape, generator=torch.Generator().manual_seed(seed))
        table.copy_((noise * 2 - 1) * table_scale)
    return field


def points_in(box, n, device="cpu", seed=1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    lo, hi = torch.tensor(box[:3]), torch.tensor(box[3:])
    return (lo + (hi - lo) * torch.rand(n, 3, generator=g)).to(device)


def activation(name: str, x: torch.Tensor) -> torch.Tensor:
    """The density activations by their formulas (x float64)."""
    return torch.exp(x) if name == "trunc_exp" else torch.log1p(torch.exp(x))


def reference_forward(field: NeRFField, points: torch.Tensor):
    """density, head by the module docstring, with the torch hash-grid twin (float32)."""
    cfg = field.config
    lo = torch.tensor(cfg.aabb[:3], device=points.device)
    hi = torch.tensor(cfg.aabb[3:], device=points.device)
    unit = (points - lo) / (hi - lo)
    enc = cfg.encoding
    features = hash_encode_torch(
        unit, field.encoding.table, enc.base_resolution, enc.max_resolution
    )
    raw = field.mlp(features)
    r = points.double().norm(dim=-1)
    blob = cfg.blob_density * (1.0 - r / cfg.blob_radius)
    density = activation(cfg.density_activation, raw[:, 0].double() + blob).float()
    head = torch.sigmoid(raw[:, 1:]) if isinstance(field.head, AlbedoHead) else raw[:, 1:]
    return density, head


# ------------------------------------------------------------------------------- trunc_exp


def test_trunc_exp_forward_is_exp_and_backward_is_clamped():
    x = torch.linspace(-20.0, 30.0, 101, dtype=torch.float64, requires_grad=True)
    y = trunc_exp(x)
    torch.testing.assert_close(y, torch.exp(x.detach()), rtol=1e-15, atol=0)
    upstream = torch.linspace(0.5, 2.0, 101, dtype=torch.float64)
    (grad,) = torch.autograd.grad(y, x, upstream)
    torch.testing.assert_close(grad, upstream * torch.exp(x.detach().clamp(max=15.0)))
    below = x.detach() < 15.0
    (grad_exp,) = torch.autograd.grad(torch.exp(x), x, upstream)
    torch.testing.assert_close(grad[below], grad_exp[below])
    assert float(grad[-1]) == pytest.approx(2.0 * math.exp(15.0), rel=1e-12)


def test_trunc_exp_backward_stays_finite_where_exp_overflows():
    x = torch.tensor([100.0], requires_grad=True)  # exp(100) is inf in float32
    trunc_exp(x).sum().backward()
    assert torch.isfinite(x.grad).all()


# ------------------------------------------------------------------------- blob and heads


@pytest.mark.parametrize("density,radius", [(10.0, 0.5), (4.0, 1.2), (0.0, 0.5)])
def test_blob_formula(density, radius):
    field = make_field(blob_density=density, blob_radius=radius)
    x = points_in((-1.0,) * 3 + (1.0,) * 3, 257)
    want = density * (1.0 - x.double().norm(dim=1) / radius)
    torch.testing.assert_close(field.blob(x).double(), want, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("act", ["softplus", "trunc_exp"])
@pytest.mark.parametrize("head", [AlbedoHead(), LatentHead(5)], ids=["albedo", "latent"])
def test_zeroed_output_layer_gives_the_blob_and_the_bias(device, head, act):
    field = make_field(device, head=head, aabb=BOX, density_activation=act)
    bias = torch.tensor([0.7, 3.0, -3.0, 9.0, -9.0, 0.25][: 1 + head.channels])
    with torch.no_grad():
        field.mlp[-1].weight.zero_()
        field.mlp[-1].bias.copy_(bias)
    x = points_in(BOX, 300, device)
    density, out = field(x)
    r = x.double().norm(dim=1)
    want = activation(act, 0.7 + 10.0 * (1.0 - r / 0.5))
    torch.testing.assert_close(density.double(), want, rtol=1e-5, atol=0)
    heads = bias[1:] if isinstance(head, LatentHead) else torch.sigmoid(bias[1:])
    torch.testing.assert_close(out, heads.to(device).expand(300, -1))
    torch.testing.assert_close(field.density(x), density)


@pytest.mark.parametrize("act", ["softplus", "trunc_exp"])
@pytest.mark.parametrize("head", [AlbedoHead(), LatentHead(4)], ids=["albedo", "latent"])
def test_forward_matches_the_torch_twin(device, head, act):
    field = make_field(device, head=head, aabb=BOX, density_activation=act)
    x = points_in(BOX, 400, device)
    density, out = field(x)
    want_density, want_head = reference_forward(field, x)
    assert density.dtype == out.dtype == torch.float32
    assert density.shape == (400,) and out.shape == (400, head.channels)
    torch.testing.assert_close(density, want_density, rtol=1e-4, atol=1e-6)
    torch.testing.assert_close(out, want_head, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(field.density(x), density)


def test_albedo_head_lies_in_the_open_unit_interval():
    field = make_field(table_scale=1.0)
    with torch.no_grad():
        _, albedo = field(points_in((-1.0,) * 3 + (1.0,) * 3, 2000))
    assert albedo.shape == (2000, 3)
    assert float(albedo.min()) > 0.0 and float(albedo.max()) < 1.0
    assert float(albedo.std()) > 1e-3  # the head varies, so the bound is not trivial


@pytest.mark.parametrize("channels", [1, 4, 7])
def test_latent_head_channels_and_unbounded(channels):
    field = make_field(head=LatentHead(channels))
    x = points_in((-1.0,) * 3 + (1.0,) * 3, 50)
    assert field(x)[1].shape == (50, channels)
    with torch.no_grad():
        field.mlp[-1].weight.zero_()
        for value in (-8.0, 8.0):  # raw channels: no sigmoid, no clamp
            field.mlp[-1].bias[1:].fill_(value)
            torch.testing.assert_close(field(x)[1], torch.full((50, channels), value))


def test_bf16_and_float32_agree_to_bf16_tolerance():
    exp = dict(table_scale=1.0, density_activation="trunc_exp")  # log(density) - blob = raw
    fp32 = make_field(**exp)
    with torch.no_grad():
        fp32.mlp[-1].weight.mul_(10.0)  # pre-activations of order 1, heads over (0.1, 0.9)
    bf16 = make_field(**exp, bf16=True)
    bf16.load_state_dict(fp32.state_dict())
    x = points_in((-1.0,) * 3 + (1.0,) * 3, 1000)
    with torch.no_grad(), precision.emulating():  # bf16 on every CPU, emulated where no units
        d32, h32 = fp32(x)
        d16, h16 = bf16(x)
        raw_scale = max(float((d32.log() - fp32.blob(x)).abs().max()), 1.0)
    assert d16.dtype == h16.dtype == torch.float32
    # bf16 keeps 8 significant bits (spacing 2^-7 relative). Measured over 3 seeds: log-density
    # error <= 1.3 spacings of the pre-activation's size, head error <= 3.6e-3.
    err = float((d16.log() - d32.log()).abs().max())
    assert 0.0 < err < 3 * 2**-7 * raw_scale  # > 0: bf16 really ran
    torch.testing.assert_close(h16, h32, rtol=0, atol=1e-2)


# --------------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("act", ["softplus", "trunc_exp"])
def test_gradients_reach_the_table_and_the_mlp_like_the_twin(device, act):
    field = make_field(device, aabb=BOX, density_activation=act)
    x = points_in(BOX, 300, device)
    g = torch.Generator().manual_seed(5)
    w_d = torch.rand(300, generator=g).to(device)
    w_h = torch.rand(300, 3, generator=g).to(device)
    params = [field.encoding.table, *field.mlp.parameters()]

    def loss(density, head):
        return (w_d * density.log1p()).sum() + (w_h * head).sum()

    got = torch.autograd.grad(loss(*field(x)), params)
    want = torch.autograd.grad(loss(*reference_forward(field, x)), params)
    for name, a, b in zip(
        ["table"] + [f"mlp.{n}" for n, _ in field.mlp.named_parameters()], got, want, strict=True
    ):
        assert float(a.abs().max()) > 0.0, name
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * float(b.abs().max()), msg=name)


def test_num_parameters_counts_table_and_mlp():
    field = make_field(hidden=8, layers=3)
    enc = SMALL.num_levels * SMALL.table_size * SMALL.features_per_level
    dims = [SMALL.output_dim, 8, 8, 8, 4]
    mlp = sum(a * b + b for a, b in zip(dims[:-1], dims[1:], strict=True))
    assert field.num_parameters() == enc + mlp


def test_points_are_checked():
    field = make_field()
    with pytest.raises(TypeError, match="points"):
        field(torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="points"):
        field.density(torch.zeros(4, 2))


# ---------------------------------------------------------------------------------- config


@pytest.mark.parametrize(
    "kwargs,error,name",
    [
        (dict(encoding={"num_levels": 4}), TypeError, "encoding"),
        (dict(density_activation="relu"), ValueError, "density_activation"),
        (dict(hidden=0), ValueError, "hidden"),
        (dict(layers=0), ValueError, "layers"),
        (dict(layers=17), ValueError, "layers"),
        (dict(blob_density=-1.0), ValueError, "blob_density"),
        (dict(blob_density=float("nan")), ValueError, "blob_density"),
        (dict(blob_radius=0.0), ValueError, "blob_radius"),
        (dict(blob_outer_slope=-0.1), ValueError, "blob_outer_slope"),
        (dict(blob_outer_slope=1.5), ValueError, "blob_outer_slope"),
        (dict(aabb=(0.0, 0.0, 0.0, 1.0, 1.0)), ValueError, "aabb"),
        (dict(aabb=(0.0, 1.0, 0.0, 1.0, 1.0, 1.0)), ValueError, "aabb"),
    ],
)
def test_config_errors_name_the_argument(kwargs, error, name):
    with pytest.raises(error, match=name):
        FieldConfig(**kwargs)


def test_heads_are_checked():
    with pytest.raises(TypeError, match="head must be an AlbedoHead or a LatentHead"):
        make_field(head="latent")
    with pytest.raises(ValueError, match="an albedo head has 3 channels"):
        AlbedoHead(4)
    for bad, error in ((0, ValueError), (2.0, TypeError), (65, ValueError)):
        with pytest.raises(error, match="channels"):
            LatentHead(bad)
    assert AlbedoHead().shadable and not LatentHead(4).shadable


def test_config_round_trips_through_json():
    cfg = FieldConfig(
        encoding=HashGridConfig(num_levels=3, log2_hashmap_size=9, max_resolution=32),
        hidden=24,
        layers=3,
        density_activation="trunc_exp",
        blob_density=2.5,
        blob_radius=0.7,
        aabb=BOX,
        bf16=False,
    )
    back = configs.from_dict(FieldConfig, json.loads(json.dumps(configs.to_dict(cfg))))
    assert back == cfg
    assert isinstance(back.encoding, HashGridConfig) and isinstance(back.aabb, tuple)
    assert configs.from_dict(FieldConfig, configs.to_dict(FieldConfig())) == FieldConfig()
    assert "head" not in configs.to_dict(cfg)  # the method's choice, given at construction
