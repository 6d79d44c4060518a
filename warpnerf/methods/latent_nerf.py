"""Latent-NeRF (Metzer et al. 2022): a field that renders the prior's latents directly, scored
by SDS with no VAE in the loop (``--method latent-nerf``).

Each step renders the latent head at the prior's latent size over the latent of a white image
(``white_latent``), blended with the VAE-calibrated opacity (``latent_blend.gain_opacity``); as
an option the background is the VAE's own for the current render (``encoded``). On a
representation whose density has parameters of its own (TensoRF), the size hold
(``warpnerf.size_hold``) freezes the geometry once the object is as big as the prior draws it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import numpy as np
import torch

from warpnerf import _checks
from warpnerf.cameras import Cameras
from warpnerf.field import LatentHead
from warpnerf.methods.base import MethodRender, ViewImages
from warpnerf.methods.latent_blend import (
    encoded_background,
    gain_opacity,
    per_ray_background,
    white_latent,
    white_latent_pixels,
)
from warpnerf.size_hold import SizeHoldConfig, SizeHoldHook

LATENT_BACKGROUNDS = ("white", "encoded")


@dataclass(frozen=True)
class LatentNeRFConfig:
    """Latent-NeRF's options (module docstring; the values chosen: docs/results.md)."""

    kind: ClassVar[str] = "latent-nerf"

    guidance: float = 5.0
    """Classifier-free guidance scale of SDS (lower guidance grows the objects less)."""
    perp_neg: float = 0.0
    """Weight of view-negative Perp-Neg guidance (``sds.PerpNeg``); 0: plain CFG."""
    latent_opacity_gain: float = 2.0
    """Exponent k of the VAE-calibrated blend ``1 - (1 - A)^k`` (1: linear; 2 fits the embedded
    VAE, ``latent_blend.measure_opacity_gain``: measure it for another prior)."""
    latent_background: Literal["white", "encoded"] = "white"
    """The background latents: the white image's latent, or the VAE's own around each step's
    render (``encoded``: no growth, at 1.45x the step)."""
    encoded_from: float = 0.0
    """With ``latent_background encoded``: the fraction of the run rendered over the white
    latent before the encoded background takes over."""
    size_hold: bool = False
    """Freeze the density once the object is as big as the prior's own samples of the prompt
    (``warpnerf.size_hold``; on by default on TensoRF, whose density is separate)."""
    hold: SizeHoldConfig = field(default_factory=SizeHoldConfig)
    """The size hold's checks and target."""
    supersample: int = 1
    """Render the latents at this many times the prior's latent side and average each block
    (more rays per latent pixel: antialiased edges, and more pixels per Gaussian for their
    density control); 1: one ray per latent pixel. Needs the white background."""

    def __post_init__(self) -> None:
        _checks.check_float("guidance", self.guidance, low=0.0)
        _checks.check_float("perp_neg", self.perp_neg, low=0.0, high=100.0)
        _checks.check_float("latent_opacity_gain", self.latent_opacity_gain, low=1.0, high=16.0)
        if self.latent_background not in LATENT_BACKGROUNDS:
            raise ValueError(
                f"latent_background must be one of {LATENT_BACKGROUNDS}, "
                f"got {self.latent_background!r}"
            )
        _checks.check_float("encoded_from", self.encoded_from, low=0.0, high=1.0)
        if not isinstance(self.size_hold, bool):
            raise TypeError(f"size_hold must be a bool, got {self.size_hold!r}")
        if not isinstance(self.hold, SizeHoldConfig):
            raise TypeError(f"hold must be a SizeHoldConfig, got {type(self.hold).__name__}")
        _checks.check_int("supersample", self.supersample, low=1, high=8)
        if self.supersample > 1 and self.latent_background != "white":
            raise ValueError(
                f"supersample {self.supersample} needs latent_background 'white', "
                f"got {self.latent_background!r}"
            )
        if self.encoded_from and self.latent_background != "encoded":
            raise ValueError(
                f"encoded_from needs latent_background 'encoded', got {self.latent_background!r}"
            )

    def check(self, representation) -> None:
        """The size hold needs a representation whose density is separate from its colour."""
        if self.size_hold and not getattr(representation, "separable_density", False):
            raise ValueError(
                "size_hold needs a representation whose density has parameters of its own "
                f"(tensorf), got {representation.kind!r}"
            )

    @staticmethod
    def tune(config):
        """Latent-NeRF's changes to a run's config: the size hold where the density is
        separate from the colour (TensoRF, Gaussians), and on Gaussians the latents rendered
        at 4x their side (their density control gains 16x the pixels; docs/results.md)."""
        from warpnerf.representations import GaussianSplatsConfig

        method = config.method
        if getattr(config.representation, "separable_density", False):
            method = dataclasses.replace(method, size_hold=True)
        if isinstance(config.representation, GaussianSplatsConfig):
            method = dataclasses.replace(method, supersample=4)
        return dataclasses.replace(config, method=method)

    def build(self, prior) -> LatentNeRF:
        return LatentNeRF(self, prior)


def latent_render(
    representation,
    cameras: Cameras,
    prior,
    config: LatentNeRFConfig,
    *,
    background: torch.Tensor,
    side: int | None = None,
    encoded: bool = False,
):
    """Render the latent head at ``side`` (default: the prior's latent size) over
    ``background`` ([C] or [h, w, C]) and blend with ``gain_opacity``; ``encoded`` then swaps in
    the VAE's own background. Returns latents [B, C, h, w] and the render (whose ``opacity`` is
    the field's own)."""
    side = prior.latent_size if side is None else side
    factor = config.supersample
    if factor > 1 and background.dim() == 3:  # each latent pixel's background under its block
        background = background.repeat_interleave(factor, 0).repeat_interleave(factor, 1)
    fine = side * factor
    out = representation.render_images(
        cameras, resolution=fine, background=per_ray_background(background, len(cameras))
    )
    bg = background.reshape(-1, background.shape[-1]).expand(fine * fine, -1)
    bg = bg.reshape(1, fine, fine, -1)
    gain = config.latent_opacity_gain
    image = gain_opacity(out.image, out.opacity, bg, gain)
    if factor > 1:  # the mean of each factor x factor block: [N, side, side, C]
        pooled = torch.nn.functional.avg_pool2d(image.permute(0, 3, 1, 2), factor)
        return pooled, out
    if encoded:
        image = encoded_background(prior, image, out.opacity, bg, gain)
    return image.permute(0, 3, 1, 2), out


class LatentNeRF:
    """The method (module docstring) for one run's prior."""

    def __init__(self, config: LatentNeRFConfig, prior) -> None:
        self.config, self.prior = config, prior
        self.head = LatentHead(prior.latent_channels)
        self.render_resolution = prior.latent_size
        self.background = white_latent(prior)

    def encoded_at(self, step: int, steps: int) -> bool:
        """Whether the background is the encoded one at ``step``: from ``encoded_from`` of an
        ``encoded`` run on."""
        cfg = self.config
        return cfg.latent_background == "encoded" and step >= round(cfg.encoded_from * steps)

    def latents(self, representation, cameras, step, steps, generator) -> MethodRender:
        """The latent render over the white latent (no draws from ``generator``)."""
        latents, out = latent_render(
            representation,
            cameras,
            self.prior,
            self.config,
            background=self.background,
            encoded=self.encoded_at(step, steps),
        )
        return MethodRender(latents, out, "latent")

    @torch.no_grad()
    def render_area(self, representation, cameras: Cameras) -> float:
        """Mean ``image_areas`` (the prior gate's) of the render over the white latent at
        ``cameras``, decoded by the VAE: the size hold's measure of the object's size."""
        from warpnerf.prior.classifier import image_areas

        latents, _ = latent_render(
            representation, cameras, self.prior, self.config, background=self.background
        )
        return float(image_areas(self.prior.decode_latents(latents)).mean())

    def views(self, representation, step: int, steps: int) -> LatentViews:
        return LatentViews(self, representation, self.encoded_at(step, steps))

    def regularisers(self) -> list:
        return []

    def hooks(self, representation, config) -> list:
        """The size hold, when it is on."""
        if not self.config.size_hold:
            return []
        return [SizeHoldHook(self, representation, config.prompt, config.run.seed)]


class LatentViews:
    """A latent head shown through the prior's VAE: ``rgb`` is the decoded latent render (at
    side / latent_scale, over the latent of white), ``opacity`` the field's at full side."""

    def __init__(self, method: LatentNeRF, representation, encoded: bool, chunk: int = 8):
        self.method, self.representation = method, representation
        self.encoded, self.chunk = encoded, chunk
        channels = method.prior.latent_channels
        self.modes = ("decoded", *(f"latent {c}" for c in range(channels)))
        self.modes += ("textureless", "normals", "depth", "opacity")

    @torch.no_grad()
    def images(self, cameras: Cameras, shading: str = "lambertian", albedo: bool = True):
        """The decoded renders of ``cameras`` (a latent head has no albedo: ``albedo`` None)."""
        prior, rep = self.method.prior, self.representation
        rgbs, opacities = [], []
        for start in range(0, len(cameras), self.chunk):
            cams = cameras[start : start + self.chunk]
            side = cams.resolution // prior.latent_scale
            bg = white_latent(prior, side)
            latents, _ = latent_render(
                rep,
                cams,
                prior,
                self.method.config,
                background=bg,
                side=side,
                encoded=self.encoded,
            )
            rgbs.append(prior.decode_latents(latents).float().clamp(0, 1))
            opacities.append(rep.render_images(cams).opacity)
        return ViewImages(torch.cat(rgbs), torch.cat(opacities).clamp(0, 1), None)

    @torch.no_grad()
    def render_pose(self, pose, mode: str) -> np.ndarray:
        """[H, W, 3] the viewer's ``decoded`` image of a ``viewer_render.ViewPose`` (rendered
        at 1 / latent_scale of its side) or a raw ``latent k`` channel, min-max scaled."""
        prior, rep = self.method.prior, self.representation
        if mode == "decoded":
            s = prior.latent_scale
            pose = pose._replace(width=max(1, pose.width // s), height=max(1, pose.height // s))
        h, w = pose.height, pose.width
        if mode != "decoded":  # over the mean latent of white
            bg = self.method.background.reshape(-1, self.method.background.shape[-1]).mean(0)
            channel = rep.render_pose(pose, background=bg).color[:, int(mode.split()[1])]
            value = (channel - channel.min()) / (channel.max() - channel.min()).clamp_min(1e-6)
            return value[:, None].expand(-1, 3).reshape(h, w, 3).clamp(0, 1).numpy()
        bg = white_latent_pixels(prior, h, w)
        out = rep.render_pose(pose, background=bg)
        gain = self.method.config.latent_opacity_gain
        color = gain_opacity(out.color, out.opacity, bg, gain).reshape(1, h, w, -1)
        if self.encoded:
            opacity = out.opacity.reshape(1, h, w)
            color = encoded_background(prior, color, opacity, bg.reshape(1, h, w, -1), gain)
        latents = color.permute(0, 3, 1, 2)
        return prior.decode_latents(latents)[0].float().clamp(0, 1).numpy()

    def mesh_colors(self, vertices: torch.Tensor) -> None:
        """None: a latent field has no colours to put on a mesh."""
        return None
