"""The two score-distillation methods: what each renders and hands to SDS as latents.

- ``dreamfusion_latents`` (DreamFusion, the RGB head): render RGB images of the albedo field
  (shaded as the step's ``shading`` says), upsample to the prior's image size when rendered
  lower, and encode them with the prior's VAE **with gradient**: SDS's gradient on the latents
  flows back through the encoder into the field.
- ``latent_nerf_latents`` (Latent-NeRF, the latent head): render the prior's latent channels
  directly at the latent resolution, over the latent of a white image (``white_latent``); no
  VAE in the loop.

Both take the same cameras and return ``(latents [B, C, h, w], render)``. The shared helpers
pick each step's shading (albedo during a warm-up, then albedo / Lambertian / textureless with
set probabilities) and its light (around the prior's own camera-relative light).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F

from warpnerf import _checks
from warpnerf.cameras import Cameras, light_directions
from warpnerf.field import NeRFField
from warpnerf.occupancy_grid import OccupancyGrid
from warpnerf.renderer import ImageRender, RenderConfig, render_images

METHODS = ("dreamfusion", "latent-nerf")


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
    """The light is the prior's camera-relative light (azimuth and elevation + 30 degrees)
    moved by up to this many degrees in each angle, uniformly: random, but around the light
    the embedded prior saw."""

    def __post_init__(self) -> None:
        _checks.check_float("warmup", self.warmup, low=0.0, high=1.0)
        _checks.check_float("p_albedo", self.p_albedo, low=0.0, high=1.0)
        _checks.check_float("p_textureless", self.p_textureless, low=0.0, high=1.0)
        if self.p_albedo + self.p_textureless > 1.0:
            raise ValueError(
                f"p_albedo + p_textureless must be <= 1, got {self.p_albedo + self.p_textureless}"
            )
        _checks.check_float("light_jitter", self.light_jitter, low=0.0, high=90.0)

    def to_dict(self) -> dict:
        return asdict(self)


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


def dreamfusion_latents(
    field: NeRFField,
    grid: OccupancyGrid,
    cameras: Cameras,
    prior,
    *,
    resolution: int,
    shading: str,
    light_dirs: torch.Tensor | None,
    background: torch.Tensor,
    render: RenderConfig,
) -> tuple[torch.Tensor, ImageRender]:
    """Render RGB at ``resolution``, upsample (bilinear) to ``prior.image_size`` if lower, and
    VAE-encode with gradient. Returns latents [B, C, h, w] and the render."""
    out = render_images(
        field,
        grid,
        cameras,
        resolution=resolution,
        shading=shading,
        light_dirs=light_dirs,
        background=background,
        config=render,
    )
    rgb = out.image
    size = prior.image_size
    if resolution != size:
        rgb = F.interpolate(
            rgb.permute(0, 3, 1, 2), size=(size, size), mode="bilinear", align_corners=False
        ).permute(0, 2, 3, 1)
    return prior.encode_image(rgb.clamp(0.0, 1.0)), out


def latent_nerf_latents(
    field: NeRFField,
    grid: OccupancyGrid,
    cameras: Cameras,
    prior,
    *,
    background: torch.Tensor,
    render: RenderConfig,
) -> tuple[torch.Tensor, ImageRender]:
    """Render the latent head at the prior's latent size over ``background`` ([C] or [h, w, C],
    e.g. ``white_latent``); returns latents [B, C, h, w] (channels first, as the UNet takes
    them) and the render."""
    out = render_images(
        field,
        grid,
        cameras,
        resolution=prior.latent_size,
        shading="albedo",
        background=per_ray_background(background, len(cameras)),
        config=render,
    )
    return out.image.permute(0, 3, 1, 2), out


def white_latent(prior, side: int | None = None) -> torch.Tensor:
    """[side, side, C] the prior's latent of a white image of ``side * latent_scale`` pixels
    (default: the prior's latent size): the Latent-NeRF background, per pixel. A VAE's latent of
    white is not spatially constant (its borders differ); a constant background would leave SDS
    a reason to paint that structure with density, a haze in front of the background."""
    side = prior.latent_size if side is None else side
    size = side * prior.latent_scale
    with torch.no_grad():
        white = torch.ones(1, size, size, 3, device=prior.device)
        return prior.encode_image(white)[0].permute(1, 2, 0).float().contiguous()


def per_ray_background(background: torch.Tensor, n_images: int) -> torch.Tensor:
    """A [C] background as it is, or an [H, W, C] one as [n_images * H * W, C] (ray order of
    ``render_images``)."""
    if background.dim() == 1:
        return background
    return background.reshape(-1, background.shape[-1]).repeat(n_images, 1)
