"""The tuned defaults and the shipped prior's measured properties: the only file that pins them.

Every number here was chosen by a measurement in docs/results.md (the section is named at each
assertion); changing one is a decision to re-measure, so this file fails until it is updated
with the new measurement. Every other test builds the values it needs explicitly.
"""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from warpnerf import methods, representations
from warpnerf.catalogue import VIEW_WORDS, load_catalogue
from warpnerf.fit import FIT_LR_MLP, FitConfig
from warpnerf.generation import GenerateConfig
from warpnerf.methods import ShadingConfig
from warpnerf.methods.latent_blend import measure_opacity_gain, white_latent
from warpnerf.size_hold import SizeHoldConfig

PAIRS = [(m, r) for m in ("dreamfusion", "latent-nerf") for r in ("ngp", "nerfacto", "tensorf")]


def defaults(method: str = "dreamfusion", representation: str = "tensorf") -> GenerateConfig:
    return GenerateConfig.defaults("a red cube", method, representation)


def test_the_default_method_and_representation():
    # section 5: TensoRF 4/12 beat the hash grid with both methods at a fraction of the step
    assert (methods.DEFAULT, representations.DEFAULT) == ("dreamfusion", "tensorf")
    config = GenerateConfig.defaults("a red cube")
    assert (config.method.kind, config.representation.kind) == ("dreamfusion", "tensorf")


@pytest.mark.parametrize(("method", "representation"), PAIRS)
def test_run_length_and_batch(method, representation):
    # section 12: 1200 steps (the cone's tip under the size hold; DreamFusion's banana peaks)
    run = defaults(method, representation).run
    assert (run.steps, run.batch, run.seed, run.lr_decay) == (1200, 2, 0, 1.0)


def test_guidance_and_perp_neg_per_method():
    # DreamFusion: 10 beat 30 (the probe); Perp-Neg 1 (section 9: mean IoU 0.881 against 0.873)
    dream = defaults("dreamfusion").method
    assert (dream.guidance, dream.perp_neg) == (10.0, 1.0)
    # Latent-NeRF: guidance 5 beat 7.5 on every primitive under the hold (section 11), no Perp-Neg
    latent = defaults("latent-nerf").method
    assert (latent.guidance, latent.perp_neg) == (5.0, 0.0)


def test_dreamfusion_render_and_shading():
    # 32 pixels: IoU 0.848 against 0.844 at 64, at a third of the step (docs/generation.md)
    dream = defaults("dreamfusion").method
    assert (dream.resolution, dream.lambda_orientation) == (32, 1e-2)
    assert dream.shading == ShadingConfig(warmup=0.1, p_albedo=0.2, p_textureless=0.2,
                                          light_jitter=20.0)  # fmt: skip


@pytest.mark.parametrize(("method", "representation"), PAIRS)
def test_learning_rate_entropy_and_blob_per_pair(method, representation):
    """Section 8: DreamFusion on TensoRF trains its factors at 0.02 with entropy 100 (the thin
    banana gains density); section 6: its blob falls at 0.4 of its slope beyond the radius (the
    cone's base can grow). DreamFusion on the hash grid (ngp, nerfacto) takes the same entropy
    and blob with a smaller field ("DreamFusion on the hash grid"). Every other pair keeps lr
    0.01, entropy 0.01 and the linear blob."""
    config = defaults(method, representation)
    tensorf = (method, representation) == ("dreamfusion", "tensorf")
    hash_grid = method == "dreamfusion" and representation in ("ngp", "nerfacto")
    assert config.representation.lr == (2e-2 if tensorf else 1e-2)
    assert config.representation.lr_mlp == 1e-3
    assert config.regularisers.lambda_entropy == (100.0 if tensorf or hash_grid else 1e-2)
    assert config.regularisers.lambda_opacity == 0.0 and config.regularisers.entropy_ramp == 0.0
    assert config.representation.field.blob_outer_slope == (0.4 if tensorf or hash_grid else 1.0)
    assert config.representation.field.blob_density == 10.0
    assert config.representation.field.blob_radius == 0.5


@pytest.mark.parametrize(("method", "representation"), [p for p in PAIRS if p[1] != "tensorf"])
def test_hash_grid_field_per_pair(method, representation):
    """DreamFusion on ngp and nerfacto: 8 levels up to 128 cells and one hidden layer (at a
    tuning seed, as high an IoU or higher at 0.56-0.74x the time); Latent-NeRF keeps 12 levels
    up to 512 and two hidden layers."""
    field = defaults(method, representation).representation.field
    small = method == "dreamfusion"
    assert (field.encoding.num_levels, field.encoding.max_resolution) == (
        (8, 128) if small else (12, 512)
    )
    assert (field.encoding.log2_hashmap_size, field.encoding.base_resolution) == (16, 16)
    assert (field.hidden, field.layers) == (64, 1 if small else 2)


@pytest.mark.parametrize("representation", ["ngp", "nerfacto", "tensorf", "gaussians"])
def test_latent_nerf_blend_background_and_size_hold(representation):
    """Section 6: the embedded VAE's gain is 2 (``test_the_embedded_vae_blends_with_gain_two``);
    section 7: the white background (encoded grows nothing but costs 1.45x the step); sections
    10-12: the size hold where the density is separate (TensoRF), every 25 steps from step 200
    at 0.96 of the unguided prior's area (8 samples per view, 30 DDIM steps)."""
    method = defaults("latent-nerf", representation).method
    assert (method.latent_opacity_gain, method.latent_background) == (2.0, "white")
    assert method.encoded_from == 0.0
    assert method.size_hold == (representation in ("tensorf", "gaussians"))
    # on Gaussians the latents at 4x their side: frog 0.582 -> 0.717, mean of six +0.075 (seed 0)
    assert method.supersample == (4 if representation == "gaussians" else 1)
    assert method.hold == SizeHoldConfig(every=25, samples_per_view=8, ddim_steps=30,
                                         guidance=1.0, ratio=0.96, warmup=200)  # fmt: skip


def test_tensorf_ranks_and_grids():
    # sections 3-5: ranks 4/12 are the capacity sweep's knee (0.825 against 0.750 at 16/48)
    field = defaults().representation.field
    assert (field.resolution, field.density_rank, field.appearance_rank) == (128, 4, 12)
    assert (field.appearance_dim, field.hidden) == (27, 64)
    grid = defaults().representation.grid
    assert (grid.resolution, grid.warmup, grid.every) == (64, 256, 16)


def test_hash_grid_size():
    # section 3: the finest level at 512 (a 64x64 object needs no 2048^3), 2^16 entries
    encoding = defaults("latent-nerf", "ngp").representation.field.encoding
    assert (encoding.num_levels, encoding.log2_hashmap_size) == (12, 16)
    assert (encoding.base_resolution, encoding.max_resolution) == (16, 512)


def test_fit_defaults():
    # the fit's MLP at 10x generation's rate (the photometric loss is better conditioned);
    # 4096 rays from 8 views: 31.9 dB on the frog in 600 steps
    assert FIT_LR_MLP == 1e-2
    config = FitConfig.defaults("frog")
    assert config.representation.kind == "tensorf" and config.representation.lr_mlp == 1e-2
    assert (config.steps, config.views, config.batch) == (600, 100, 8)
    assert (config.rays_per_step, config.resolution) == (4096, 64)


# ----------------------------------------------------------- the shipped (embedded) prior


def test_the_embedded_prior_shapes_and_guidance(prior):
    # the prior trained in warpnerf/prior (docs/results.md, "The embedded prior"): 64x64 RGB,
    # 4 x 16 x 16 latents, sampled at guidance 7.5
    assert (prior.image_size, prior.latent_size, prior.latent_scale) == (64, 16, 4)
    assert prior.latent_channels == 4 and prior.guidance_scale == 7.5


def test_the_embedded_vae_blends_with_gain_two(prior):
    """Section 6: the embedded VAE's latent of a patch covered by c lies ~1 - (1 - c)^2 of the
    way to the object's (2.05 over the catalogue), whence ``latent_opacity_gain`` 2."""
    scenes = [load_catalogue().scene(i) for i in ("cube", "sphere", "frog")]
    assert 1.6 <= measure_opacity_gain(prior, scenes, num_threads=1) <= 2.8


def test_the_embedded_vae_puts_no_white_latent_beside_an_object(prior):
    """Section 7, why ``encoded_background`` exists: around a catalogue object the encoder's
    latents of pure white pixels lie well off the white image's latent (rms 0.7-1.1 per pixel),
    a fifth of the object's own distance from white or more."""
    from warpnerf.cameras import evaluation_cameras
    from warpnerf.ops.sdf_scene import render_scene

    rgb, opacity, _ = render_scene(load_catalogue().scene("cube"), evaluation_cameras()[:4], 64)
    with torch.no_grad():
        z = prior.encode_image(rgb).permute(0, 2, 3, 1)
    white = white_latent(prior)[None]
    cover = F.avg_pool2d(opacity[:, None], 4)[:, 0]
    off = (z - white).norm(dim=-1)
    assert float(off[cover == 0].mean()) > 0.15 * float(off[cover > 0.99].mean())


@pytest.mark.long  # 48 DDIM samples of 30 steps: minutes on 2 busy cores
def test_the_unguided_target_is_the_ground_truths_size_and_guidance_inflates_it(prior):
    """Section 12: the cube's samples at guidance 1 have the area of the ground truth's renders
    from the training box (whence ``hold.guidance`` 1); at the prior's 7.5 they are a quarter
    bigger (1.26x)."""
    from warpnerf.prior.classifier import ground_truth_area
    from warpnerf.size_hold import prior_area

    scene = load_catalogue().by_prompt("a red cube")
    truth = sum(ground_truth_area(scene, v) for v in VIEW_WORDS) / len(VIEW_WORDS)
    plain = prior_area(prior, "a red cube", 8, 30, seed=0, guidance=1.0)
    guided = prior_area(prior, "a red cube", 4, 30, seed=0)
    assert abs(plain / truth - 1.0) < 0.1
    assert guided / truth > 1.15


def test_dreamfusion_on_gaussians():
    # docs/results.md, "3D Gaussians": albedo-only steps, a 10k budget and 300 steps (seed 0)
    config = defaults("dreamfusion", "gaussians")
    assert config.method.shading.warmup == 1.0  # never shaded
    assert (config.representation.field.max_gaussians, config.run.steps) == (10_000, 300)
    assert config.representation.normals == "depth"
