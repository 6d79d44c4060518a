"""The TensoRF field of generation: VM-decomposed density and appearance, albedo or latent head.

A drop-in replacement for ``warpnerf.field.NeRFField`` (same ``forward`` / ``density``
contract, same heads, blob and activations) whose representation is TensoRF's vector-matrix
(VM) decomposition (Chen et al. 2022) instead of a hash grid. A point x in the scene box
(world units, default [-1, 1]^3) is mapped to the unit cube, and the factors are sampled there
by Warp kernels (``warpnerf.ops.tensorf``; conventions in ``warpnerf.kernels.tensorf``):

- **density**: ``density = activation(s(x) + density_shift + blob(x))`` with
  ``s(x) = sum_m sum_r P^d_mr(a, b) L^d_mr(c)`` over the three plane-line components m and
  ``density_rank`` ranks r (no MLP: TensoRF's density is the factor sum itself). ``blob`` is
  NeRFField's Magic3D linear blob ``blob_density (1 - |x| / blob_radius)`` so that score
  distillation starts from a ball, and ``activation`` is ``softplus`` (default) or
  ``trunc_exp`` as there. ``density_shift`` defaults to 0: TensoRF's own shift (-10 with
  softplus) exists to make empty space transparent at the start, which the blob already does
  (pre-activation -7 at |x| = 0.85 with the defaults); a shift of -10 on top would cancel the
  blob's centre. Set it (and ``blob_density = 0``) for TensoRF's reconstruction setting.
- **appearance**: the ``3 appearance_rank`` terms ``P^a_mr(a, b) L^a_mr(c)`` are mapped by the
  basis matrix (linear, no bias) to ``appearance_dim`` features, then by a small MLP (one
  hidden layer of ``hidden`` units, ReLU) to the head it is built with: albedo (3 channels
  through a sigmoid, DreamFusion) or latent (raw channels, Latent-NeRF). No view
  direction: the score-distillation fields here are view-independent. The MLP runs in bfloat16
  autocast when ``bf16`` is set, as NeRFField's MLP (``warpnerf.precision``); the basis stays
  float32 (faster: see ``forward``).

Points outside the box are sampled at their **clamped** coordinates (the kernels clamp to the
unit cube): the factors continue constantly outside, and the blob (which is computed from the
unclamped world point) still makes the density fall off there. The point gradient is zero along
a clamped axis.

Regularisers (TensoRF's): ``l1_density()`` (mean absolute density factor, summed over the
components' planes and lines) and ``tv_loss()`` (total variation of the planes).
``upsample(resolution)`` grows the factors by bilinear/linear interpolation (TensoRF's schedule);
it replaces the factor parameters, so an optimiser must be rebuilt (``param_groups``) after it.

Parameters: ``3 (N + 1)^2 (R_d + R_a) + 3 (N + 1) (R_d + R_a)`` factors plus the basis and MLP;
at the defaults (N = 128, R_d = 16, R_a = 48) 3.23 M, against NeRFField's default 1.58 M.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from warpnerf import _checks
from warpnerf.field import AlbedoHead, Head, check_density, check_head, density_blob, trunc_exp
from warpnerf.ops.tensorf import init_vm_factors, vm_sample
from warpnerf.precision import autocast_bf16


@dataclass(frozen=True)
class TensoRFFieldConfig:
    """Hyper-parameters of ``TensoRFField`` (all validated on construction)."""

    resolution: int = 128
    """N, grid cells per axis of every plane and line (N + 1 vertices), in [1, 1024]."""
    density_rank: int = 4
    """R_d, rank of each density component (TensoRF: 16; 4 is the knee of the capacity sweep,
    docs/results.md)."""
    appearance_rank: int = 12
    """R_a, rank of each appearance component (TensoRF: 48; 12 with ``density_rank`` 4)."""
    appearance_dim: int = 27
    """Output width of the basis matrix, the head MLP's input (TensoRF: 27)."""
    hidden: int = 64
    """Width of the head MLP's hidden layer."""
    density_activation: str = "softplus"
    """``softplus`` or ``trunc_exp`` (as ``warpnerf.field``)."""
    blob_density: float = 10.0
    """Blob offset of the density pre-activation at the centre (0: no blob)."""
    blob_radius: float = 0.5
    """Radius where the blob's offset crosses zero, world units (> 0)."""
    blob_outer_slope: float = 1.0
    """How steeply the blob falls beyond ``blob_radius``, relative to inside (``density_blob``)."""
    density_shift: float = 0.0
    """Constant added to the density pre-activation (module docstring: 0 with the blob)."""
    init_scale: float = 0.1
    """Factors start as init_scale * N(0, 1) (TensoRF: 0.1)."""
    aabb: tuple[float, ...] = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    """The scene box mapped to the factors' unit cube."""
    bf16: bool = True
    """Run the head MLP in bfloat16 autocast where the CPU has bfloat16 units (float32
    elsewhere, ``warpnerf.precision``; the basis stays float32); outputs are float32."""

    def __post_init__(self) -> None:
        _checks.check_int("resolution", self.resolution, low=1, high=1024)
        _checks.check_int("density_rank", self.density_rank, low=1, high=512)
        _checks.check_int("appearance_rank", self.appearance_rank, low=1, high=512)
        _checks.check_int("appearance_dim", self.appearance_dim, low=1, high=4096)
        _checks.check_int("hidden", self.hidden, low=1, high=4096)
        check_density(self)
        _checks.check_float("density_shift", self.density_shift)
        _checks.check_float("init_scale", self.init_scale, positive=True)
        if (
            not isinstance(self.aabb, tuple)
            or len(self.aabb) != 6
            or not all(isinstance(v, (int, float)) and math.isfinite(v) for v in self.aabb)
            or any(self.aabb[i] >= self.aabb[i + 3] for i in range(3))
        ):
            raise ValueError(f"aabb must be (x0, y0, z0, x1, y1, z1) with x0 < x1, got {self.aabb}")
        if not isinstance(self.bf16, bool):
            raise TypeError(f"bf16 must be a bool, got {type(self.bf16).__name__}")


def _linear(fan_in: int, fan_out: int, bias: bool, generator: torch.Generator | None):
    """nn.Linear with torch's default init U(-1/sqrt(fan_in), 1/sqrt(fan_in)), drawn from
    ``generator`` so that the whole field is determined by it."""
    layer = nn.Linear(fan_in, fan_out, bias=bias)
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        layer.weight.copy_(torch.rand(fan_out, fan_in, generator=generator) * 2 * bound - bound)
        if bias:
            layer.bias.copy_(torch.rand(fan_out, generator=generator) * 2 * bound - bound)
    return layer


class TensoRFField(nn.Module):
    """VM-decomposed density and appearance: ``density(x)`` and ``forward(x) -> (density,
    head)`` (module docstring).

    Args:
        config: the field's hyper-parameters.
        generator: randomness of every parameter's initialisation (factors, basis, MLP); a CPU
            generator. ``None`` draws from torch's global generator.
        head: what the head outputs (default: albedo).
    """

    def __init__(
        self,
        config: TensoRFFieldConfig | None = None,
        generator: torch.Generator | None = None,
        head: Head | None = None,
    ):
        super().__init__()
        self.config = config if config is not None else TensoRFFieldConfig()
        cfg = self.config
        if not isinstance(cfg, TensoRFFieldConfig):
            raise TypeError(f"config must be a TensoRFFieldConfig, got {type(cfg).__name__}")
        self.head = check_head(AlbedoHead() if head is None else head)
        n, s = cfg.resolution, cfg.init_scale
        planes, lines = init_vm_factors(n, cfg.density_rank, s, generator)
        self.density_planes = nn.Parameter(planes)
        self.density_lines = nn.Parameter(lines)
        planes, lines = init_vm_factors(n, cfg.appearance_rank, s, generator)
        self.appearance_planes = nn.Parameter(planes)
        self.appearance_lines = nn.Parameter(lines)
        self.basis = _linear(3 * cfg.appearance_rank, cfg.appearance_dim, False, generator)
        self.mlp = nn.Sequential(
            _linear(cfg.appearance_dim, cfg.hidden, True, generator),
            nn.ReLU(),
            _linear(cfg.hidden, self.head.channels, True, generator),
        )
        box = torch.tensor(cfg.aabb, dtype=torch.float32)
        self.register_buffer("box_min", box[:3].clone(), persistent=False)
        self.register_buffer("box_size", (box[3:] - box[:3]).clone(), persistent=False)

    # ------------------------------------------------------------------ parameters
    def factors(self) -> list[nn.Parameter]:
        """The four factor tensors: density planes, lines; appearance planes, lines."""
        return [
            self.density_planes,
            self.density_lines,
            self.appearance_planes,
            self.appearance_lines,
        ]

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def density_parameters(self) -> list[nn.Parameter]:
        """The parameters the density depends on (the density factors; the blob is fixed):
        freezing them freezes the geometry and leaves the appearance free."""
        return [self.density_planes, self.density_lines]

    def param_groups(self, lr: float, lr_mlp: float) -> list[dict]:
        """Adam groups: the factors at ``lr``, the basis matrix and head MLP at ``lr_mlp``
        (TensoRF trains its basis with the network's learning rate)."""
        _checks.check_float("lr", lr, positive=True)
        _checks.check_float("lr_mlp", lr_mlp, positive=True)
        head = list(self.basis.parameters()) + list(self.mlp.parameters())
        return [{"params": self.factors(), "lr": lr}, {"params": head, "lr": lr_mlp}]

    # ------------------------------------------------------------------ evaluation
    def blob(self, points: torch.Tensor) -> torch.Tensor:
        """[M] the density blob's pre-activation offset at world points [M, 3]."""
        cfg = self.config
        return density_blob(points, cfg.blob_density, cfg.blob_radius, cfg.blob_outer_slope)

    def _unit(self, points: torch.Tensor) -> torch.Tensor:
        _checks.check_tensor("points", points, shape=[None, 3], dtypes=[torch.float32])
        return ((points - self.box_min) / self.box_size).contiguous()

    def _density(self, points: torch.Tensor, unit: torch.Tensor) -> torch.Tensor:
        s = vm_sample(unit, self.density_planes, self.density_lines, reduce=True)
        x = s + self.config.density_shift + self.blob(points)
        if self.config.density_activation == "softplus":
            return F.softplus(x)
        return trunc_exp(x)

    def forward(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World points [M, 3] float32 -> (density [M] >= 0, head [M, out_channels])."""
        unit = self._unit(points)
        density = self._density(points, unit)
        # The basis stays float32 even with bf16: under autocast its thin weight gradient
        # (27 x M times M x 36) is far slower than in float32.
        features = self.basis(vm_sample(unit, self.appearance_planes, self.appearance_lines))
        with autocast_bf16(self.config.bf16, features.device):
            head = self.mlp(features).float()
        return density, self.head.activate(head)

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """World points [M, 3] -> density [M] (the ``sigma_fn`` of grids, normals, export)."""
        return self._density(points, self._unit(points))

    # ------------------------------------------------------------------ regularisers
    def l1_density(self) -> torch.Tensor:
        """TensoRF's L1 sparsity loss: sum over the 3 components of mean |plane| + mean |line|
        of the density factors (a scalar)."""
        planes, lines = self.density_planes, self.density_lines
        return planes.abs().mean(dim=(1, 2, 3)).sum() + lines.abs().mean(dim=(1, 2)).sum()

    def tv_loss(self, density_weight: float = 1.0, appearance_weight: float = 1.0) -> torch.Tensor:
        """Total variation of the planes (a scalar): per plane stack, the mean squared
        difference of neighbouring vertices along each of the two axes, summed over the axes
        and components; density and appearance planes weighted and added."""

        def tv(planes: torch.Tensor) -> torch.Tensor:
            da = (planes[:, 1:] - planes[:, :-1]).square().mean(dim=(1, 2, 3))
            db = (planes[:, :, 1:] - planes[:, :, :-1]).square().mean(dim=(1, 2, 3))
            return (da + db).sum()

        return density_weight * tv(self.density_planes) + appearance_weight * tv(
            self.appearance_planes
        )

    # ------------------------------------------------------------------ schedule
    @torch.no_grad()
    def upsample(self, resolution: int) -> None:
        """Resample every factor to ``resolution`` cells per axis by bilinear (planes) and
        linear (lines) interpolation of the vertex values, and update ``config``.

        The vertex grid is align-corners (vertex 0 at coordinate 0, vertex N at 1), so an
        integer multiple of the old resolution reproduces the field exactly (up to rounding).
        The factor parameters are replaced: rebuild the optimiser afterwards.
        """
        _checks.check_int("resolution", resolution, low=1, high=1024)
        v = resolution + 1
        for name in ("density", "appearance"):
            planes = getattr(self, f"{name}_planes")
            lines = getattr(self, f"{name}_lines")
            # [3, V, V, R] -> [3, R, V, V] for interpolate, and back.
            p = F.interpolate(
                planes.permute(0, 3, 1, 2), size=(v, v), mode="bilinear", align_corners=True
            )
            l = F.interpolate(lines.permute(0, 2, 1), size=v, mode="linear", align_corners=True)
            setattr(self, f"{name}_planes", nn.Parameter(p.permute(0, 2, 3, 1).contiguous()))
            setattr(self, f"{name}_lines", nn.Parameter(l.permute(0, 2, 1).contiguous()))
        self.config = dataclasses.replace(self.config, resolution=resolution)
