"""Score-distillation variants: each against a hand-built reference, the oracle's analytic answers,
detachment, VSD's phi (copy, training, state), and bad arguments."""

from __future__ import annotations

import dataclasses
import json
import math

import pytest
import torch

from warpnerf.cameras import Cameras
from warpnerf.distillation import (
    CAMERA_DIM,
    DISTILLATIONS,
    NFSD_NEGATIVE_PROMPT,
    CSDOptions,
    ISMOptions,
    NFSDOptions,
    SDSOptions,
    VSDOptions,
    camera_features,
    distillation_from_config,
    make_distillation,
)
from warpnerf.prior.interface import Prior
from warpnerf.prior.oracle import DEFAULT_SCHEDULE, OraclePrior
from warpnerf.prior.schedule import ddim_scheduler, epsilon_from_prediction
from warpnerf.sds import PerpNeg, perp_neg_noise, sds_gradient, sds_loss, weight_one_minus_alpha

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # 2 shared cores: threads wait


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


class _StubPrior(Prior):
    """eps(x, t, e) = tanh((1 + t / T) x + M mean_L(e)): elementwise per row, text- and
    t-dependent, float64. Prompts are "a", "b", "c", "neg" (or any, if ``open_vocabulary``)."""

    def __init__(self, channels: int = 3, open_vocabulary: bool = False) -> None:
        self.device, self.dtype = torch.device("cpu"), torch.float64
        self.alphas_cumprod = ddim_scheduler(DEFAULT_SCHEDULE).alphas_cumprod.float()
        self.latent_channels, self.latent_scale, self.image_size = channels, 1, 8
        self.guidance_scale = 7.5
        self.mix = torch.randn(channels, 4, generator=_gen(1), dtype=torch.float64)
        self.open_vocabulary, self.calls, self.rows = open_vocabulary, 0, 0

    def encode_text(self, prompts):
        if not self.open_vocabulary and any(p not in ("a", "b", "c", "neg") for p in prompts):
            raise ValueError(f"unknown prompt in {prompts}")
        seeds = [sum(map(ord, p)) for p in prompts]
        return torch.stack(
            [torch.randn(2, 4, generator=_gen(s), dtype=torch.float64) for s in seeds]
        )

    def encode_unconditional(self):
        return torch.zeros(1, 2, 4, dtype=torch.float64)

    def predict_noise(self, noisy_latents, t, text_embeddings):
        self.calls, self.rows = self.calls + 1, self.rows + noisy_latents.shape[0]
        k = 1.0 + t.double().view(-1, 1, 1, 1) / self.num_train_timesteps
        shift = (text_embeddings.double().mean(1) @ self.mix.T)[:, :, None, None]
        return torch.tanh(k * noisy_latents.double() + shift).to(noisy_latents.dtype)


def _tiny_unet_prior():
    """A Prior over a tiny random diffusers UNet2DConditionModel (v-prediction, 4x8x8 latents)."""
    from diffusers import UNet2DConditionModel

    class _UNetPrior(_StubPrior):
        def __init__(self):
            super().__init__(channels=4)
            with torch.random.fork_rng():
                torch.manual_seed(0)
                self.unet = UNet2DConditionModel(
                    sample_size=8,
                    in_channels=4,
                    out_channels=4,
                    layers_per_block=1,
                    block_out_channels=(8, 16),
                    down_block_types=("DownBlock2D", "CrossAttnDownBlock2D"),
                    up_block_types=("CrossAttnUpBlock2D", "UpBlock2D"),
                    cross_attention_dim=4,
                    attention_head_dim=2,
                    norm_num_groups=4,
                )
            self.unet.requires_grad_(False).eval()
            self.prediction_type, self.dtype = "v_prediction", torch.float32

        def predict_noise(self, noisy_latents, t, text_embeddings):
            self.calls, self.rows = self.calls + 1, self.rows + noisy_latents.shape[0]
            with torch.no_grad():
                x = noisy_latents.float()
                out = self.unet(x, t, encoder_hidden_states=text_embeddings.float()).sample
                abar = self.alphas_cumprod.double()[t].view(-1, 1, 1, 1)
                return epsilon_from_prediction(out, x, abar, "v_prediction").to(noisy_latents.dtype)

        def encode_text(self, prompts):
            return super().encode_text(prompts).float()

        def encode_unconditional(self):
            return super().encode_unconditional().float()

    return _UNetPrior()


def _case(prior, b=3, dtype=torch.float64):
    g = _gen(11)
    c = prior.latent_channels
    z = torch.randn(b, c, 8, 8, generator=g, dtype=dtype)
    eps = torch.randn(b, c, 8, 8, generator=g, dtype=dtype)
    t = torch.tensor([30, 400, 900][:b])
    text = prior.encode_text(["a", "b", "a"][:b]).to(dtype)
    return z, eps, t, text


def _w(prior, t):
    return (1 - prior.alphas_cumprod.double()[t]).view(-1, 1, 1, 1)


def _branch(prior, x, t, emb):
    """One prediction per row in its own call: the references never batch branches."""
    return torch.cat(
        [prior.predict_noise(x[i : i + 1], t[i : i + 1], emb[i : i + 1]) for i in range(len(x))]
    )


def _x_t(prior, z, eps, t):
    """x_t with float64 coefficients rounded once to the latents' dtype (sds_gradient's rule)."""
    a = prior.alphas_cumprod.double()[t].view(-1, 1, 1, 1)
    return a.sqrt().to(z.dtype) * z + (1 - a).sqrt().to(z.dtype) * eps


def _uncond(prior, b):
    return prior.encode_unconditional().expand(b, -1, -1)


# ------------------------------------------------------------------------------- registry


def test_registry_names_classes_and_options():
    assert list(DISTILLATIONS) == ["sds", "vsd", "csd", "nfsd", "ism"]
    for name, cls in DISTILLATIONS.items():
        assert cls.name == name
        options = cls.options_type()
        assert dataclasses.is_dataclass(options)
        with pytest.raises(dataclasses.FrozenInstanceError):
            options.negative_prompt = "x"
    assert DISTILLATIONS["vsd"].trainable and not DISTILLATIONS["sds"].trainable
    assert DISTILLATIONS["ism"].t_range == (0.02, 0.5)


@pytest.mark.parametrize("name", ["sds", "csd", "nfsd", "ism"])
def test_config_round_trips_through_json(name):
    prior = _StubPrior()
    d = make_distillation(name, prior, guidance_scale=3.0, weighting="uniform")
    config = json.loads(json.dumps(d.to_config()))
    back = distillation_from_config(config, prior)
    assert type(back) is type(d) and back.options == d.options
    z, _, _, text = _case(prior)
    assert back.state_dict() == {} and d.update(z, text) is None and d.parameters() == []


# ------------------------------------------------------------------------------------ sds


@pytest.mark.parametrize("perp", [False, True])
def test_sds_is_sds_gradient_bit_for_bit(perp):
    prior = _StubPrior()
    z, eps, t, text = _case(prior)
    negative = PerpNeg(prior.encode_text(["b", "a", "b"]), torch.tensor([True, False, True]), 1.5)
    negative = negative if perp else None
    got = make_distillation("sds", prior, guidance_scale=7.5).gradient(
        z, text, t, noise=eps, negative=negative
    )
    want = sds_gradient(
        prior, z, text, t, 7.5, weight_one_minus_alpha, noise=eps, negative=negative
    )
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a, b)
    drawn = make_distillation("sds", prior).gradient(z, text, t, generator=_gen(4))
    assert torch.equal(drawn.noise, sds_gradient(prior, z, text, t, 7.5, generator=_gen(4)).noise)


def test_sds_negative_prompt_replaces_the_unconditional_branch():
    prior = _StubPrior()
    z, eps, t, text = _case(prior)
    r = make_distillation("sds", prior, negative_prompt="neg").gradient(z, text, t, noise=eps)
    x_t = _x_t(prior, z, eps, t)
    eps_n = _branch(prior, x_t, t, prior.encode_text(["neg"] * 3))
    eps_hat = eps_n + 7.5 * (_branch(prior, x_t, t, text) - eps_n)
    torch.testing.assert_close(r.grad, _w(prior, t) * (eps_hat - eps), rtol=0, atol=1e-12)
    empty = make_distillation("sds", prior, negative_prompt="").gradient(z, text, t, noise=eps)
    assert torch.equal(empty.grad, sds_gradient(prior, z, text, t, 7.5, noise=eps).grad)


def test_sds_at_guidance_one_pulls_to_the_prompted_candidate():
    """Oracle: eps_c - eps = sqrt(abar / (1 - abar)) (z - E_c[x0 | x_t]); prompt "a" is one
    candidate, so E_c = c_0 exactly."""
    candidates = torch.rand(2, 3, 8, 8, generator=_gen(5), dtype=torch.float64) * 2 - 1
    oracle = OraclePrior(candidates, {"a": [0], "b": [1]})
    z, eps, t, _ = _case(oracle)
    r = make_distillation("sds", oracle, guidance_scale=1.0).gradient(
        z, oracle.encode_text(["a"] * 3), t, noise=eps
    )
    a = oracle.alphas_cumprod.double()[t].view(-1, 1, 1, 1)
    want = (1 - a) * (a / (1 - a)).sqrt() * (z - candidates[0])
    torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------ csd


def test_csd_is_the_classifier_term_plus_its_negative():
    prior = _StubPrior()
    z, eps, t, text = _case(prior)
    x_t = _x_t(prior, z, eps, t)
    eps_u, eps_c = _branch(prior, x_t, t, _uncond(prior, 3)), _branch(prior, x_t, t, text)
    eps_n = _branch(prior, x_t, t, prior.encode_text(["neg"] * 3))
    prior.calls = 0
    plain = make_distillation("csd", prior, guidance_scale=4.0).gradient(z, text, t, noise=eps)
    assert prior.calls == 1  # one batched U-Net call
    torch.testing.assert_close(plain.grad, _w(prior, t) * 4.0 * (eps_c - eps_u), rtol=0, atol=1e-12)
    torch.testing.assert_close(plain.eps_guided, eps_u + 4.0 * (eps_c - eps_u), rtol=0, atol=1e-12)
    assert torch.equal(plain.noise, eps) and torch.equal(plain.noisy, x_t)
    d = make_distillation(
        "csd", prior, guidance_scale=4.0, negative_prompt="neg", negative_scale=2.0
    )
    got = d.gradient(z, text, t, noise=eps)
    want = _w(prior, t) * (4.0 * (eps_c - eps_u) - 2.0 * (eps_n - eps_u))
    torch.testing.assert_close(got.grad, want, rtol=0, atol=1e-12)


def test_csd_with_perp_neg_guides_as_perp_neg_noise():
    prior = _StubPrior()
    z, eps, t, text = _case(prior)
    negative = PerpNeg(prior.encode_text(["b", "c", "c"]), torch.tensor([True, False, True]), 1.0)
    got = make_distillation("csd", prior).gradient(z, text, t, noise=eps, negative=negative)
    x_t = _x_t(prior, z, eps, t)
    want_guided = perp_neg_noise(prior, x_t, t, text, 7.5, negative)
    torch.testing.assert_close(got.eps_guided, want_guided, rtol=0, atol=1e-12)
    eps_u = _branch(prior, x_t, t, _uncond(prior, 3))
    torch.testing.assert_close(got.grad, _w(prior, t) * (want_guided - eps_u), rtol=0, atol=1e-12)


def test_csd_direction_is_the_oracle_posterior_difference():
    """eps_c - eps_u = -sqrt(abar / (1 - abar)) (E_c[x0 | x_t] - E_u[x0 | x_t]): CSD descends
    towards the prompted group's posterior mean and away from the union's."""
    candidates = torch.rand(3, 3, 8, 8, generator=_gen(6), dtype=torch.float64) * 2 - 1
    oracle = OraclePrior(candidates, {"a": [0], "b": [1], "c": [2]})
    z, eps, t, _ = _case(oracle)
    t = torch.tensor([600, 900, 990])
    text = oracle.encode_text(["a", "b", "a"])
    r = make_distillation("csd", oracle, guidance_scale=2.0).gradient(z, text, t, noise=eps)
    x_t = _x_t(oracle, z, eps, t)
    mean_c = oracle.posterior_mean(x_t, t, text)
    mean_u = oracle.posterior_mean(x_t, t, _uncond(oracle, 3))
    a = oracle.alphas_cumprod.double()[t].view(-1, 1, 1, 1)
    want = -(1 - a) * 2.0 * (a / (1 - a)).sqrt() * (mean_c - mean_u)
    assert (mean_c - mean_u).abs().max() > 0.1  # the groups differ at these t
    torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------------- nfsd


def test_nfsd_against_reference_on_both_sides_of_small_t():
    prior = _StubPrior()
    z, eps, t, text = _case(prior)  # t = 30 < 200, then 400 and 900
    d = make_distillation("nfsd", prior, guidance_scale=7.5, negative_prompt="neg")
    assert d.negative_prompt == "neg"
    prior.rows = 0
    r = d.gradient(z, text, t, noise=eps)
    assert prior.rows == 2 * 3 + 2  # the negative is evaluated only where t >= 200
    x_t = _x_t(prior, z, eps, t)
    eps_u, eps_c = _branch(prior, x_t, t, _uncond(prior, 3)), _branch(prior, x_t, t, text)
    eps_n = _branch(prior, x_t, t, prior.encode_text(["neg"] * 3))
    delta_d = torch.stack([eps_u[0], eps_u[1] - eps_n[1], eps_u[2] - eps_n[2]])
    want = _w(prior, t) * (delta_d + 7.5 * (eps_c - eps_u))
    torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-12)


def test_nfsd_default_negative_follows_the_vocabulary():
    closed, open_ = _StubPrior(), _StubPrior(open_vocabulary=True)
    assert make_distillation("nfsd", closed).negative_prompt == ""
    assert make_distillation("nfsd", open_).negative_prompt == NFSD_NEGATIVE_PROMPT
    assert make_distillation("nfsd", open_, negative_prompt="").negative_prompt == ""
    z, eps, t, text = _case(closed)
    r = make_distillation("nfsd", closed).gradient(z, text, t, noise=eps)
    x_t = _x_t(closed, z, eps, t)
    eps_u, eps_c = _branch(closed, x_t, t, _uncond(closed, 3)), _branch(closed, x_t, t, text)
    delta_d = torch.stack([eps_u[0], 0 * eps_u[1], 0 * eps_u[2]])  # eps_u - eps_u from t = 200
    want = _w(closed, t) * (delta_d + 7.5 * (eps_c - eps_u))
    torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="unknown prompt"):
        make_distillation("nfsd", closed, negative_prompt="ugly")


# ------------------------------------------------------------------------------------ ism


def _ism_reference(prior, z, eps, t, text, scale, delta_t, delta_s, steps):
    """ISM row by row with Python integers and one call per prediction."""
    a = prior.alphas_cumprod.double()
    uncond = prior.encode_unconditional()
    rows = []
    for i in range(len(t)):
        ti = int(t[i])
        si = max(ti - delta_t, 0)
        cur = max(si - delta_s * steps, 0)
        x = a[cur].sqrt() * z[i : i + 1] + (1 - a[cur]).sqrt() * eps[i : i + 1]

        def step(x, e, frm, to):
            x0 = (x - (1 - a[frm]).sqrt() * e) / a[frm].sqrt()
            return a[to].sqrt() * x0 + (1 - a[to]).sqrt() * e

        while cur < si:
            nxt = min(cur + delta_s, si)
            x = step(x, prior.predict_noise(x, torch.tensor([cur]), uncond), cur, nxt)
            cur = nxt
        e_s = prior.predict_noise(x, torch.tensor([si]), uncond)
        x_t = step(x, e_s, si, ti)
        e_u = prior.predict_noise(x_t, torch.tensor([ti]), uncond)
        e_c = prior.predict_noise(x_t, torch.tensor([ti]), text[i : i + 1])
        rows.append((1 - a[ti]) * (e_u + scale * (e_c - e_u) - e_s))
    return torch.cat(rows)


def test_ism_against_reference():
    prior = _StubPrior()
    z, eps, t, text = _case(prior)
    # t = 30: s = 0 (no inversion); 400: s = 350 from 150; 900: s = 850, starting at 650 (noised)
    options = {"delta_t": 50, "delta_s": 100, "inversion_steps": 2}
    prior.calls = 0
    r = make_distillation("ism", prior, guidance_scale=5.0, **options).gradient(
        z, text, t, noise=eps
    )
    assert prior.calls == 2 + 1 + 1  # two batched inversion strides, eps_u at x_s, the guidance
    want = _ism_reference(prior, z, eps, t, text, 5.0, 50, 100, 2)
    torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-12)
    assert torch.equal(r.noise, eps) and not torch.allclose(r.noisy, _x_t(prior, z, eps, t))


def test_ism_inversion_is_exact_for_one_candidate():
    """One-candidate oracle: eps_hat(x, t) = (x - sqrt(abar_t) c) / sqrt(1 - abar_t), so DDIM
    keeps eps_0 = eps + sqrt(abar_0 / (1 - abar_0)) (z - c) along the whole inversion: x_t =
    sqrt(abar_t) c + sqrt(1 - abar_t) eps_0, and the guided score at t equals the one at s
    (every text sees c), so the gradient vanishes although z != c (SDS's does not)."""
    c = torch.rand(1, 3, 8, 8, generator=_gen(1), dtype=torch.float64) * 2 - 1
    oracle = OraclePrior(c)
    z, eps, t, _ = _case(oracle)
    t = torch.tensor([20, 300, 980])
    text = oracle.encode_text(["x"] * 3)
    r = make_distillation("ism", oracle).gradient(z, text, t, noise=eps)
    a0 = oracle.alphas_cumprod.double()[0]
    eps0 = eps + (a0 / (1 - a0)).sqrt() * (z - c)
    a = oracle.alphas_cumprod.double()[t].view(-1, 1, 1, 1)
    torch.testing.assert_close(r.noisy, a.sqrt() * c + (1 - a).sqrt() * eps0, rtol=0, atol=1e-10)
    assert r.grad.abs().max() < 1e-9
    sds = make_distillation("sds", oracle).gradient(z, text, t, noise=eps)
    assert sds.grad.abs().max() > 0.1


# ------------------------------------------------------------------------------------ vsd


@pytest.fixture(scope="module")
def unet_prior():
    return _tiny_unet_prior()


def _vsd_case(prior):
    z, eps, t, text = _case(prior, dtype=torch.float32)
    cameras = Cameras([10.0, 120.0, -60.0], [15.0, 30.0, 0.0], 2.3, 45.0)
    return z, eps, t, text, cameras


@pytest.mark.parametrize("copy", ["full", "lora"])
def test_vsd_starts_as_the_prior(unet_prior, copy):
    """phi is a copy with a zero-initialised camera MLP: eps_phi = eps_c, so the first gradient
    is w (eps_guided - eps_c)."""
    z, eps, t, text, cameras = _vsd_case(unet_prior)
    d = make_distillation("vsd", unet_prior, copy=copy)
    r = d.gradient(z, text, t, noise=eps, cameras=cameras)
    x_t = _x_t(unet_prior, z, eps, t)
    assert torch.equal(r.noisy, x_t)
    eps_u = _branch(unet_prior, x_t, t, _uncond(unet_prior, 3))
    eps_c = _branch(unet_prior, x_t, t, text)
    eps_guided = eps_u + 7.5 * (eps_c - eps_u)
    torch.testing.assert_close(r.eps_guided, eps_guided, rtol=0, atol=1e-5)
    want = _w(unet_prior, t).float() * (eps_guided - eps_c)
    torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-5)
    shared = d.phi.conv_in.weight is unet_prior.unet.conv_in.weight
    assert shared == (copy == "lora")
    n_phi = sum(p.numel() for p in d.parameters())
    n_unet = sum(p.numel() for p in unet_prior.unet.parameters())
    assert (n_phi > n_unet) if copy == "full" else (n_phi < n_unet / 2)


# Measured over 8 steps on this case: full 1.03 -> 0.72 at lr 1e-3; lora 1.03 -> 0.93 at 1e-2
# (its adapters reach only the attention projections of a random U-Net).
@pytest.mark.parametrize(("copy", "lr", "factor"), [("full", 1e-3, 0.8), ("lora", 1e-2, 0.97)])
def test_vsd_update_lowers_phi_loss_and_leaves_the_prior(unet_prior, copy, lr, factor):
    z, eps, t, text, cameras = _vsd_case(unet_prior)
    before = {k: v.clone() for k, v in unet_prior.unet.state_dict().items()}
    d = make_distillation("vsd", unet_prior, copy=copy, lr=lr, camera_dropout=0.0)
    features = camera_features(cameras, 3, z.device)
    start = float(d.diffusion_loss(z, text, t, eps, features).detach())
    losses = [d.update(z, text, t, cameras=cameras, noise=eps) for _ in range(8)]
    end = float(d.diffusion_loss(z, text, t, eps, features).detach())
    assert losses[0] == pytest.approx(start, rel=1e-6)
    assert end < factor * start, (start, end)
    for k, v in unet_prior.unet.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert all(p.grad is None for p in unet_prior.unet.parameters())
    # the camera path is live once trained: other cameras give another eps_phi
    other = Cameras([100.0, -20.0, 170.0], [60.0, 5.0, 45.0], 2.0, 45.0)
    g1 = d.gradient(z, text, t, noise=eps, cameras=cameras).grad
    g2 = d.gradient(z, text, t, noise=eps, cameras=other).grad
    assert not torch.allclose(g1, g2)


def test_vsd_state_round_trip_resumes_exactly(unet_prior):
    z, eps, t, text, cameras = _vsd_case(unet_prior)
    d = make_distillation("vsd", unet_prior, lr=1e-3)
    for seed in range(2):
        d.update(z, text, cameras=cameras, generator=_gen(seed))
    state = d.state_dict()
    resumed = make_distillation("vsd", unet_prior, lr=1e-3, seed=5)  # another init, overwritten
    resumed.load_state_dict(state)
    one = d.update(z, text, cameras=cameras, generator=_gen(9))
    two = resumed.update(z, text, cameras=cameras, generator=_gen(9))
    assert one == two
    for a, b in zip(d.parameters(), resumed.parameters(), strict=True):
        assert torch.equal(a, b)
    ga = d.gradient(z, text, t, noise=eps, cameras=cameras).grad
    assert torch.equal(ga, resumed.gradient(z, text, t, noise=eps, cameras=cameras).grad)


def test_vsd_on_the_embedded_prior_starts_as_the_prior():
    from warpnerf.prior.interface import load_prior

    prior = load_prior()
    g = _gen(3)
    z = torch.randn(2, 4, 16, 16, generator=g)
    eps = torch.randn(2, 4, 16, 16, generator=g)
    t = torch.tensor([150, 800])
    text = prior.encode_text(["a frog, front view", "a frog, back view"])
    d = make_distillation("vsd", prior)
    r = d.gradient(z, text, t, noise=eps, cameras=Cameras([0.0, 180.0], 15.0, 2.3, 45.0))
    eps_c = prior.predict_noise(r.noisy, t, text)
    eps_guided = prior.predict_noise_cfg(r.noisy, t, text, 7.5)
    want = _w(prior, t).float() * (eps_guided - eps_c)
    torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-4)
    loss = d.update(z, text, cameras=Cameras([0.0, 180.0], 15.0, 2.3, 45.0), generator=g)
    assert math.isfinite(loss) and loss > 0


def test_camera_features():
    cams = Cameras([0.0, 90.0], [10.0, 20.0], 2.3, 45.0)
    f = camera_features(cams, 2, torch.device("cpu"))
    assert f.shape == (2, CAMERA_DIM) and f.dtype == torch.float32
    assert torch.equal(f.view(2, 4, 4), cams.camera_to_world())
    assert torch.equal(camera_features(None, 3, torch.device("cpu")), torch.zeros(3, CAMERA_DIM))
    with pytest.raises(ValueError, match="cameras must have shape"):
        camera_features(torch.zeros(2, 12), 2, torch.device("cpu"))
    with pytest.raises(TypeError, match="cameras must be 3 Cameras"):
        camera_features(cams, 3, torch.device("cpu"))


# -------------------------------------------------------------------- every variant alike


@pytest.mark.parametrize("name", list(DISTILLATIONS))
def test_gradient_is_detached_and_reaches_the_latents_exactly(unet_prior, name):
    z, eps, t, text, cameras = _vsd_case(unet_prior)
    d = make_distillation(name, unet_prior)
    latents = z.clone().requires_grad_(True)
    r = d.gradient(latents * 1.0, text, t, noise=eps, cameras=cameras)
    assert not any(x.requires_grad for x in r)
    assert r.grad.shape == z.shape and r.weights.shape == (3,)
    sds_loss(latents, r.grad).backward()
    bound = 4 * torch.finfo(torch.float32).eps * (z.abs() + r.grad.abs())
    assert bool(((latents.grad - r.grad).abs() <= bound).all())
    assert all(p.grad is None for p in unet_prior.unet.parameters())


@pytest.mark.parametrize("name", list(DISTILLATIONS))
def test_perp_neg_composes_with_every_variant(unet_prior, name):
    """The guided prediction at the x_t each variant used is sds.perp_neg_noise's there."""
    z, eps, t, text, cameras = _vsd_case(unet_prior)
    negative = PerpNeg(
        unet_prior.encode_text(["b", "c", "c"]), torch.tensor([True, False, True]), 1.0
    )
    d = make_distillation(name, unet_prior)
    r = d.gradient(z, text, t, noise=eps, negative=negative, cameras=cameras)
    want = perp_neg_noise(unet_prior, r.noisy, t, text, 7.5, negative)
    torch.testing.assert_close(r.eps_guided, want, rtol=0, atol=1e-5)
    plain = d.gradient(z, text, t, noise=eps, cameras=cameras)
    assert not torch.allclose(plain.grad, r.grad)


@pytest.mark.parametrize("name", ["vsd", "ism"])
def test_negative_prompt_replaces_the_guided_unconditional(unet_prior, name):
    z, eps, t, text, cameras = _vsd_case(unet_prior)
    d = make_distillation(name, unet_prior, negative_prompt="neg", guidance_scale=3.0)
    r = d.gradient(z, text, t, noise=eps, cameras=cameras)
    eps_n = _branch(unet_prior, r.noisy, t, unet_prior.encode_text(["neg"] * 3))
    want = eps_n + 3.0 * (_branch(unet_prior, r.noisy, t, text) - eps_n)
    torch.testing.assert_close(r.eps_guided, want, rtol=0, atol=1e-5)
    plain = make_distillation(name, unet_prior, guidance_scale=3.0)
    assert not torch.allclose(plain.gradient(z, text, t, noise=eps, cameras=cameras).grad, r.grad)


@pytest.mark.parametrize("name", ["sds", "csd", "nfsd", "ism"])
def test_noise_comes_only_from_the_generator(name):
    prior = _StubPrior()
    z, _, t, text = _case(prior)
    d = make_distillation(name, prior)
    one, two = d.gradient(z, text, t, generator=_gen(7)), d.gradient(z, text, t, generator=_gen(7))
    assert torch.equal(one.grad, two.grad)
    assert torch.equal(one.noise, sds_gradient(prior, z, text, t, 1.0, generator=_gen(7)).noise)
    assert not torch.equal(one.grad, d.gradient(z, text, t, generator=_gen(8)).grad)


@pytest.mark.parametrize("name", ["sds", "csd", "nfsd", "ism"])
def test_a_non_finite_prediction_raises(name):
    prior = _StubPrior()
    prior.predict_noise = lambda x, t, e: torch.full_like(x, math.nan)
    z, eps, t, text = _case(prior)
    with pytest.raises(FloatingPointError, match="NaN or inf"):
        make_distillation(name, prior).gradient(z, text, t, noise=eps)


# ---------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("options_type", "changes", "error", "match"),
    [
        (SDSOptions, {"negative_prompt": 3}, TypeError, "negative_prompt must be"),
        (CSDOptions, {"negative_scale": -2.0}, ValueError, "negative_scale must be in"),
        (NFSDOptions, {"small_t": 2000}, ValueError, "small_t must be in"),
        (ISMOptions, {"delta_t": 0}, ValueError, "delta_t must be in"),
        (ISMOptions, {"delta_s": 1.5}, TypeError, "delta_s must be an int"),
        (ISMOptions, {"inversion_steps": 0}, ValueError, "inversion_steps must be in"),
        (VSDOptions, {"copy": "half"}, ValueError, "copy must be one of"),
        (VSDOptions, {"lr": 0.0}, ValueError, "lr must be > 0"),
        (VSDOptions, {"camera_dropout": 1.5}, ValueError, "camera_dropout must be in"),
        (VSDOptions, {"lora_rank": 0}, ValueError, "lora_rank must be in"),
    ],
)
def test_options_name_the_bad_field(options_type, changes, error, match):
    with pytest.raises(error, match=match):
        options_type(**changes)


def test_factory_and_state_reject_bad_arguments(unet_prior):
    prior = _StubPrior()
    with pytest.raises(ValueError, match="distillation must be one of"):
        make_distillation("dds", prior)
    with pytest.raises(ValueError, match=r"csd has no options \['delta_t'\]; its options"):
        make_distillation("csd", prior, delta_t=3)
    with pytest.raises(ValueError, match="must be a dict with a 'name'"):
        distillation_from_config({"guidance_scale": 1.0}, prior)
    with pytest.raises(ValueError, match="guidance_scale must be in"):
        make_distillation("sds", prior, guidance_scale=-1.0)
    with pytest.raises(ValueError, match="weighting must be one of"):
        make_distillation("sds", prior, weighting="snr")
    with pytest.raises(TypeError, match="options must be a SDSOptions"):
        DISTILLATIONS["sds"](prior, CSDOptions())
    with pytest.raises(TypeError, match="prior must be a warpnerf Prior"):
        DISTILLATIONS["csd"](object())
    with pytest.raises(TypeError, match="vsd needs a prior with a diffusers U-Net"):
        make_distillation("vsd", prior)
    with pytest.raises(ValueError, match="sds has no state"):
        make_distillation("sds", prior).load_state_dict({"phi": {}})
    vsd = make_distillation("vsd", unet_prior)
    with pytest.raises(ValueError, match="vsd state must have keys"):
        vsd.load_state_dict({"phi": {}})
    state = vsd.state_dict()
    state["phi"].pop(next(iter(state["phi"])))
    with pytest.raises(ValueError, match="phi state does not match: missing"):
        vsd.load_state_dict(state)


@pytest.mark.parametrize("name", list(DISTILLATIONS))
def test_gradient_rejects_bad_arguments(unet_prior, name):
    d = make_distillation(name, unet_prior)
    z, eps, t, text, _ = _vsd_case(unet_prior)
    cases = [
        ({"latents": z[:, :3]}, ValueError, "latents must have shape"),
        ({"t": torch.tensor([0, 1, 1000])}, ValueError, r"t must be in \[0, 999\]"),
        ({"text_embeddings": text[:2]}, ValueError, "text_embeddings must have shape"),
        ({"noise": eps, "generator": _gen(0)}, ValueError, "not both"),
        ({"noise": eps[:, :, :4]}, ValueError, "noise must have shape"),
        ({"negative": "back"}, TypeError, "negative must be a PerpNeg"),
        ({"negative": PerpNeg(text, torch.ones(2, dtype=bool), 1.0)}, ValueError, "negative.mask"),
    ]
    if name == "vsd":
        cases.append(({"cameras": torch.zeros(3, 4)}, ValueError, "cameras must have shape"))
    for changes, error, match in cases:
        args = {"latents": z, "text_embeddings": text, "t": t, "noise": eps, **changes}
        with pytest.raises(error, match=match):
            d.gradient(**args)


def test_the_bench_counts_each_variants_unet_passes():
    from warpnerf.bench.distillation import cases

    rows = {r["name"]: r for r in cases(reps=1)}
    passes = {name: (r["calls"], r["rows"]) for name, r in rows.items()}
    # one guided call of 2 x (conditional, unconditional); VSD adds phi's 2 rows
    assert passes["sds"] == passes["csd"] == passes["nfsd"] == (1, 4)
    assert passes["vsd"] == (2, 6) and passes["vsd update"] == (1, 2)
    assert passes["ism t=[700, 900]"][0] > passes["ism t=[250, 450]"][0] > 1  # longer inversion
    assert all(r["ms"] > 0 for r in rows.values())


def test_vsd_update_every_trains_phi_at_those_steps_of_a_run(prior):
    from tiny import tiny_config

    from warpnerf.generation import Generation
    from warpnerf.loop import Loop

    assert [make_distillation("vsd", prior, update_every=3).updates_at(s) for s in range(5)] == [
        True, False, False, True, False,
    ]  # fmt: skip
    assert not make_distillation("sds", prior).updates_at(0)
    overrides = {("distillation",): VSDOptions(update_every=2), ("run", "steps"): 4}
    run = Generation(tiny_config("latent-nerf", "tensorf", overrides), prior)
    phi = run.guide.distillation.phi
    before = [p.detach().clone() for p in phi.parameters() if p.requires_grad]
    loop = Loop(run, lambda row: None, log_every=1, checkpoint_every=10**9, progress=False)
    records = [loop.step() for _ in range(2)]
    assert ["loss_phi" in r for r in records] == [True, False]  # steps 0 and 1
    after = [p for p in phi.parameters() if p.requires_grad]
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))
