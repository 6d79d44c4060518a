"""How a latent head's render meets the prior's VAE: the opacity blend, the white and the
encoded backgrounds (Latent-NeRF).

A VAE encoder neither blends linearly nor leaves empty pixels at the white image's latent, and
a latent render has to look like its encoding to score well: ``gain_opacity`` puts the
encoder's coverage curve into the blend, ``white_latent`` is the background as the VAE encodes
white, and ``encoded_background`` asks the VAE what it puts beside the current object.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F

from warpnerf import _checks
from warpnerf.precision import autocast_bf16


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


def encoded_background(
    prior, latents: torch.Tensor, opacity: torch.Tensor, background: torch.Tensor, gain: float
) -> torch.Tensor:
    """Swap the white background under a latent render for the VAE's own background.

    A VAE encoder mixes the whole image into every latent pixel, so beside an object the
    latents of white background lie off the white image's latent (docs/results.md measures by
    how much). A render over ``white_latent`` is therefore off the prior's data wherever it is
    empty, and SDS pushes every empty pixel toward what the VAE would have put there; the field
    can follow the pushes that add density and not the ones that would remove it, so objects
    grow.

    The fix is to ask the VAE: decode the render, encode it again (no gradient, bfloat16
    autocast where it runs in hardware, ``warpnerf.precision``) and take the result as the
    background, blended with the same ``(1 - A)^gain`` weights that ``gain_opacity`` gave
    ``background``. Empty pixels then hold what the VAE puts beside this very object, and the
    gradient reaches the field only through the opacity, as before.

    Args:
        prior: the prior whose VAE made the latents.
        latents: [N, H, W, C] the blended render (``gain_opacity`` over ``background``).
        opacity: [N, H, W] the field's opacity. background: the latents it was blended over
            ([C], [H, W, C] or [1, H, W, C]). gain: the blend's exponent.
    """
    channels_first = latents.detach().permute(0, 3, 1, 2)
    with torch.no_grad(), autocast_bf16(True, channels_first.device):
        decoded = prior.decode_latents(channels_first)
        again = prior.encode_image(decoded.float()).float()
    clear = (1.0 - opacity.clamp(0.0, 1.0)[..., None]).pow(gain)
    return latents + clear * (again.permute(0, 2, 3, 1) - background)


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


@functools.lru_cache(maxsize=8)
def white_latent_pixels(prior, h: int, w: int) -> torch.Tensor:
    """[h * w, C] the prior's latent of a white image of (h, w) latent pixels (cached: the
    viewer asks for the same sizes again and again)."""
    s = prior.latent_scale
    white = torch.ones(1, h * s, w * s, 3, device=prior.device)
    with torch.no_grad():
        return prior.encode_image(white)[0].permute(1, 2, 0).reshape(h * w, -1).float()
