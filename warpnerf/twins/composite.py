"""Plain PyTorch twin of volume compositing, on the PADDED layout [R, K] with a validity mask.

The Warp kernel works on packed samples; this twin works on a padded copy, so comparing the two
also checks that the packed and padded layouts agree. Transmittance is an exclusive cumulative
product, and the early stop is the kernel's: sample i of a ray is used only while T_i >= stop_eps
(T_i = transmittance before sample i); the stop mask is detached (not differentiated), and
samples after the stop get weight 0 and zero gradient. Gradients come from torch autograd.
"""

from __future__ import annotations

import torch


def composite_padded(
    sigmas: torch.Tensor,
    features: torch.Tensor,
    t_starts: torch.Tensor,
    t_ends: torch.Tensor,
    mask: torch.Tensor,
    background: torch.Tensor,
    stop_eps: float = 1e-4,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Composite padded samples front to back.

    Args:
        sigmas: [R, K] densities (>= 0).
        features: [R, K, C] per-sample features (RGB, latents, ...).
        t_starts: [R, K] interval starts.
        t_ends: [R, K] interval ends.
        mask: [R, K] bool, True for real samples (a prefix of each row).
        background: [C] or [R, C].
        stop_eps: early-stop threshold on the transmittance.

    Returns:
        (color [R, C], opacity [R], depth [R] = sum w t_mid (not normalised), weights [R, K]).
    """
    delta = t_ends - t_starts
    alpha = torch.where(mask, 1.0 - torch.exp(-sigmas * delta), torch.zeros_like(sigmas))
    ones = torch.ones_like(alpha[:, :1])
    trans = torch.cumprod(torch.cat([ones, 1.0 - alpha[:, :-1]], dim=1), dim=1)
    keep = mask & (trans.detach() >= stop_eps)
    weights = torch.where(keep, trans * alpha, torch.zeros_like(alpha))
    opacity = weights.sum(dim=1)
    depth = (weights * 0.5 * (t_starts + t_ends)).sum(dim=1)
    bg = background.expand(sigmas.shape[0], features.shape[-1])
    color = (weights[..., None] * features).sum(dim=1) + (1.0 - opacity)[:, None] * bg
    return color, opacity, depth, weights
