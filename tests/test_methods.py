"""The methods: every registered one conforms to ``Method`` and its views to ``Views``; what
each hands to SDS (DreamFusion's shading draws and lights; Latent-NeRF's VAE-calibrated blend
``gain_opacity``, its measured gain, the encoded background and when it starts); Perp-Neg's
negatives; the density blob's outer slope."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from tiny import tiny_config

from warpnerf import methods
from warpnerf.cameras import Cameras, evaluation_cameras
from warpnerf.catalogue import load_catalogue
from warpnerf.field import AlbedoHead, LatentHead, density_blob
from warpnerf.generation import Generation
from warpnerf.loop import Loop
from warpnerf.methods import DreamFusionConfig, LatentNeRFConfig, Method, ShadingConfig, Views
from warpnerf.methods import latent_blend as blend
from warpnerf.methods.dreamfusion import choose_shading, jittered_lights
from warpnerf.methods.latent_nerf import latent_render

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _composite(feature, opacity, background):
    """A latent image composited linearly: A * feature + (1 - A) * background."""
    a = opacity[..., None]
    return a * feature + (1.0 - a) * background


@pytest.mark.parametrize("gain", [1.0, 2.0, 3.5])
def test_gain_opacity_is_the_calibrated_blend_of_the_object_latent(gain):
    g = torch.Generator().manual_seed(0)
    feature = torch.randn(2, 5, 5, 4, generator=g, dtype=torch.float64)
    background = torch.randn(5, 5, 4, generator=g, dtype=torch.float64)
    opacity = torch.rand(2, 5, 5, generator=g, dtype=torch.float64)
    opacity[0, 0, 0], opacity[0, 0, 1], opacity[0, 0, 2] = 0.0, 1.0, 1e-6
    image = _composite(feature, opacity, background)
    out = blend.gain_opacity(image, opacity, background, gain)
    covered = (1.0 - (1.0 - opacity) ** gain)[..., None]
    want = covered * feature + (1.0 - covered) * background
    assert torch.allclose(out, want, atol=1e-9)
    if gain == 1.0:
        assert torch.allclose(out, image, atol=1e-12)


def test_gain_opacity_gradient_matches_finite_differences_down_to_zero_opacity():
    g = torch.Generator().manual_seed(1)
    background = torch.randn(3, 3, 2, generator=g, dtype=torch.float64)
    feature = torch.randn(1, 3, 3, 2, generator=g, dtype=torch.float64)
    opacity = torch.rand(1, 3, 3, generator=g, dtype=torch.float64) * 0.9 + 0.05
    opacity[0, 0, 0] = 1e-5  # below the small-opacity branch's switch
    premultiplied = (opacity[..., None] * feature).requires_grad_()
    alpha = opacity.clone().requires_grad_()

    def gained(p, a):
        image = p + (1.0 - a[..., None]) * background
        return blend.gain_opacity(image, a, background, 2.0)

    assert torch.autograd.gradcheck(gained, (premultiplied, alpha), atol=1e-6)


class _PoolingPrior:
    """A prior whose 'VAE' averages 4x4 patches: a linear encoder, whose gain must be 1."""

    latent_scale = 4
    image_size = 64
    latent_size = 16
    device = torch.device("cpu")

    def encode_image(self, rgb):
        return F.avg_pool2d(rgb.permute(0, 3, 1, 2), 4)


def test_a_linear_encoder_measures_gain_one():
    scenes = load_catalogue().scenes[:4]
    assert blend.measure_opacity_gain(_PoolingPrior(), scenes, num_threads=1) <= 1.2


def test_gain_opacity_rejects_gains_below_one():
    with pytest.raises(ValueError, match="gain"):
        blend.gain_opacity(torch.zeros(1, 1, 1, 4), torch.zeros(1, 1, 1), torch.zeros(4), 0.5)


def test_blob_outer_slope_bends_the_line_at_the_radius_only():
    r = torch.linspace(0.0, 1.7, 35, dtype=torch.float64)
    points = torch.stack([r, torch.zeros_like(r), torch.zeros_like(r)], dim=-1)
    linear = density_blob(points, 10.0, 0.5)
    bent = density_blob(points, 10.0, 0.5, 0.4)
    inside = r <= 0.5
    assert torch.equal(bent[inside], linear[inside])
    assert torch.allclose(bent[~inside], 0.4 * linear[~inside])
    at_one = torch.tensor([[0.6, 0.0, 0.8]], dtype=torch.float64)  # |x| = 1, the cone's base
    assert torch.allclose(density_blob(at_one, 10.0, 0.5, 0.4), torch.tensor([-4.0]).double())


def test_latent_render_applies_the_gain_over_the_white_latent(prior):
    rep = tiny_config("latent-nerf", "tensorf").representation
    rep = rep.build(LatentHead(prior.latent_channels), torch.Generator().manual_seed(0))
    cams = evaluation_cameras()[:2]
    white = blend.white_latent(prior)
    with torch.no_grad():
        linear, out = latent_render(rep, cams, prior, LatentNeRFConfig(latent_opacity_gain=1.0),
                                    background=white)  # fmt: skip
        gained, _ = latent_render(rep, cams, prior, LatentNeRFConfig(latent_opacity_gain=2.0),
                                  background=white)  # fmt: skip
    assert linear.shape == (2, prior.latent_channels, prior.latent_size, prior.latent_size)
    want = blend.gain_opacity(linear.permute(0, 2, 3, 1), out.opacity, white, 2.0)
    assert torch.allclose(gained, want.permute(0, 3, 1, 2), atol=1e-6)
    assert 0.0 < float(out.opacity.max())  # the blob is there: the gain changed something
    assert not torch.allclose(gained, linear, atol=1e-3)


@pytest.mark.parametrize("factor", [2, 3])
def test_supersampled_latents_are_the_block_means_of_the_finer_blend(prior, factor):
    rep = tiny_config("latent-nerf", "tensorf").representation
    rep = rep.build(LatentHead(prior.latent_channels), torch.Generator().manual_seed(0))
    cams, side = evaluation_cameras()[:2], prior.latent_size
    white = blend.white_latent(prior)
    config = LatentNeRFConfig(supersample=factor)
    with torch.no_grad():
        latents, out = latent_render(rep, cams, prior, config, background=white)
        fine = rep.render_images(cams, resolution=side * factor,
                                 background=blend.per_ray_background(
                                     white.repeat_interleave(factor, 0)
                                     .repeat_interleave(factor, 1), 2))  # fmt: skip
    assert latents.shape == (2, prior.latent_channels, side, side)
    assert out.opacity.shape == (2, side * factor, side * factor)
    bg = white.repeat_interleave(factor, 0).repeat_interleave(factor, 1)
    blended = blend.gain_opacity(fine.image, fine.opacity, bg, config.latent_opacity_gain)
    # the block mean by hand: each latent pixel averages its factor x factor fine pixels
    c = prior.latent_channels
    blocks = blended.reshape(2, side, factor, side, factor, c).mean(dim=(2, 4))
    torch.testing.assert_close(latents, blocks.permute(0, 3, 1, 2), atol=1e-6, rtol=1e-5)


def test_supersample_is_checked():
    with pytest.raises(ValueError, match="supersample"):
        LatentNeRFConfig(supersample=0)
    with pytest.raises(ValueError, match="supersample 2 needs latent_background 'white'"):
        LatentNeRFConfig(supersample=2, latent_background="encoded")


def test_encoded_background_swaps_only_what_is_empty(prior):
    g = torch.Generator().manual_seed(0)
    white = blend.white_latent(prior)[None]  # [1, 16, 16, C]
    obj = torch.randn(2, 16, 16, prior.latent_channels, generator=g)
    opacity = torch.zeros(2, 16, 16)
    opacity[:, 4:12, 4:12] = 1.0
    opacity[1, 2, 2] = 0.5
    blended = blend.gain_opacity(_composite(obj, opacity, white), opacity, white, 2.0)
    blended.requires_grad_(True)
    out = blend.encoded_background(prior, blended, opacity, white, 2.0)
    solid = opacity == 1.0
    assert torch.equal(out[solid], blended[solid])  # covered pixels keep the render's latents
    with torch.no_grad():  # empty pixels: the fp32 decode-encode of the render (no autocast)
        again = prior.encode_image(prior.decode_latents(blended.permute(0, 3, 1, 2)))
    again = again.permute(0, 2, 3, 1)
    empty, out_ = opacity == 0.0, out.detach()
    assert float((out_[empty] - again[empty]).square().mean().sqrt()) < 0.05  # bf16: ~0.006
    assert float((again[empty] - white.expand_as(again)[empty]).abs().max()) > 0.3  # it moved
    half = out_[1, 2, 2] - blended[1, 2, 2].detach()  # (1 - 0.5)^2 of the way to the VAE's
    torch.testing.assert_close(half, 0.25 * (again[1, 2, 2] - white[0, 2, 2]), atol=0.02, rtol=0)
    out.sum().backward()  # the decode-encode carries no gradient: d out / d render = 1
    assert torch.equal(blended.grad, torch.ones_like(blended))


def steps(run, n: int) -> list[dict]:
    loop = Loop(run, lambda row: None, log_every=1, checkpoint_every=10**9, progress=False)
    return [loop.step() for _ in range(n)]


def test_a_latent_nerf_step_over_the_encoded_background(prior):
    overrides = {("method", "latent_background"): "encoded", ("run", "steps"): 4,
                 ("regularisers", "lambda_entropy"): 100.0,
                 ("regularisers", "entropy_ramp"): 0.5}  # fmt: skip
    run = Generation(tiny_config("latent-nerf", "tensorf", overrides), prior)
    records = steps(run, 2)
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in records)
    # the entropy ramps over half the run: off at step 0, half its weight at step 1
    assert "loss_entropy" not in records[0] and records[1]["loss_entropy"] > 0
    views = run.views().images(evaluation_cameras()[:2])
    assert views.rgb.shape == (2, 64, 64, 3) and bool(torch.isfinite(views.rgb).all())
    assert views.albedo is None
    with pytest.raises(ValueError, match="latent_background"):
        LatentNeRFConfig(latent_background="grey")


def test_encoded_from_renders_over_white_first_then_encoded(prior):
    """``encoded_from=0.5`` of 4 steps: steps 0 and 1 are the white run's exactly (same losses),
    steps 2 and 3 use the encoded background; bad values name the option."""
    base = {("run", "steps"): 4, ("run", "seed"): 3}
    white = Generation(tiny_config("latent-nerf", "ngp", base), prior)
    encoded = {("method", "latent_background"): "encoded", ("method", "encoded_from"): 0.5}
    switch = Generation(tiny_config("latent-nerf", "ngp", {**base, **encoded}), prior)
    seen = [switch.method.encoded_at(step, 4) for step in range(4)]
    assert seen == [False, False, True, True]
    for a, b in zip(steps(switch, 2), steps(white, 2), strict=True):
        assert a["loss"] == b["loss"]
    assert steps(switch, 1)[0]["loss"] != steps(white, 1)[0]["loss"]
    assert switch.views().encoded and not white.views().encoded
    with pytest.raises(ValueError, match="encoded_from needs latent_background 'encoded'"):
        LatentNeRFConfig(encoded_from=0.5)
    with pytest.raises(ValueError, match="encoded_from must be"):
        LatentNeRFConfig(latent_background="encoded", encoded_from=1.5)


def test_perp_neg_gives_front_and_back_cameras_the_opposite_view_as_negative(prior, monkeypatch):
    """The step's Perp-Neg negatives: back cameras get "<prompt>, front view", front cameras
    "back view", side and top cameras none; weight 0 never calls it."""
    from warpnerf import sds

    with pytest.raises(ValueError, match="perp_neg must be"):
        DreamFusionConfig(perp_neg=-1.0)
    seen = []
    real = sds.perp_neg_noise

    def spy(prior, noisy, t, text, scale, negative):
        seen.append(negative)
        return real(prior, noisy, t, text, scale, negative)

    monkeypatch.setattr(sds, "perp_neg_noise", spy)
    # azimuth 0 is front, 90 side, 180 back; elevation 80 is top (the benchmark's view words)
    cams = Cameras([180.0, 0.0, 90.0, 0.0], [10.0, 10.0, 10.0, 80.0], 2.3, 45.0, resolution=16)
    monkeypatch.setattr("warpnerf.generation.sample_training_cameras", lambda *a, **k: cams)
    base = {("run", "steps"): 2, ("run", "batch"): 4, ("run", "seed"): 1}
    run = Generation(tiny_config("latent-nerf", "ngp", {**base, ("method", "perp_neg"): 2.0},
                                 prompt="a castle"), prior)  # fmt: skip
    steps(run, 1)
    assert cams.view_words() == ["back", "front", "side", "top"]
    (negative,) = seen
    assert negative.weight == 2.0 and negative.mask.tolist() == [True, True, False, False]
    assert torch.equal(negative.embeddings[0], run.guide.embedding("front")[0])
    assert torch.equal(negative.embeddings[1], run.guide.embedding("back")[0])
    plain = tiny_config("latent-nerf", "ngp", {**base, ("method", "perp_neg"): 0.0},
                        prompt="a castle")  # fmt: skip
    steps(Generation(plain, prior), 1)
    assert len(seen) == 1


# ------------------------------------------------------------------ the methods as types


@pytest.mark.parametrize("kind", list(methods.CONFIGS))
def test_every_registered_method_conforms_to_the_protocol(kind, prior):
    cls = methods.CONFIGS[kind]
    assert cls.kind == kind and methods.DEFAULT in methods.CONFIGS
    config = tiny_config(kind, "ngp").method
    method = config.build(prior)
    assert isinstance(method, Method) and method.config == config
    rep = tiny_config(kind, "ngp").representation.build(method.head, torch.Generator())
    views = method.views(rep, 0, 10)
    assert isinstance(views, Views) and views.representation is rep
    assert set(views.modes) >= {"textureless", "normals", "depth", "opacity"}
    cams = Cameras([0.0, 90.0], 15.0, 2.3, 45.0, resolution=method.render_resolution)
    out = method.latents(rep, cams, 0, 10, torch.Generator().manual_seed(0))
    side = prior.latent_size
    assert out.latents.shape == (2, prior.latent_channels, side, side)
    assert out.latents.requires_grad  # SDS's gradient reaches the representation
    if kind == "dreamfusion":
        assert method.head == AlbedoHead() and method.render_resolution == config.resolution
        assert views.modes[:2] == ("shaded", "albedo")
    else:
        assert method.head == LatentHead(prior.latent_channels) and out.shading == "latent"
        assert method.render_resolution == prior.latent_size and views.modes[0] == "decoded"


def test_the_methods_check_their_representation():
    from warpnerf.representations import NGPConfig, TensoRFConfig

    LatentNeRFConfig(size_hold=True).check(TensoRFConfig())
    with pytest.raises(ValueError, match="size_hold needs a representation"):
        LatentNeRFConfig(size_hold=True).check(NGPConfig())
    DreamFusionConfig().check(NGPConfig())  # DreamFusion runs on every representation


def test_choose_shading_draws_one_number_a_step_and_follows_the_probabilities():
    config = ShadingConfig(warmup=0.5, p_albedo=0.3, p_textureless=0.2)
    gen = torch.Generator().manual_seed(0)
    twin = torch.Generator().manual_seed(0)
    during = [choose_shading(s, 100, config, gen) for s in range(50)]
    assert during == ["albedo"] * 50
    torch.rand(50, generator=twin)
    assert torch.equal(gen.get_state(), twin.get_state())  # one uniform per step
    after = [choose_shading(50, 100, config, gen) for _ in range(4000)]
    counts = {k: after.count(k) / 4000 for k in ("albedo", "textureless", "lambertian")}
    # binomial standard deviations at n = 4000: about 0.007
    assert counts == pytest.approx({"albedo": 0.3, "textureless": 0.2, "lambertian": 0.5},
                                   abs=0.03)  # fmt: skip


def test_jittered_lights_move_the_benchmark_light_within_the_jitter():
    from warpnerf.cameras import light_directions

    cams = Cameras([0.0, 120.0, -60.0], [10.0, 40.0, 70.0], 2.3, 45.0)
    still = jittered_lights(cams, 0.0, torch.Generator().manual_seed(0))
    torch.testing.assert_close(still, cams.light_directions.float(), rtol=0, atol=1e-6)
    lights = jittered_lights(cams, 20.0, torch.Generator().manual_seed(1))
    u = torch.rand(3, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64) * 2 - 1
    want = light_directions(cams.azimuth.double() + 20 * u[:, 0],
                            cams.elevation.double() + 20 * u[:, 1])  # fmt: skip
    torch.testing.assert_close(lights, want.float(), rtol=0, atol=1e-6)
    angle = torch.rad2deg(torch.acos((lights * still).sum(-1).clamp(-1, 1)))
    assert bool((angle > 0.1).all()) and bool((angle < 20 * 2**0.5 + 1e-3).all())
