"""What a NeRF representation is to the rest of warpnerf: the ``Representation`` and ``Sampler``
protocols, and ``VolumeRepresentation``, a field plus a sampler behind the volume renderer.

A representation turns cameras (or rays) into images of its head (albedo or latents), knows
its parameters (Adam groups at its own learning rates), its update between steps (the
sampler's; Gaussians densify, editing the optimizer ``attach`` gave them), the regularisers it
brings, and which of its parameters are the geometry alone (``None`` where density and colour
share them). Methods, the training loop, evaluation, export and the viewer only ever talk to
this protocol: whole images of cameras (``render_images``), a viewer pose (``render_pose``,
``render_geometry``), some pixels of cameras' images (``render_pixels``, the fit) and the head
at points (``head_values``, mesh colours). Only a representation that marches rays also renders
arbitrary rays (``render_rays``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol, runtime_checkable

import torch
from torch import nn

from warpnerf import _checks
from warpnerf.cameras import Cameras, generate_rays
from warpnerf.field import Head
from warpnerf.ops.marching import PackedSamples
from warpnerf.renderer import (
    ImageRender,
    RenderConfig,
    RenderOutput,
    render_images,
    render_rays,
    render_rays_chunked,
)


@runtime_checkable
class Sampler(Protocol):
    """Where a ray's samples go: the occupancy grid (ngp, tensorf) or proposal networks."""

    occupied_fraction: float
    #: The share the field itself occupies at the last update, without the sampler's memory
    #: (the grid's max-EMA trails a shrinking field; the proposal lattice has none).
    field_fraction: float

    def march(
        self, origins: torch.Tensor, directions: torch.Tensor, step_size: float, **kwargs
    ) -> PackedSamples: ...

    def update(self, step: int, sigma_fn, step_size: float, generator=None) -> bool: ...

    def param_groups(self, lr: float) -> list[dict]: ...

    def render_losses(self, weights: torch.Tensor) -> dict[str, torch.Tensor]: ...


@runtime_checkable
class Representation(Protocol):
    """A scene model the methods render and train (module docstring)."""

    config: object
    head: Head
    #: The scene box (x0, y0, z0, x1, y1, z1): the export's density grid, the viewer's depth.
    aabb: tuple[float, ...]
    #: A number the adaptive max-t schedule watches settle (the occupancy grid's occupied
    #: fraction; for Gaussians the share of their budget in use).
    occupied_fraction: float
    #: The share of space the geometry occupies now, measured without the sampler's memory
    #: (``Sampler.field_fraction``): what the early stop watches settle.
    field_fraction: float
    #: Whether ``field_fraction`` measures occupied space, so that the early stop may read it
    #: as the geometry settling (False for Gaussians: their budget's share).
    occupancy_is_geometry: bool

    def render_images(
        self,
        cameras: Cameras,
        *,
        resolution: int | None = None,
        shading: str = "albedo",
        light_dirs: torch.Tensor | None = None,
        background: torch.Tensor | None = None,
    ) -> ImageRender: ...

    def render_rays(
        self,
        origins: torch.Tensor,
        directions: torch.Tensor,
        *,
        shading: str = "albedo",
        light_dirs: torch.Tensor | None = None,
        image_index: torch.Tensor | None = None,
        background: torch.Tensor | None = None,
    ) -> RenderOutput: ...

    def render_pose(
        self,
        pose,
        *,
        shading: str = "albedo",
        light_dirs: torch.Tensor | None = None,
        background: torch.Tensor | None = None,
    ) -> RenderOutput: ...

    def render_pixels(
        self,
        cameras: Cameras,
        image_index: torch.Tensor,
        pixels: torch.Tensor,
        *,
        shading: str = "albedo",
        light_dirs: torch.Tensor | None = None,
        background: torch.Tensor | None = None,
    ) -> RenderOutput: ...

    def render_geometry(self, pose, mode: str) -> torch.Tensor: ...

    def head_values(self, points: torch.Tensor) -> torch.Tensor: ...

    def density(self, points: torch.Tensor) -> torch.Tensor: ...

    def param_groups(self) -> list[dict]: ...

    def attach(self, optimizer: torch.optim.Optimizer) -> None: ...

    def update(self, step: int, generator: torch.Generator) -> None: ...

    def log_fields(self) -> dict: ...

    def regularisers(self) -> list: ...

    def density_parameters(self) -> list[nn.Parameter] | None: ...

    def num_parameters(self) -> int: ...

    def state_dict(self) -> dict: ...

    def load_state_dict(self, state: dict) -> None: ...


@dataclass(frozen=True)
class GridConfig:
    """The Instant-NGP occupancy grid that ngp and tensorf sample through."""

    resolution: int = 64
    """Cells per axis."""
    warmup: int = 256
    """Steps during which grid updates evaluate every cell."""
    every: int = 16
    """Steps between grid updates."""

    def __post_init__(self) -> None:
        _checks.check_int("resolution", self.resolution, low=8, high=512)
        _checks.check_int("warmup", self.warmup, low=0)
        _checks.check_int("every", self.every, low=1)

    def build(self, aabb):
        from warpnerf.occupancy_grid import OccupancyGrid

        return OccupancyGrid(
            self.resolution, aabb, warmup_steps=self.warmup, evaluate_every=self.every
        )


class VolumeRepresentation:
    """A field (``forward(points) -> (density, head)``, ``density``, ``param_groups``) and a
    ``Sampler``, rendered by ``warpnerf.renderer``; the representations subclass it.

    Subclasses set ``self.config`` (with ``render``, ``lr``, ``lr_mlp``), ``self.field`` and
    ``self.sampler`` and may override ``regularisers`` and ``density_parameters``.
    """

    #: Whether the density has parameters of its own (the size hold can freeze the geometry).
    separable_density: ClassVar[bool] = False

    config: object
    field: nn.Module
    sampler: Sampler

    @property
    def head(self) -> Head:
        return self.field.head

    @property
    def render_config(self) -> RenderConfig:
        return self.config.render

    @property
    def aabb(self) -> tuple[float, ...]:
        return tuple(self.config.field.aabb)

    occupancy_is_geometry: ClassVar[bool] = True

    @property
    def occupied_fraction(self) -> float:
        return self.sampler.occupied_fraction

    def render_images(
        self, cameras, *, resolution=None, shading="albedo", light_dirs=None, background=None
    ) -> ImageRender:
        """Whole images of ``cameras`` (``renderer.render_images``)."""
        return render_images(
            self.field,
            self.sampler,
            cameras,
            resolution=resolution,
            shading=shading,
            light_dirs=light_dirs,
            background=background,
            config=self.render_config,
        )

    def render_rays(
        self,
        origins,
        directions,
        *,
        shading="albedo",
        light_dirs=None,
        image_index=None,
        background=None,
    ) -> RenderOutput:
        """Rays [R, 3] (``renderer.render_rays``; in chunks of rays without gradient)."""
        render = render_rays if torch.is_grad_enabled() else render_rays_chunked
        return render(
            self.field,
            self.sampler,
            origins,
            directions,
            shading=shading,
            light_dirs=light_dirs,
            image_index=image_index,
            background=background,
            config=self.render_config,
        )

    def render_pose(self, pose, *, shading="albedo", light_dirs=None, background=None):
        """Every pixel of a ``viewer_render.ViewPose``, row by row: its rays through
        ``render_rays`` (``light_dirs`` [1, 3]; ``background`` [C] or per pixel [H * W, C])."""
        from warpnerf.viewer_render import pose_rays

        origins, dirs = (t.reshape(-1, 3) for t in pose_rays(pose))
        return self.render_rays(
            origins,
            dirs,
            shading=shading,
            light_dirs=light_dirs,
            image_index=torch.zeros(origins.shape[0], dtype=torch.int32),
            background=background,
        )

    def render_pixels(
        self, cameras, image_index, pixels, *, shading="albedo", light_dirs=None, background=None
    ) -> RenderOutput:
        """Pixels [R] (row-major in a ``cameras.resolution`` image) of images ``image_index``
        [R] of ``cameras``: their rays through ``render_rays`` (``light_dirs`` [len(cameras),
        3]; ``background`` [C] or per pixel [R, C]); differentiable."""
        origins, dirs = generate_rays(cameras)
        b, p = len(cameras), cameras.resolution**2
        return self.render_rays(
            origins.reshape(b, p, 3)[image_index, pixels],
            dirs.reshape(b, p, 3)[image_index, pixels],
            shading=shading,
            light_dirs=light_dirs,
            image_index=image_index,
            background=background,
        )

    def render_geometry(self, pose, mode: str) -> torch.Tensor:
        """[H * W, 3] the viewer's ``normals`` or ``textureless`` image of a pose over white,
        whatever the head (``viewer_render.volume_geometry``: the renderer's normals)."""
        from warpnerf.viewer_render import volume_geometry

        return volume_geometry(self, pose, mode)

    def head_values(self, points: torch.Tensor) -> torch.Tensor:
        """[M, C] the head's values at points [M, 3] (mesh colours)."""
        return self.field(points)[1]

    def density(self, points: torch.Tensor) -> torch.Tensor:
        return self.field.density(points)

    def to(self, device: torch.device | str) -> VolumeRepresentation:
        """Move the field and the sampler to ``device`` (the optimizer is built after)."""
        self.field.to(device)
        self.sampler.to(device)
        return self

    def param_groups(self) -> list[dict]:
        """Adam groups: the field's (table or factors at ``lr``, the MLP at ``lr_mlp``), then a
        trainable sampler's (at ``lr``)."""
        cfg = self.config
        return self.field.param_groups(cfg.lr, cfg.lr_mlp) + self.sampler.param_groups(cfg.lr)

    def attach(self, optimizer: torch.optim.Optimizer) -> None:
        """Nothing: a volume's parameters never change shape (Gaussians keep the optimizer to
        edit it when they densify)."""

    def update(self, step: int, generator: torch.Generator) -> None:
        """The sampler's update after optimizer step ``step`` (grid EMA, proposal annealing)."""
        self.sampler.update(step, self.field.density, self.render_config.step_size, generator)

    @property
    def field_fraction(self) -> float:
        return self.sampler.field_fraction

    def log_fields(self) -> dict:
        """Nothing beyond the occupied fractions: a volume's size does not change."""
        return {}

    def regularisers(self) -> list:
        return []

    def density_parameters(self) -> list[nn.Parameter] | None:
        return None

    def num_parameters(self) -> int:
        """Trainable parameters of the field and of the sampler."""
        own = sum(p.numel() for p in self.sampler.parameters() if p.requires_grad)
        return self.field.num_parameters() + own

    def state_dict(self) -> dict:
        return {"field": self.field.state_dict(), "grid": self.sampler.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.field.load_state_dict(state["field"])
        self.sampler.load_state_dict(state["grid"])
