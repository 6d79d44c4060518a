"""3D Gaussians, rasterised (``--backend gaussians``): ``warpnerf.gaussians.GaussianModel`` behind
the ``Representation`` protocol.

Rendering: ``warpnerf.ops.gaussians.rasterize`` splats the Gaussians into whole images of
cameras (``render_images``), of a viewer pose (``render_pose``, ``render_geometry``) or of a
fit's cameras, gathered at its pixels (``render_pixels``). There are no rays to march, so
``render_rays`` raises. Images are composited over zero and the background added as
``(1 - opacity) bg``, so a background may be one value or one per pixel. ``depth`` is the
distance along each pixel's ray (the rasteriser's camera depth times the ray's length per unit
depth), as the volume renderer's.

Shading (DreamFusion's Lambertian and textureless) is deferred: per pixel, the composited albedo
times ``ambient + (1 - ambient) max(0, n . l)`` (white albedo for textureless), the normal image
taken by ``normals``:

- ``depth``: the surface the rendered depth describes. Each pixel's camera-space point lies at
  depth ``D + (1 - A) z0`` (D the composited depth, A the opacity, z0 the camera depth of the
  world origin: the background is a plane through the scene's centre); the normal is the cross
  product of the central differences of those points across the image, turned to the camera.
- ``axes``: each Gaussian's shortest axis (the normal of the disc it flattens to), turned
  towards the view's camera and composited as three more channels (one rasterisation per view,
  as the turn depends on the camera).

Both normals face the camera by construction, so a render has no orientation penalty.

Training: every render with gradient keeps its projected means; ``update``, after the optimizer
step, records their view-space gradients and runs the model's adaptive density control, which
edits the optimizer that ``attach`` gave (parameters and Adam rows follow the Gaussians). While
the geometry is frozen (Latent-NeRF's size hold freezes ``density_parameters``) the Gaussians
neither densify, prune nor reset their opacities; their colours still train.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from dataclasses import field as dc_field
from typing import ClassVar, Literal

import torch
import torch.nn.functional as F
from torch import nn

from warpnerf import _checks
from warpnerf.cameras import Cameras
from warpnerf.field import AlbedoHead, Head, check_head
from warpnerf.gaussian_control import rotation_matrices
from warpnerf.gaussians import GaussianModel, GaussiansConfig
from warpnerf.ops.gaussian_density import gaussian_density
from warpnerf.ops.gaussians import GaussianRender, rasterize
from warpnerf.ops.shading import lambertian_shade, textureless_shade
from warpnerf.renderer import ImageRender, RenderOutput, check_shading

NORMALS = ("depth", "axes")
GEOMETRY = ("means", "log_scales", "quats", "opacity_logits")


@dataclass(frozen=True)
class GaussianSplatsConfig:
    """3D Gaussians rasterised by Warp kernels, with 3DGS's adaptive density control."""

    kind: ClassVar[str] = "gaussians"
    separable_density: ClassVar[bool] = True

    field: GaussiansConfig = dc_field(default_factory=GaussiansConfig)
    """The Gaussians: initialisation, learning rates, density control (their head is the
    method's: leave head and latent_channels at their defaults)."""
    normals: Literal["depth", "axes"] = "depth"
    """Normals of Lambertian and textureless shading: of the rendered depth (``depth``) or the
    Gaussians' shortest axes composited (``axes``)."""
    ambient: float = 0.35
    """Ambient fraction of Lambertian shading (the benchmark's 0.35)."""
    near: float = 0.01
    """Gaussians nearer to the camera than this (world units) are culled."""
    raster_threads: int = 2
    """Host threads of the rasteriser, 1 or 2 (bit-identical results)."""
    lr_mlp: float = 1e-3
    """Unused (the Gaussians have no MLP); here because every representation has one."""

    def __post_init__(self) -> None:
        if not isinstance(self.field, GaussiansConfig):
            raise TypeError(f"field must be a GaussiansConfig, got {type(self.field).__name__}")
        default = GaussiansConfig()
        if (self.field.head, self.field.latent_channels) != (
            default.head,
            default.latent_channels,
        ):
            raise ValueError(
                "field.head and field.latent_channels come from the method's head; leave them "
                f"at {default.head!r} and {default.latent_channels}"
            )
        if self.normals not in NORMALS:
            raise ValueError(f"normals must be one of {NORMALS}, got {self.normals!r}")
        _checks.check_float("ambient", self.ambient, low=0.0, high=1.0)
        _checks.check_float("near", self.near, positive=True)
        _checks.check_int("raster_threads", self.raster_threads, low=1, high=2)
        _checks.check_float("lr_mlp", self.lr_mlp, positive=True)

    def build(self, head: Head, generator: torch.Generator) -> Gaussians:
        return Gaussians(self, head, generator)


def pose_camera(pose) -> tuple[torch.Tensor, torch.Tensor]:
    """A ``viewer_render.ViewPose`` as the rasteriser's camera: viewmat [1, 4, 4] (OpenGL
    world-to-camera) and focal [1] in pixels (the rays of ``viewer_render.pose_rays``)."""
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = pose.rotation.double()
    c2w[:3, 3] = pose.position.double()
    _checks.check_float("fovy", pose.fovy, low=0.0, high=180.0)
    focal = 0.5 * pose.height / math.tan(math.radians(pose.fovy) / 2)
    return torch.linalg.inv(c2w)[None].float(), torch.tensor([focal], dtype=torch.float32)


def _pixel_offsets(focal: torch.Tensor, width: int, height: int, pad: int = 0):
    """Per view, the pixel centres' offsets from the image centre over the focal length:
    u [V, W + 2 pad] (right) and v [V, H + 2 pad] (up), padded by ``pad`` pixels each side."""
    cols = torch.arange(-pad, width + pad, dtype=torch.float32) + 0.5 - 0.5 * width
    rows = torch.arange(-pad, height + pad, dtype=torch.float32) + 0.5 - 0.5 * height
    return cols / focal[:, None], -rows / focal[:, None]


def ray_depth(depth: torch.Tensor, focal: torch.Tensor) -> torch.Tensor:
    """[V, H, W] camera depths (along the optical axis) as distances along each pixel's ray."""
    u, v = _pixel_offsets(focal, depth.shape[2], depth.shape[1])
    return depth * torch.sqrt(1.0 + u[:, None, :] ** 2 + v[:, :, None] ** 2)


def depth_normals(
    depth: torch.Tensor, opacity: torch.Tensor, viewmats: torch.Tensor, focal: torch.Tensor
) -> torch.Tensor:
    """[V, H, W, 3] world normals (unnormalised, facing the camera) of the surface the
    composited camera depth describes over a plane through the origin (module docstring).

    Args:
        depth: [V, H, W] composited camera depth sum w_i t_z,i. opacity: [V, H, W].
        viewmats: [V, 4, 4] OpenGL world-to-camera matrices. focal: [V] pixels.
    """
    views, height, width = depth.shape
    origin_depth = (-viewmats[:, 2, 3]).clamp_min(1e-3)  # the camera looks along -z
    z = depth + (1.0 - opacity) * origin_depth[:, None, None]
    z = F.pad(z[:, None], (1, 1, 1, 1), mode="replicate")[:, 0]
    u, v = _pixel_offsets(focal, width, height, pad=1)
    points = torch.stack([u[:, None, :] * z, v[:, :, None] * z, -z], -1)
    across = points[:, 1:-1, 2:] - points[:, 1:-1, :-2]
    down = points[:, 2:, 1:-1] - points[:, :-2, 1:-1]
    normals = torch.linalg.cross(down, across)
    away = (normals.detach() * points[:, 1:-1, 1:-1].detach()).sum(-1, keepdim=True) > 0
    normals = torch.where(away, -normals, normals)
    return torch.einsum("vji,vhwj->vhwi", viewmats[:, :3, :3], normals)


def oriented_axes(model: GaussianModel, camera: torch.Tensor) -> torch.Tensor:
    """[N, 3] each Gaussian's shortest axis (unit, differentiable w.r.t. its rotation), turned
    towards the camera centre ``camera`` [3]."""
    rot = rotation_matrices(model.quats)
    axis = model.log_scales.detach().argmin(dim=1)
    normals = rot[torch.arange(model.count), :, axis]
    toward = camera[None, :] - model.means.detach()
    away = (normals.detach() * toward).sum(-1, keepdim=True) < 0
    return torch.where(away, -normals, normals)


def shade(
    premultiplied: torch.Tensor,
    opacity: torch.Tensor,
    normals: torch.Tensor,
    shading: str,
    light_dirs: torch.Tensor,
    ambient: float,
) -> torch.Tensor:
    """[V, H, W, 3] deferred Lambertian or textureless shading of composited images.

    Args:
        premultiplied: [V, H, W, 3] albedo composited over zero. opacity: [V, H, W].
        normals: [V, H, W, 3] any length (normalised inside). shading: ``lambertian`` or
            ``textureless``. light_dirs: [V, 3] per view. ambient: in [0, 1].
    """
    views, height, width = opacity.shape
    index = torch.arange(views, dtype=torch.int32).repeat_interleave(height * width)
    flat = normals.reshape(-1, 3).contiguous()
    lights = light_dirs.float().contiguous()
    if shading == "lambertian":
        albedo = premultiplied.reshape(-1, 3).contiguous()
        rgb = lambertian_shade(albedo, flat, lights, index, ambient=ambient)
    else:
        rgb = textureless_shade(flat, lights, index, ambient=ambient) * opacity.reshape(-1, 1)
    return rgb.reshape(views, height, width, 3)


def _check_background(background, pixels: int, channels: int) -> torch.Tensor | None:
    """``background`` as [C] or [pixels, C] (None stays None); errors name it."""
    if background is None:
        return None
    _checks.check_tensor("background", background, dtypes=[torch.float32], finite=True)
    if tuple(background.shape) not in ((channels,), (pixels, channels)):
        raise ValueError(
            f"background must have shape [{channels}] or [{pixels}, {channels}], "
            f"got {list(background.shape)}"
        )
    return background


class Gaussians:
    """``GaussianModel`` as a representation (module docstring).

    Args:
        config: the representation's config. head: the method's head (``AlbedoHead``: sigmoid
            colours; ``LatentHead(C)``: C raw channels). generator: the initialisation's
            randomness.
    """

    separable_density: ClassVar[bool] = True
    aabb: ClassVar[tuple[float, ...]] = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    occupancy_is_geometry: ClassVar[bool] = False  # the early stop does not apply

    def __init__(self, config: GaussianSplatsConfig, head: Head, generator: torch.Generator):
        if not isinstance(config, GaussianSplatsConfig):
            raise TypeError(f"config must be a GaussianSplatsConfig, got {type(config).__name__}")
        self.config, self.head = config, check_head(head)
        if isinstance(head, AlbedoHead):
            field = dataclasses.replace(config.field, head="albedo")
        else:
            field = dataclasses.replace(config.field, head="latent", latent_channels=head.channels)
        self.model = GaussianModel(field, generator)
        self._optimizer: torch.optim.Optimizer | None = None
        self._pending: list[tuple[GaussianRender, int, int]] = []

    @property
    def count(self) -> int:
        """The current number of Gaussians."""
        return self.model.count

    @property
    def occupied_fraction(self) -> float:
        """The share of the budget (``max_gaussians``) the Gaussians hold."""
        return self.count / self.model.config.max_gaussians

    @property
    def field_fraction(self) -> float:
        """``occupied_fraction`` (no sampler remembers anything)."""
        return self.occupied_fraction

    # ------------------------------------------------------------------ rendering

    def _splat(self, viewmats, focal, width, height, extra=None) -> GaussianRender:
        """Rasterise the colours (and ``extra`` [N, E] channels after them) over zero; a render
        with gradient is kept for the densification's statistics."""
        m = self.model
        colors = m.colors if extra is None else torch.cat([m.colors, extra], 1)
        out = rasterize(
            m.means, m.log_scales, m.quats, m.opacities, colors, viewmats, focal, width, height,
            torch.zeros(colors.shape[1]), near=self.config.near,
            num_threads=self.config.raster_threads,
        )  # fmt: skip
        if out.means2d.requires_grad:
            out.means2d.retain_grad()
            # a render whose gradient arrived but was not recorded belongs to a skipped step
            self._pending = [p for p in self._pending if p[0].means2d.grad is None]
            self._pending.append((out, width, height))
        return out

    def _axes_images(self, viewmats, focal, width, height):
        """``_normal_images`` with composited shortest axes, one rasterisation per view."""
        cameras = torch.linalg.inv(viewmats)[:, :3, 3]
        parts = []
        for v in range(viewmats.shape[0]):
            axes = oriented_axes(self.model, cameras[v])
            parts.append(self._splat(viewmats[v : v + 1], focal[v : v + 1], width, height, axes))
        image, opacity, depth = (torch.cat([p[k] for p in parts]) for k in range(3))
        radii = torch.cat([p.radii for p in parts])
        return image[..., :-3], opacity, depth, image[..., -3:], int((radii > 0).sum())

    def _normal_images(self, viewmats, focal, width, height):
        """(colours [V, H, W, C] over zero, opacity, camera depth, normals [V, H, W, 3],
        Gaussian-view pairs on screen)."""
        if self.config.normals == "axes":
            return self._axes_images(viewmats, focal, width, height)
        out = self._splat(viewmats, focal, width, height)
        normals = depth_normals(out.depth, out.opacity, viewmats, focal)
        return out.image, out.opacity, out.depth, normals, int((out.radii > 0).sum())

    def _images(self, viewmats, focal, width, height, shading, light_dirs):
        """(image over zero [V, H, W, C], opacity [V, H, W], ray depth [V, H, W], Gaussian-view
        pairs on screen)."""
        check_shading(shading)
        if shading == "albedo":
            out = self._splat(viewmats, focal, width, height)
            image, opacity, depth = out.image, out.opacity, out.depth
            on_screen = int((out.radii > 0).sum())
        else:
            if not self.head.shadable:
                raise ValueError(f"shading {shading!r} needs the albedo head, not a latent head")
            if light_dirs is None:
                raise ValueError(f"shading {shading!r} needs light_dirs")
            views = viewmats.shape[0]
            _checks.check_tensor("light_dirs", light_dirs, shape=[views, 3], finite=True)
            parts = self._normal_images(viewmats, focal, width, height)
            albedo, opacity, depth, normals, on_screen = parts
            image = shade(albedo, opacity, normals, shading, light_dirs, self.config.ambient)
        return image, opacity, ray_depth(depth, focal), on_screen

    def render_images(
        self,
        cameras: Cameras,
        *,
        resolution: int | None = None,
        shading: str = "albedo",
        light_dirs: torch.Tensor | None = None,
        background: torch.Tensor | None = None,
    ) -> ImageRender:
        """Whole images of ``cameras`` at ``resolution`` (default theirs).

        Args:
            cameras: N cameras. resolution: image side. shading: ``renderer.SHADINGS`` (shaded
                renders need the albedo head). light_dirs: [N, 3] (default: the benchmark's
                camera-relative light). background: [C] or per pixel [N * H * W, C] in image
                order; None: zeros.

        Returns:
            ImageRender(image [N, H, W, C], opacity, depth [N, H, W], Gaussians on screen
            summed over the views, orientation None).
        """
        res = cameras.resolution if resolution is None else resolution
        _checks.check_int("resolution", res, low=1)
        viewmats = torch.linalg.inv(cameras.camera_to_world().double()).float()
        focal = cameras.focal(res).float()
        if shading != "albedo" and light_dirs is None:
            light_dirs = cameras.light_directions.float()
        parts = self._images(viewmats, focal, res, res, shading, light_dirs)
        image, opacity, depth, on_screen = parts
        n, c = len(cameras), image.shape[-1]
        bg = _check_background(background, n * res * res, c)
        if bg is not None:
            bg = bg if bg.dim() == 1 else bg.view(n, res, res, c)
            image = image + (1.0 - opacity)[..., None] * bg
        return ImageRender(image, opacity, depth, on_screen, None, None)

    def render_pose(self, pose, *, shading="albedo", light_dirs=None, background=None):
        """Every pixel of a ``viewer_render.ViewPose``, row by row, as a ``RenderOutput`` of
        H * W rays (``light_dirs`` [1, 3]; ``background`` [C] or per pixel [H * W, C])."""
        viewmats, focal = pose_camera(pose)
        parts = self._images(viewmats, focal, pose.width, pose.height, shading, light_dirs)
        image, opacity, depth, on_screen = parts
        color, opacity = image.reshape(-1, image.shape[-1]), opacity.reshape(-1)
        bg = _check_background(background, color.shape[0], color.shape[1])
        if bg is not None:
            color = color + (1.0 - opacity)[:, None] * bg
        return RenderOutput(color, opacity, depth.reshape(-1), on_screen, None, None)

    def render_pixels(
        self, cameras, image_index, pixels, *, shading="albedo", light_dirs=None, background=None
    ) -> RenderOutput:
        """Pixels [R] (row-major in a ``cameras.resolution`` image) of images ``image_index``
        [R] of ``cameras``: their whole images, gathered (``light_dirs`` [len(cameras), 3];
        ``background`` [C] or per pixel [R, C]); differentiable."""
        out = self.render_images(cameras, shading=shading, light_dirs=light_dirs)
        b, c = len(cameras), out.image.shape[-1]
        color = out.image.reshape(b, -1, c)[image_index, pixels]
        opacity = out.opacity.reshape(b, -1)[image_index, pixels]
        depth = out.depth.reshape(b, -1)[image_index, pixels]
        bg = _check_background(background, color.shape[0], c)
        if bg is not None:
            color = color + (1.0 - opacity)[:, None] * bg
        return RenderOutput(color, opacity, depth, out.n_samples, None, None)

    def render_rays(self, origins, directions, **kwargs) -> RenderOutput:
        """Not available: Gaussians are rasterised from cameras, not marched along rays."""
        raise NotImplementedError(
            "Gaussians are rasterised from cameras: use render_images, render_pose or "
            "render_pixels instead of render_rays"
        )

    @torch.no_grad()
    def render_geometry(self, pose, mode: str) -> torch.Tensor:
        """[H * W, 3] the viewer's ``normals`` ((n + 1) / 2) or ``textureless`` image of a pose
        over white, whatever the head (the ``normals`` of the config)."""
        from warpnerf.viewer_render import pose_light

        if mode not in ("normals", "textureless"):
            raise ValueError(f"mode must be 'normals' or 'textureless', got {mode!r}")
        viewmats, focal = pose_camera(pose)
        parts = self._normal_images(viewmats, focal, pose.width, pose.height)
        opacity, normals = parts[1], parts[3]
        alpha, normals = opacity.reshape(-1, 1), normals.reshape(-1, 3)
        if mode == "normals":
            value = 0.5 + 0.5 * F.normalize(normals, dim=-1)
        else:
            index = torch.zeros(normals.shape[0], dtype=torch.int32)
            light, ambient = pose_light(pose), self.config.ambient
            value = textureless_shade(normals.contiguous(), light, index, ambient=ambient)
        return alpha * value + (1.0 - alpha)

    # ------------------------------------------------------------------ the scene

    @torch.no_grad()
    def head_values(self, points: torch.Tensor) -> torch.Tensor:
        """[M, C] the colours at points [M, 3]: the Gaussians' own, weighted by o_i G_i(x)
        (zero where no Gaussian reaches)."""
        m = self.model
        args = (points, m.means, m.log_scales, m.quats)
        weight = gaussian_density(*args, m.opacities)
        colors = m.colors
        values = [gaussian_density(*args, (m.opacities * colors[:, c]).contiguous())
                  for c in range(colors.shape[1])]  # fmt: skip
        return torch.stack(values, 1) / weight.clamp_min(1e-12)[:, None]

    def density(self, points: torch.Tensor) -> torch.Tensor:
        """[M] the model's ``density_scale * sum_i o_i G_i(x)`` (no gradient)."""
        return self.model.density(points)

    def param_groups(self) -> list[dict]:
        """One named Adam group per parameter tensor, at the field's learning rates."""
        return self.model.param_groups()

    def density_parameters(self) -> list[nn.Parameter]:
        """The geometry: centres, scales, rotations and opacities (not the colours)."""
        return [getattr(self.model, name) for name in GEOMETRY]

    def geometry_frozen(self) -> bool:
        """Whether no geometry parameter trains (the size hold froze them)."""
        return not any(p.requires_grad for p in self.density_parameters())

    def regularisers(self) -> list:
        return []

    def num_parameters(self) -> int:
        """Trainable scalars now (the count changes over a run)."""
        return self.model.num_parameters()

    def log_fields(self) -> dict:
        """``{"gaussians": count}`` for each metrics line and the summary."""
        return {"gaussians": self.count}

    # ------------------------------------------------------------------ training

    def attach(self, optimizer: torch.optim.Optimizer) -> None:
        """Keep the run's optimizer (built over ``param_groups()``): densification edits it."""
        self._optimizer = optimizer

    def update(self, step: int, generator: torch.Generator) -> None:
        """After optimizer step ``step``: record the kept renders' view-space gradients, then
        the model's adaptive density control (nothing while the geometry is frozen).

        Raises:
            RuntimeError: a densification is due and no optimizer was attached.
        """
        pending, self._pending = self._pending, []
        if self.geometry_frozen():
            return
        for render, width, height in pending:
            grad = render.means2d.grad
            if grad is not None and grad.shape[1] == self.count and bool(grad.isfinite().all()):
                self.model.record_render(render, width, height)
        if self._optimizer is None and self._adapts_at(step):
            raise RuntimeError("Gaussians densify the optimizer: call attach(optimizer) first")
        self.model.adapt_density(step, self._optimizer, generator)

    def _adapts_at(self, step: int) -> bool:
        cfg = self.model.config
        return cfg.densify_from <= step < cfg.densify_until and step > 0

    def state_dict(self) -> dict:
        """The model (any count); ``grid`` is empty (no sampler) and keeps the checkpoint's
        layout."""
        return {"field": self.model.state_dict(), "grid": {}}

    def load_state_dict(self, state: dict) -> None:
        """Load a saved model of any count. Parameters it replaces (a new count) keep whether
        they train, and the attached optimizer holds the new ones with no state for them: load
        the optimizer's state_dict after this one, as ``Generation`` does."""
        before = {name: getattr(self.model, name) for name in self._parameter_names()}
        self.model.load_state_dict(state["field"])
        self._pending = []
        for name, old in before.items():
            new = getattr(self.model, name)
            if new is old:
                continue
            new.requires_grad_(old.requires_grad)
            if self._optimizer is not None:
                for group in self._optimizer.param_groups:
                    group["params"] = [new if p is old else p for p in group["params"]]
                self._optimizer.state.pop(old, None)

    def _parameter_names(self) -> list[str]:
        return [name for name, _ in self.model.named_parameters()]
