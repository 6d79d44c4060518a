"""Plain PyTorch twin of Lambertian shading (same math as ``warpnerf.kernels.shading``).

    shade = ambient + (1 - ambient) * relu(n / sqrt(|n|^2 + eps^2) . l / |l|)
    rgb = albedo * shade;  textureless: rgb = shade repeated over 3 channels

``torch.relu`` has gradient 0 at 0, as the kernel does. The light gets no gradient.
"""

from __future__ import annotations

import torch


def lambert_factor(
    normals: torch.Tensor,
    light_dirs: torch.Tensor,
    batch_index: torch.Tensor,
    ambient: float,
    eps: float,
) -> torch.Tensor:
    """The shading factor [N] for normals [N, 3], lights [B, 3] and batch_index [N]."""
    n_hat = normals / torch.sqrt((normals * normals).sum(-1, keepdim=True) + eps * eps)
    light = light_dirs.detach()
    l_hat = (light / light.norm(dim=-1, keepdim=True))[batch_index.long()]
    return ambient + (1.0 - ambient) * torch.relu((n_hat * l_hat).sum(-1))


def lambertian_shade(
    albedo: torch.Tensor,
    normals: torch.Tensor,
    light_dirs: torch.Tensor,
    batch_index: torch.Tensor,
    ambient: float = 0.35,
    eps: float = 1e-6,
) -> torch.Tensor:
    """rgb [N, 3] = albedo [N, 3] * lambert_factor(...)."""
    return albedo * lambert_factor(normals, light_dirs, batch_index, ambient, eps)[:, None]


def textureless_shade(
    normals: torch.Tensor,
    light_dirs: torch.Tensor,
    batch_index: torch.Tensor,
    ambient: float = 0.35,
    eps: float = 1e-6,
) -> torch.Tensor:
    """rgb [N, 3]: the shading factor of a white (albedo = 1) surface, in all three channels."""
    return lambert_factor(normals, light_dirs, batch_index, ambient, eps)[:, None].expand(-1, 3)
