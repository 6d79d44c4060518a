"""The two score-distillation methods: what each renders and hands to SDS as latents.

- ``dreamfusion_latents`` (DreamFusion, the RGB head): render RGB images of the albedo field
  (shaded as the step's ``shading`` says), upsample to the prior's image size when rendered
  lower, and encode them with the prior's VAE **with gradient**: SDS's gradient on the latents
  flows back through the encoder into the field.
- ``latent_nerf_latents`` (Latent-NeRF, the latent head): render the prior's latent channels
  directly at the latent resolution, over the latent of a white image (``white_latent``); no
  VAE in the loop with gradient. Its background is that white latent or, as an option, the
  VAE's own background for the current render (``encoded_background``): one decode and encode
  of the render per step, without gradient.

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
#: Latent-NeRF's background latents (``latent_nerf_latents``): the white image's latent, or the
#: VAE's own background around the current render (``encoded_background``).
LATENT_BACKGROUNDS = ("white", "encoded")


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
    opacity_gain: float = 1.0,
    resolution: int | None = None,
    latent_background: str = "white",
) -> tuple[torch.Tensor, ImageRender]:
    """Render the latent head at ``resolution`` (default: the prior's latent size) over
    ``background`` ([C] or [h, w, C], e.g. ``white_latent``) and blend the two with the
    VAE-calibrated opacity of ``gain_opacity``; with ``latent_background="encoded"`` the
    background is then replaced by the VAE's own (``encoded_background``). Returns latents
    [B, C, h, w] (channels first, as the UNet takes them) and the render (whose ``opacity`` is
    the field's own)."""
    check_latent_background(latent_background)
    side = prior.latent_size if resolution is None else resolution
    n = len(cameras)
    out = render_images(
        field,
        grid,
        cameras,
        resolution=side,
        shading="albedo",
        background=per_ray_background(background, n),
        config=render,
    )
    bg = background.reshape(-1, background.shape[-1]).expand(side * side, -1)
    bg = bg.reshape(1, side, side, -1)
    image = gain_opacity(out.image, out.opacity, bg, opacity_gain)
    if latent_background == "encoded":
        image = encoded_background(prior, image, out.opacity, bg, opacity_gain)
    return image.permute(0, 3, 1, 2), out


def check_latent_background(value) -> str:
    """``value`` if it is one of ``LATENT_BACKGROUNDS``, else ValueError naming them."""
    if value not in LATENT_BACKGROUNDS:
        raise ValueError(f"latent_background must be one of {LATENT_BACKGROUNDS}, got {value!r}")
    return value


def encoded_background(
    prior, latents: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor, gain: float
) -> torch.Tensor:
    """Swap the white background under a latent render for the VAE's own background.

    A VAE encoder mixes the whole image into every latent pixel: beside an object, the latents
    of pure white background lie off the white image's latent by an rms of 0.7-1.1 per pixel
    for the embedded prior (about a fifth of an object's distance from white): 0.87-1.25 one
    latent pixel away, still 0.48-0.96 four away. A Latent-NeRF render over ``white_latent`` is
    therefore off the prior's data wherever it is empty, and SDS pushes every empty pixel
    toward what the VAE would have put there. The field can follow the pushes that add density
    and not the ones that would remove it (there is none to remove): a ratchet, under which
    every object grows at much the same rate (docs/results.md, section 7, measures it).

    The fix is to ask the VAE: decode the render, encode it again (no gradient, bfloat16
    autocast) and take the result as the background, blended with the same ``(1 - A)^gain``
    weights that ``gain_opacity`` gave ``background``. Empty pixels then hold what the VAE puts
    beside this very object, and the gradient reaches the field only through the opacity, as
    before.

    Args:
        prior: the prior whose VAE made the latents.
        latents: [N, H, W, C] the blended render (``gain_opacity`` over ``background``).
        opacity: [N, H, W] the field's opacity. background: the latents it was blended over
            ([C], [H, W, C] or [1, H, W, C]). gain: the blend's exponent.
    """
    channels_first = latents.detach().permute(0, 3, 1, 2)
    device_type = channels_first.device.type
    with torch.no_grad(), torch.autocast(device_type, dtype=torch.bfloat16):
        decoded = prior.decode_latents(channels_first)
        again = prior.encode_image(decoded.float()).float()
    clear = (1.0 - opacity.clamp(0.0, 1.0)[..., None]).pow(gain)
    return latents + clear * (again.permute(0, 2, 3, 1) - background)


def gain_opacity(
    image: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor, gain: float
) -> torch.Tensor:
    """Re-blend a composited latent image with the opacity ``1 - (1 - A)^gain``.

    A VAE encoder does not blend linearly: the latent of a patch that an object covers by a
    fraction c lies ``1 - (1 - c)^k`` of the way from the background's latent to the object's
    (k about 2 for the embedded prior, ``measure_opacity_gain``), far more than c. A latent head
    composited linearly must then over-cover every edge patch to match, and its silhouette grows
    by about half a latent pixel. This blend puts the VAE's curve into the render instead:
    the object's un-premultiplied latent ``(image - (1 - A) bg) / A`` weighted by
    ``1 - (1 - A)^gain``, the background by ``(1 - A)^gain``. Differentiable; ``gain = 1`` is the
    identity.

    Args:
        image: [N, H, W, C] latents composited over ``background``.
        opacity: [N, H, W] their accumulated opacity A in [0, 1].
        background: [C], [H, W, C] or [1, H, W, C] the background latents.
        gain: the exponent k >= 1.
    """
    _checks.check_float("gain", gain, low=1.0)
    if gain == 1.0:
        return image
    a = opacity.clamp(0.0, 1.0)[..., None]
    clear = 1.0 - a
    premultiplied = image - clear * background
    # (1 - (1 - A)^k) / A, which tends to k as A -> 0
    small = a < 1e-4
    a_safe = torch.where(small, torch.ones_like(a), a)
    covered = -torch.expm1(gain * torch.log1p(-a.clamp(max=1.0 - 1e-7)))
    scale = torch.where(small, torch.full_like(a, gain), covered / a_safe)
    return scale * premultiplied + clear.pow(gain) * background


def measure_opacity_gain(
    prior, scenes=None, gains: torch.Tensor | None = None, num_threads: int = 2
) -> float:
    """The exponent k of ``gain_opacity`` that fits ``prior``'s VAE encoder best (least squares).

    Every scene (default: the whole catalogue) is rendered at the 8 evaluation cameras at the
    prior's image size and encoded. In each view, a latent pixel's object fraction is its
    latent's projection onto the line from the white latent to the mean latent of the fully
    covered pixels, clamped to [0, 1]; its coverage c is the ground-truth opacity averaged over
    the pixel's patch. The gain minimises the squared error of ``1 - (1 - c)^k`` against the
    object fraction over the edge pixels (0.02 < c < 0.98), searched over ``gains`` (default
    1 to 6 in steps of 0.05). A VAE that blended linearly would give 1.

    Returns:
        The best gain (float).
    """
    from warpnerf.catalogue import load_catalogue
    from warpnerf.evaluate import ground_truth

    scenes = load_catalogue().scenes if scenes is None else scenes
    gains = torch.arange(1.0, 6.0001, 0.05, dtype=torch.float64) if gains is None else gains
    s = prior.latent_scale
    white = white_latent(prior).permute(2, 0, 1).double()  # [C, h, w]
    coverage, fraction = [], []
    for scene in scenes:
        gt = ground_truth(scene, resolution=prior.image_size, num_threads=num_threads)
        with torch.no_grad():
            latents = prior.encode_image(gt.rgb.to(prior.device).float()).double().cpu()
        cover = F.avg_pool2d(gt.opacity.double()[:, None], s)[:, 0]  # [N, h, w]
        for z, c in zip(latents, cover, strict=True):
            full = c > 0.999
            edge = (c > 0.02) & (c < 0.98)
            if int(full.sum()) < 3 or not bool(edge.any()):
                continue
            axis = z[:, full].mean(dim=1)[:, None, None] - white  # [C, h, w]
            frac = ((z - white) * axis).sum(0) / (axis**2).sum(0).clamp_min(1e-12)
            coverage.append(c[edge])
            fraction.append(frac[edge].clamp(0.0, 1.0))
    if not coverage:
        raise ValueError("scenes gave no partly covered latent pixels to measure the gain on")
    c, frac = torch.cat(coverage), torch.cat(fraction)
    model = 1.0 - (1.0 - c[None, :]) ** gains[:, None]  # [G, P]
    errors = ((model - frac[None, :]) ** 2).mean(dim=1)
    return float(gains[int(errors.argmin())])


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
