"""Noise schedules of diffusers scheduler configs, and the conversion of predictions to epsilon.

Shared by the prior loader (``interface``), the oracle prior and DDIM sampling; pure torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

PREDICTION_TYPES = ("epsilon", "v_prediction", "sample")


def epsilon_from_prediction(
    output: torch.Tensor, noisy_latents: torch.Tensor, abar: torch.Tensor, prediction_type: str
) -> torch.Tensor:
    """Convert a network's prediction into epsilon (float64 arithmetic, input's dtype out).

    Args:
        output: [B, C, h, w] the network output. noisy_latents: [B, C, h, w] x_t.
        abar: [B, 1, 1, 1] abar_t. prediction_type: "epsilon", "v_prediction" or "sample".
    """
    out, x = output.double(), noisy_latents.double()
    if prediction_type == "epsilon":
        eps = out
    elif prediction_type == "v_prediction":
        eps = abar.sqrt() * out + (1.0 - abar).sqrt() * x
    elif prediction_type == "sample":
        eps = (x - abar.sqrt() * out) / (1.0 - abar).sqrt()
    else:
        raise ValueError(
            f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}"
        )
    return eps.to(noisy_latents.dtype)


def alphas_cumprod_from_config(config: Mapping, where: str = "scheduler config") -> torch.Tensor:
    """abar_t of a diffusers scheduler config (DDPM / DDIM / PNDM / Euler share these keys).

    Supports ``trained_betas``, ``beta_schedule`` in linear, scaled_linear, squaredcos_cap_v2,
    and ``rescale_betas_zero_snr`` (the then-zero last abar is raised to 2^-24, as diffusers'
    Euler scheduler does, so that x0 stays finite).

    Returns:
        [T] float64.
    """
    n = int(config.get("num_train_timesteps", 1000))
    if n < 2:
        raise ValueError(f"{where}: num_train_timesteps must be >= 2, got {n}")
    start = float(config.get("beta_start", 0.0001))
    end = float(config.get("beta_end", 0.02))
    kind = config.get("beta_schedule", "linear")
    if config.get("trained_betas") is not None:
        betas = torch.tensor(config["trained_betas"], dtype=torch.float64)
    elif kind == "linear":
        betas = torch.linspace(start, end, n, dtype=torch.float64)
    elif kind == "scaled_linear":
        betas = torch.linspace(start**0.5, end**0.5, n, dtype=torch.float64) ** 2
    elif kind == "squaredcos_cap_v2":

        def abar(x: float) -> float:
            return math.cos((x + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = torch.tensor(
            [min(1 - abar((i + 1) / n) / abar(i / n), 0.999) for i in range(n)],
            dtype=torch.float64,
        )
    else:
        raise ValueError(
            f"{where}: beta_schedule must be linear, scaled_linear or squaredcos_cap_v2, "
            f"got {kind!r}"
        )
    abar_t = torch.cumprod(1.0 - betas, 0)
    if config.get("rescale_betas_zero_snr", False):
        root = abar_t.sqrt()
        root = (root - root[-1]) * root[0] / (root[0] - root[-1])
        abar_t = (root**2).clamp_min(2.0**-24)
    return abar_t
