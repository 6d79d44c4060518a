"""DreamFusion (Poole et al. 2022): an albedo field, shaded, encoded by the prior's VAE with
gradient, and pushed by SDS (``--method dreamfusion``).

Each step renders RGB images of the step's cameras at ``resolution`` with a shading drawn for
the step (albedo during a warm-up, then albedo / Lambertian / textureless with set
probabilities) under a light jittered around the prior's camera-relative light, upsamples them
(bilinear) to the prior's image size, and encodes them: SDS's gradient on the latents flows
back through the encoder into the field.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar

import torch
import torch.nn.functional as F

from warpnerf import _checks
from warpnerf.cameras import Cameras, light_directions
from warpnerf.field import AlbedoHead
from warpnerf.methods.base import MethodRender, RGBViews
from warpnerf.regularisers import Orientation


@dataclass(frozen=True)
class ShadingConfig:
    """When each step is rendered with albedo, Lambertian or textureless shading."""

    warmup: float = 0.1
    """Fraction of the steps rendered with albedo only (DreamFusion's warm-up)."""
    p_albedo: float = 0.2
    """After the warm-up: probability of an albedo render ..."""
    p_textureless: float = 0.2
    """... of a textureless (white albedo) render; the rest are Lambertian."""
    light_jitter: float = 20.0
    """Degrees (in azimuth and in elevation, uniformly) the light moves around the prior's
    camera-relative light (azimuth and elevation + 30 degrees)."""

    def __post_init__(self) -> None:
        _checks.check_float("warmup", self.warmup, low=0.0, high=1.0)
        _checks.check_float("p_albedo", self.p_albedo, low=0.0, high=1.0)
        _checks.check_float("p_textureless", self.p_textureless, low=0.0, high=1.0)
        if self.p_albedo + self.p_textureless > 1.0:
            raise ValueError(
                f"p_albedo + p_textureless must be <= 1, got {self.p_albedo + self.p_textureless}"
            )
        _checks.check_float("light_jitter", self.light_jitter, low=0.0, high=90.0)


def choose_shading(step: int, total: int, config: ShadingConfig, generator: torch.Generator) -> str:
    """The shading of one step; draws one uniform number from ``generator`` every step."""
    u = float(torch.rand((), generator=generator))
    if step < config.warmup * total or u < config.p_albedo:
        return "albedo"
    if u < config.p_albedo + config.p_textureless:
        return "textureless"
    return "lambertian"


def jittered_lights(cameras: Cameras, jitter: float, generator: torch.Generator) -> torch.Tensor:
    """[B, 3] light directions around the benchmark's camera-relative light (two uniforms per
    camera drawn from ``generator``)."""
    u = torch.rand(len(cameras), 2, generator=generator, dtype=torch.float64) * 2.0 - 1.0
    az = cameras.azimuth.double() + jitter * u[:, 0]
    el = cameras.elevation.double() + jitter * u[:, 1]
    return light_directions(az, el).float()


@dataclass(frozen=True)
class DreamFusionConfig:
    """DreamFusion's options (module docstring; the values chosen: docs/results.md)."""

    kind: ClassVar[str] = "dreamfusion"

    guidance: float = 10.0
    """Classifier-free guidance scale of SDS (score distillation wants more than sampling's
    7.5; 10 beat 30 with this prior)."""
    perp_neg: float = 1.0
    """Weight of view-negative Perp-Neg guidance (``sds.PerpNeg``: back views take the front
    view's prompt as their negative, front views the back's); 0: plain CFG."""
    resolution: int = 32
    """Render side, upsampled (bilinear) to the prior's image size when lower."""
    lambda_orientation: float = 1e-2
    """Weight of the orientation regulariser (shaded steps)."""
    shading: ShadingConfig = field(default_factory=ShadingConfig)
    """The step's shading and light."""

    def __post_init__(self) -> None:
        _checks.check_float("guidance", self.guidance, low=0.0)
        _checks.check_float("perp_neg", self.perp_neg, low=0.0, high=100.0)
        _checks.check_int("resolution", self.resolution, low=4, high=512)
        _checks.check_float("lambda_orientation", self.lambda_orientation, low=0.0)

    def check(self, representation) -> None:
        """Nothing to check: DreamFusion runs on every representation."""

    @staticmethod
    def tune(config):
        """DreamFusion's changes to a run's config (``generation.defaults``) on the
        representations it was tuned on (docs/results.md): ``_tune_tensorf``,
        ``_tune_hash_grid``, ``_tune_gaussians``."""
        from warpnerf.representations import (
            GaussianSplatsConfig,
            NerfactoConfig,
            NGPConfig,
            TensoRFConfig,
        )

        if isinstance(config.representation, TensoRFConfig):
            return _tune_tensorf(config)
        if isinstance(config.representation, NGPConfig | NerfactoConfig):
            return _tune_hash_grid(config)
        if isinstance(config.representation, GaussianSplatsConfig):
            return _tune_gaussians(config)
        return config

    def build(self, prior) -> DreamFusion:
        return DreamFusion(self, prior)


def _opaque_volume(config, rep_changes: dict, field_changes: dict):
    """The run with entropy 100 and a blob falling at 0.4 of its slope beyond its radius (the
    volumes' shared DreamFusion tune), plus a representation's own changes."""
    rep = config.representation
    field = dataclasses.replace(rep.field, blob_outer_slope=0.4, **field_changes)
    rep = dataclasses.replace(rep, field=field, **rep_changes)
    regs = dataclasses.replace(config.regularisers, lambda_entropy=100.0)
    return dataclasses.replace(config, representation=rep, regularisers=regs)


def _tune_tensorf(config):
    """On TensoRF: the factors at lr 0.02 with entropy 100 (the thin banana gains density) and
    a blob falling at 0.4 of its slope beyond its radius (the cone's base can grow)."""
    return _opaque_volume(config, {"lr": 2e-2}, {})


def _tune_hash_grid(config):
    """On the hash grid (ngp, nerfacto): 8 levels up to 128 cells and one hidden layer (a
    32-pixel render supervises nothing finer, and the finer levels grew haze that took the
    whole run to carve), with TensoRF's entropy 100 and blob slope 0.4, which only the
    smaller field took."""
    encoding = config.representation.field.encoding
    encoding = dataclasses.replace(encoding, num_levels=8, max_resolution=128)
    return _opaque_volume(config, {}, {"encoding": encoding, "layers": 1})


def _tune_gaussians(config):
    """On Gaussians: every step albedo-only, as DreamGaussian trains (shaded steps lowered the
    IoU), at most 10 000 Gaussians and 300 steps (more of either did not help)."""
    method = config.method
    shading = dataclasses.replace(method.shading, warmup=1.0)
    rep = config.representation
    rep = dataclasses.replace(rep, field=dataclasses.replace(rep.field, max_gaussians=10_000))
    run = dataclasses.replace(config.run, steps=300)
    return dataclasses.replace(
        config, method=dataclasses.replace(method, shading=shading), representation=rep, run=run
    )


class DreamFusion:
    """The method (module docstring) for one run's prior."""

    def __init__(self, config: DreamFusionConfig, prior) -> None:
        self.config, self.prior = config, prior
        self.head = AlbedoHead()
        self.render_resolution = config.resolution
        self.background = torch.ones(3)

    def latents(self, representation, cameras, step, steps, generator) -> MethodRender:
        """Shade, render, upsample and encode with gradient (draws the shading, then the light
        unless it is albedo, from ``generator``)."""
        cfg = self.config
        shading = choose_shading(step, steps, cfg.shading, generator)
        lights = None
        if shading != "albedo":
            lights = jittered_lights(cameras, cfg.shading.light_jitter, generator)
        out = representation.render_images(
            cameras,
            resolution=cfg.resolution,
            shading=shading,
            light_dirs=lights,
            background=self.background,
        )
        rgb, size = out.image, self.prior.image_size
        if cfg.resolution != size:
            rgb = F.interpolate(
                rgb.permute(0, 3, 1, 2), size=(size, size), mode="bilinear", align_corners=False
            ).permute(0, 2, 3, 1)
        return MethodRender(self.prior.encode_image(rgb.clamp(0.0, 1.0)), out, shading)

    def views(self, representation, step: int, steps: int) -> RGBViews:
        return RGBViews(representation)

    def regularisers(self) -> list:
        weight = self.config.lambda_orientation
        return [Orientation(weight)] if weight else []

    def hooks(self, representation, config) -> list:
        return []
