"""The hash-grid NeRF field of generation: density plus an albedo head or a latent head.

A point x in the scene box (world units, default [-1, 1]^3) is mapped to the unit cube, encoded
by the multiresolution hash grid (Warp kernels, ``warpnerf.ops.hash_encoding``) and fed to one
small MLP whose first output is the density pre-activation and whose other outputs are the head:

- ``density = activation(raw + blob(x))``. The activation is ``softplus`` by default
  (threestudio's choice with this blob): its gradient is bounded, so SDS can carve the blob
  into a shape within a few hundred steps; ``trunc_exp`` (exp with the gradient clamped at
  exp(15), Instant-NGP / torch-ngp) is there too, but with it the blob's centre starts at
  density e^10 and barely moves. ``blob(x) = blob_density *
  (1 - |x| / blob_radius)`` is the density blob of DreamFusion in Magic3D's linear form: it
  starts every run with a ball of radius ``blob_radius`` at the centre so that the first SDS
  steps see an object, and makes the empty space around it nearly transparent (at |x| = 0.85
  with the defaults the density is ~softplus(-7) = 1e-3) rather than the haze of density
  ~1 that a field with no bias starts with. It stays in the field for the whole run, as in the
  reference implementations; ``blob_density = 0`` removes it.
- the head (``Head``, given at construction by the method that trains the field):
  ``AlbedoHead``, 3 channels through a sigmoid (DreamFusion, the RGB head), or
  ``LatentHead(channels)``, raw channels (Latent-NeRF renders the prior's latents directly;
  they are unbounded).

The MLP runs in bfloat16 autocast when ``bf16`` is set and the device computes bfloat16 in
hardware (``warpnerf.precision``: AMX units make it ~4x cheaper than fp32; emulated, it would
cost 10-20x); its outputs are float32.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import nn

from warpnerf import _checks
from warpnerf.ops.hash_encoding import HashEncoding, HashGridConfig
from warpnerf.precision import autocast_bf16

DENSITY_ACTIVATIONS = ("softplus", "trunc_exp")


class _TruncExp(torch.autograd.Function):
    """exp(x) with the backward's exp clamped at x = 15 (keeps early gradients finite)."""

    @staticmethod
    def forward(ctx, x: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(max=15.0))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    """exp with a clamped gradient (see ``_TruncExp``)."""
    return _TruncExp.apply(x)


def density_blob(
    points: torch.Tensor, density: float, radius: float, outer_slope: float = 1.0
) -> torch.Tensor:
    """[M] Magic3D's linear blob ``density * (1 - |x| / radius)``, the pre-activation offset that
    starts every field (and nerfacto's proposals) from a ball at the centre; zeros for 0.

    Beyond ``radius`` the offset falls ``outer_slope`` times as steeply (1: Magic3D's one line).
    The ball's size and the price of density far out are then separate choices: at the default
    radius 0.5 the linear blob puts -10 on the pre-activation at |x| = 1, where the cone's base
    lies, which score distillation does not overcome in a run."""
    if density == 0.0:
        return torch.zeros(points.shape[0], dtype=points.dtype, device=points.device)
    inside = 1.0 - torch.linalg.vector_norm(points, dim=-1) / radius
    if outer_slope != 1.0:
        inside = torch.where(inside < 0.0, outer_slope * inside, inside)
    return density * inside


@dataclass(frozen=True)
class Head:
    """What a field's head outputs per point: ``channels`` values, ``activate``d."""

    channels: int
    """Output channels (3 for albedo; the prior's latent channels for a latent head)."""

    def __post_init__(self) -> None:
        _checks.check_int("channels", self.channels, low=1, high=64)

    def activate(self, raw: torch.Tensor) -> torch.Tensor:
        """The head's values from the MLP's raw outputs [M, channels]."""
        raise NotImplementedError

    @property
    def shadable(self) -> bool:
        """Whether the head is a colour that Lambertian shading can light."""
        return False


@dataclass(frozen=True)
class AlbedoHead(Head):
    """3 albedo channels in (0, 1) through a sigmoid (DreamFusion's RGB head)."""

    channels: int = 3

    def __post_init__(self) -> None:
        if self.channels != 3:
            raise ValueError(f"an albedo head has 3 channels, got {self.channels}")

    def activate(self, raw: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(raw)

    @property
    def shadable(self) -> bool:
        return True


@dataclass(frozen=True)
class LatentHead(Head):
    """Raw, unbounded latent channels (Latent-NeRF's head: the prior's latents)."""

    channels: int = 4

    def activate(self, raw: torch.Tensor) -> torch.Tensor:
        return raw


def check_head(head) -> Head:
    if not isinstance(head, Head) or type(head) is Head:
        raise TypeError(f"head must be an AlbedoHead or a LatentHead, got {head!r}")
    return head


def check_density(cfg) -> None:
    """The checks every field config shares: ``density_activation``, ``blob_density``,
    ``blob_radius`` and ``blob_outer_slope``."""
    if cfg.density_activation not in DENSITY_ACTIVATIONS:
        raise ValueError(
            f"density_activation must be one of {DENSITY_ACTIVATIONS}, "
            f"got {cfg.density_activation!r}"
        )
    _checks.check_float("blob_density", cfg.blob_density, low=0.0)
    _checks.check_float("blob_radius", cfg.blob_radius, positive=True)
    _checks.check_float("blob_outer_slope", cfg.blob_outer_slope, low=0.0, high=1.0)


@dataclass(frozen=True)
class FieldConfig:
    """Hyper-parameters of ``NeRFField`` (all validated on construction)."""

    encoding: HashGridConfig = field(
        default_factory=lambda: HashGridConfig(
            num_levels=12, log2_hashmap_size=16, base_resolution=16, max_resolution=512
        )
    )
    """The hash grid. A 64x64 generated object needs no 2048^3 level: finest 512."""
    hidden: int = 64
    """Width of the MLP's hidden layers."""
    layers: int = 2
    """Hidden layers of the MLP (>= 1)."""
    density_activation: str = "softplus"
    """``softplus`` or ``trunc_exp`` (module docstring)."""
    blob_density: float = 10.0
    """Blob offset of the density pre-activation at the centre (0: no blob)."""
    blob_radius: float = 0.5
    """Radius where the blob's offset crosses zero, world units (> 0)."""
    blob_outer_slope: float = 1.0
    """How steeply the blob falls beyond ``blob_radius``, relative to inside (``density_blob``)."""
    aabb: tuple[float, ...] = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    """The scene box mapped to the encoding's unit cube."""
    bf16: bool = True
    """Run the MLP in bfloat16 autocast where the CPU has bfloat16 units (AMX-BF16 or
    AVX512-BF16; float32 elsewhere, ``warpnerf.precision``); its outputs are float32."""

    def __post_init__(self) -> None:
        if not isinstance(self.encoding, HashGridConfig):
            raise TypeError(f"encoding must be a HashGridConfig, got {type(self.encoding)}")
        check_density(self)
        _checks.check_int("hidden", self.hidden, low=1, high=4096)
        _checks.check_int("layers", self.layers, low=1, high=16)
        if len(self.aabb) != 6 or any(self.aabb[i] >= self.aabb[i + 3] for i in range(3)):
            raise ValueError(f"aabb must be (x0, y0, z0, x1, y1, z1) with x0 < x1, got {self.aabb}")


class NeRFField(nn.Module):
    """Hash grid + MLP: ``density(x)`` and ``forward(x) -> (density, head)`` (module docstring).

    Args:
        config: the field's hyper-parameters.
        head: what the head outputs (default: albedo).
        generator: randomness of the table's initialisation (the MLP uses torch's default
            initialisation under the global seed; seed it for reproducibility).
    """

    def __init__(
        self,
        config: FieldConfig | None = None,
        generator: torch.Generator | None = None,
        head: Head | None = None,
    ):
        super().__init__()
        self.config = config if config is not None else FieldConfig()
        self.head = check_head(AlbedoHead() if head is None else head)
        cfg = self.config
        self.encoding = HashEncoding(cfg.encoding, generator)
        dims = [cfg.encoding.output_dim] + [cfg.hidden] * cfg.layers
        layers: list[nn.Module] = []
        for a, b in zip(dims[:-1], dims[1:], strict=True):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers.append(nn.Linear(dims[-1], 1 + self.head.channels))
        self.mlp = nn.Sequential(*layers)
        box = torch.tensor(cfg.aabb, dtype=torch.float32)
        self.register_buffer("box_min", box[:3].clone(), persistent=False)
        self.register_buffer("box_size", (box[3:] - box[:3]).clone(), persistent=False)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def param_groups(self, lr: float, lr_mlp: float) -> list[dict]:
        """Adam groups: the hash table at ``lr``, the MLP at ``lr_mlp``."""
        return [
            {"params": [self.encoding.table], "lr": lr},
            {"params": list(self.mlp.parameters()), "lr": lr_mlp},
        ]

    def blob(self, points: torch.Tensor) -> torch.Tensor:
        """[M] the density blob's pre-activation offset at world points [M, 3]."""
        cfg = self.config
        return density_blob(points, cfg.blob_density, cfg.blob_radius, cfg.blob_outer_slope)

    def _raw(self, points: torch.Tensor) -> torch.Tensor:
        _checks.check_tensor("points", points, shape=[None, 3], dtypes=[torch.float32])
        unit = (points - self.box_min) / self.box_size
        features = self.encoding(unit.contiguous())
        with autocast_bf16(self.config.bf16, features.device):
            return self.mlp(features).float()

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World points [M, 3] float32 -> (density [M] >= 0, head [M, out_channels])."""
        raw = self._raw(points)
        density = self._activate(raw[:, 0] + self.blob(points))
        return density, self.head.activate(raw[:, 1:])

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """World points [M, 3] -> density [M] (the ``sigma_fn`` of grids, normals, export)."""
        raw = self._raw(points)
        return self._activate(raw[:, 0] + self.blob(points))

    def _activate(self, x: torch.Tensor) -> torch.Tensor:
        if self.config.density_activation == "softplus":
            return torch.nn.functional.softplus(x)
        return trunc_exp(x)
