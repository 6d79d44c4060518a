"""What each method hands to SDS: the VAE-calibrated latent blend (``gain_opacity``), its
measured gain (``measure_opacity_gain``) and the density blob's outer slope."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from warpnerf import methods
from warpnerf.catalogue import load_catalogue
from warpnerf.field import density_blob
from warpnerf.prior.interface import load_prior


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
    out = methods.gain_opacity(image, opacity, background, gain)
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

    def blend(p, a):
        image = p + (1.0 - a[..., None]) * background
        return methods.gain_opacity(image, a, background, 2.0)

    assert torch.autograd.gradcheck(blend, (premultiplied, alpha), atol=1e-6)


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
    assert methods.measure_opacity_gain(_PoolingPrior(), scenes, num_threads=1) <= 1.2


def test_the_embedded_vae_blends_edges_with_a_gain_about_two():
    """The embedded VAE's latent of a patch covered by c lies ~1 - (1 - c)^2 of the way to the
    object's (measured 2.1 over the catalogue), so the default gain is 2."""
    scenes = [load_catalogue().scene(i) for i in ("cube", "sphere", "frog")]
    gain = methods.measure_opacity_gain(load_prior(), scenes, num_threads=1)
    assert 1.6 <= gain <= 2.8


def test_gain_opacity_rejects_gains_below_one():
    with pytest.raises(ValueError, match="gain"):
        methods.gain_opacity(torch.zeros(1, 1, 1, 4), torch.zeros(1, 1, 1), torch.zeros(4), 0.5)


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


def test_latent_nerf_latents_apply_the_gain_over_the_white_latent():
    from warpnerf.cameras import evaluation_cameras
    from warpnerf.trainer import GenerateConfig, Trainer

    prior = load_prior()
    cfg = GenerateConfig(prompt="a red cube", method="latent-nerf", backend="tensorf", steps=1)
    trainer = Trainer(cfg, prior)
    cams = evaluation_cameras()[:2]
    args = (trainer.field, trainer.grid, cams, prior)
    kw = dict(background=trainer.background, render=cfg.render)
    with torch.no_grad():
        linear, out = methods.latent_nerf_latents(*args, **kw)
        gained, _ = methods.latent_nerf_latents(*args, **kw, opacity_gain=2.0)
    want = methods.gain_opacity(
        linear.permute(0, 2, 3, 1), out.opacity, trainer.background, 2.0
    ).permute(0, 3, 1, 2)
    assert torch.allclose(gained, want, atol=1e-6)
    assert 0.0 < float(out.opacity.max())  # the blob is there: the gain changed something
    assert not torch.allclose(gained, linear, atol=1e-3)


def test_encoded_background_swaps_only_what_is_empty():
    prior = load_prior()
    g = torch.Generator().manual_seed(0)
    white = methods.white_latent(prior)[None]  # [1, 16, 16, C]
    obj = torch.randn(2, 16, 16, prior.latent_channels, generator=g)
    opacity = torch.zeros(2, 16, 16)
    opacity[:, 4:12, 4:12] = 1.0
    opacity[1, 2, 2] = 0.5
    blended = methods.gain_opacity(_composite(obj, opacity, white), opacity, white, 2.0)
    blended.requires_grad_(True)
    out = methods.encoded_background(prior, blended, opacity, white, 2.0)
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


def test_the_vae_puts_no_white_latent_beside_an_object():
    """Why ``encoded_background`` exists: around a catalogue object, the encoder's latents of
    pure white pixels lie well off the white image's latent (measured: rms 0.7-1.1 per pixel
    for the embedded prior), a fifth of the object's own distance from white or more."""
    from warpnerf.cameras import evaluation_cameras
    from warpnerf.ops.sdf_scene import render_scene

    prior = load_prior()
    rgb, opacity, _ = render_scene(load_catalogue().scene("cube"), evaluation_cameras()[:4], 64)
    with torch.no_grad():
        z = prior.encode_image(rgb).permute(0, 2, 3, 1)
    white = methods.white_latent(prior)[None]
    cover = F.avg_pool2d(opacity[:, None], 4)[:, 0]
    off = (z - white).norm(dim=-1)
    assert float(off[cover == 0].mean()) > 0.15 * float(off[cover > 0.99].mean())


def test_a_latent_nerf_step_over_the_encoded_background():
    from warpnerf import outputs
    from warpnerf.cameras import evaluation_cameras
    from warpnerf.trainer import GenerateConfig, Trainer

    cfg = GenerateConfig(
        prompt="a red cube",
        method="latent-nerf",
        steps=4,
        latent_background="encoded",
        lambda_entropy=100.0,
        entropy_ramp=0.5,
    )
    trainer = Trainer(cfg, load_prior())
    records = [trainer.train_step() for _ in range(2)]
    assert all(torch.isfinite(torch.tensor(r["loss"])) for r in records)
    views = outputs.render_views(trainer, evaluation_cameras()[:2])
    assert views.rgb.shape == (2, 64, 64, 3) and bool(torch.isfinite(views.rgb).all())
    with pytest.raises(ValueError, match="latent_background"):
        GenerateConfig(prompt="a red cube", method="latent-nerf", latent_background="grey")


def test_encoded_from_renders_over_white_first_then_encoded():
    """``encoded_from=0.5`` of 4 steps: steps 0 and 1 are the white run's exactly (same losses),
    steps 2 and 3 use the encoded background; bad values name the option."""
    from warpnerf.trainer import GenerateConfig, Trainer

    base = dict(prompt="a red cube", method="latent-nerf", steps=4, seed=3)
    white = Trainer(GenerateConfig(**base), load_prior())
    switch = Trainer(
        GenerateConfig(**base, latent_background="encoded", encoded_from=0.5), load_prior()
    )
    seen = []
    for _ in range(2):
        seen.append(switch.latent_background_now())
        assert switch.train_step()["loss"] == white.train_step()["loss"]
    for _ in range(2):
        seen.append(switch.latent_background_now())
        switch.train_step()
    assert seen == ["white", "white", "encoded", "encoded"]
    with pytest.raises(ValueError, match="encoded_from needs latent_background 'encoded'"):
        GenerateConfig(**base, encoded_from=0.5)
    with pytest.raises(ValueError, match="encoded_from must be"):
        GenerateConfig(**base, latent_background="encoded", encoded_from=1.5)


def test_perp_neg_gives_front_and_back_cameras_the_opposite_view_as_negative(monkeypatch):
    """The trainer's Perp-Neg negatives: back cameras get "<prompt>, front view", front cameras
    "back view", side and top cameras none; weight 0 never calls it. Defaults per method."""
    from warpnerf import sds
    from warpnerf.cameras import Cameras
    from warpnerf.trainer import GenerateConfig, Trainer

    assert GenerateConfig(prompt="a castle").perp_neg == 1.0
    assert GenerateConfig(prompt="a castle", method="latent-nerf").perp_neg == 0.0
    with pytest.raises(ValueError, match="perp_neg must be"):
        GenerateConfig(prompt="a castle", perp_neg=-1.0)

    seen = []
    real = sds.perp_neg_noise

    def spy(prior, noisy, t, text, scale, negative):
        seen.append(negative)
        return real(prior, noisy, t, text, scale, negative)

    monkeypatch.setattr(sds, "perp_neg_noise", spy)
    # azimuth 0 is front, 90 side, 180 back; elevation 80 is top (the benchmark's view words)
    cams = Cameras([180.0, 0.0, 90.0, 0.0], [10.0, 10.0, 10.0, 80.0], 2.3, 45.0, resolution=16)
    monkeypatch.setattr("warpnerf.trainer.sample_training_cameras", lambda *a, **k: cams)
    base = dict(prompt="a castle", method="latent-nerf", steps=2, batch=4, seed=1)
    trainer = Trainer(GenerateConfig(**base, perp_neg=2.0), load_prior())
    trainer.train_step()
    assert cams.view_words() == ["back", "front", "side", "top"]
    (negative,) = seen
    assert negative.weight == 2.0 and negative.mask.tolist() == [True, True, False, False]
    assert torch.equal(negative.embeddings[0], trainer.embedding("front")[0])
    assert torch.equal(negative.embeddings[1], trainer.embedding("back")[0])
    Trainer(GenerateConfig(**base, perp_neg=0.0), load_prior()).train_step()
    assert len(seen) == 1
