"""What the viewer renders: a browser's camera as a pose and rays, and each render mode.

A ``ViewPose`` is a pinhole camera anywhere (rotation with columns right, up, back as
``Cameras.rotations``, position, vertical fov, width x height); ``pose_rays`` gives its rays by
the conventions of ``cameras.generate_rays`` (a square pose of an orbit camera has exactly that
camera's rays). ``render_view`` renders a trainer's field from it under ``torch.no_grad`` in
one of ``view_modes``: shaded (albedo x Lambertian with the benchmark's camera-relative light,
``pose_light``), albedo, textureless, normals ((n + 1) / 2 of the density's forward-difference
normals, composited), depth (expected depth, bright near, across the scene box), opacity; for
Latent-NeRF the VAE-decoded RGB (rendered at 1/latent_scale of the side, over the latent of
white) and each raw latent channel (min-max scaled) instead of shaded and albedo. Textureless
and normals take the renderer's normals (same samples, step and weight cut) for either head.
Nothing here draws from a generator or writes to the field or grid.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
import torch

from warpnerf import _checks
from warpnerf.cameras import Cameras, light_directions, sample_training_cameras
from warpnerf.methods import encoded_background, gain_opacity
from warpnerf.normals import forward_difference_normals
from warpnerf.ops.compositing import composite
from warpnerf.renderer import render_rays

RGB_MODES = ("shaded", "albedo", "textureless", "normals", "depth", "opacity")
GEOMETRY_MODES = ("textureless", "normals", "depth", "opacity")


def view_modes(trainer) -> tuple[str, ...]:
    """The render modes of a run: ``RGB_MODES``, or for Latent-NeRF ``decoded``, ``latent 0``
    ... ``latent C-1`` and the geometry modes."""
    if trainer.config.method == "dreamfusion":
        return RGB_MODES
    channels = trainer.prior.latent_channels
    return ("decoded", *(f"latent {c}" for c in range(channels)), *GEOMETRY_MODES)


# ------------------------------------------------------------------------ poses and rays


class ViewPose(NamedTuple):
    """A pinhole view: ``rotation`` [3, 3] float64 camera-to-world with columns (right, up,
    back) as ``Cameras.rotations``, ``position`` [3] float64, vertical ``fovy`` in degrees, and
    the image size in pixels."""

    rotation: torch.Tensor
    position: torch.Tensor
    fovy: float
    width: int
    height: int

    @classmethod
    def from_camera(cls, cameras: Cameras, width: int, height: int) -> ViewPose:
        """The pose of the first of ``cameras`` at width x height."""
        return cls(
            cameras.rotations[0].double(),
            cameras.positions[0].double(),
            float(cameras.fovy[0]),
            width,
            height,
        )

    @classmethod
    def from_viser(cls, wxyz, position, fov: float, width: int, height: int) -> ViewPose:
        """From a viser camera (OpenCV frame: x right, y down, z forward; fov in radians)."""
        from viser import transforms

        r = torch.from_numpy(transforms.SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix())
        rotation = torch.stack([r[:, 0], -r[:, 1], -r[:, 2]], 1)
        pos = torch.as_tensor(np.asarray(position, dtype=np.float64))
        return cls(rotation, pos, math.degrees(fov), max(int(width), 1), max(int(height), 1))

    def resized(self, side: int) -> ViewPose:
        """The same view with its long side ``side`` pixels (aspect kept)."""
        scale = side / max(self.width, self.height)
        w, h = max(1, round(self.width * scale)), max(1, round(self.height * scale))
        return self._replace(width=w, height=h)

    def opencv_wxyz(self) -> np.ndarray:
        """The rotation as a viser (OpenCV frame) quaternion."""
        from viser import transforms

        r = self.rotation.numpy()
        return transforms.SO3.from_matrix(np.stack([r[:, 0], -r[:, 1], -r[:, 2]], 1)).wxyz


def pose_rays(pose: ViewPose) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays [H, W, 3] (float32, unit directions) of every pixel of ``pose``, by the conventions
    of ``cameras.generate_rays`` (pixel centres, focal from the vertical fov; a square pose gives
    exactly its rays)."""
    w = _checks.check_int("width", pose.width, low=1)
    h = _checks.check_int("height", pose.height, low=1)
    _checks.check_float("fovy", pose.fovy, low=0.0, high=180.0)
    tan_half = math.tan(math.radians(pose.fovy) / 2)
    cols = (torch.arange(w, dtype=torch.float64) + 0.5) * (2.0 / h) - w / h
    rows = (torch.arange(h, dtype=torch.float64) + 0.5) * (2.0 / h) - 1.0
    x, y = torch.broadcast_tensors(cols[None, :] * tan_half, -rows[:, None] * tan_half)
    local = torch.stack([x, y, -torch.ones_like(x)], -1)
    dirs = torch.einsum("ij,hwj->hwi", pose.rotation.double(), local)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = pose.position.double().expand_as(dirs)
    return origins.float().contiguous(), dirs.float().contiguous()


def pose_light(pose: ViewPose) -> torch.Tensor:
    """[1, 3] the benchmark's camera-relative light for a camera at ``pose.position``."""
    x, y, z = (float(v) for v in pose.position)
    az = math.degrees(math.atan2(y, x))
    el = math.degrees(math.asin(max(-1.0, min(1.0, z / max(math.hypot(x, y, z), 1e-12)))))
    return light_directions(torch.tensor([az]), torch.tensor([el])).float()


# ---------------------------------------------------------------------------- rendering


@functools.lru_cache(maxsize=8)
def _white_latent(prior, h: int, w: int) -> torch.Tensor:
    """[h * w, C] the prior's latent of a white image of (h, w) latent pixels."""
    s = prior.latent_scale
    white = torch.ones(1, h * s, w * s, 3, device=prior.device)
    return prior.encode_image(white)[0].permute(1, 2, 0).reshape(h * w, -1).float()


def _normals(field, grid, origins, dirs, cfg):
    """Packed samples, densities and normals as ``render_rays`` computes them (samples with a
    compositing weight below ``normal_min_weight`` get a zero normal)."""
    samples = grid.march(origins, dirs, cfg.step_size, max_samples=cfg.max_samples)
    rays = samples.ray_indices.long()
    points = origins[rays] + dirs[rays] * (0.5 * (samples.t_starts + samples.t_ends))[:, None]
    density = field.density(points)
    normals = torch.zeros_like(points)
    if points.shape[0]:
        packed = (samples.t_starts, samples.t_ends, samples.ray_indices, samples.packed_info)
        ones = torch.ones(points.shape[0], 1)
        weights = composite(density, ones, *packed, stop_eps=cfg.stop_eps).weights
        keep = torch.nonzero(weights >= cfg.normal_min_weight).squeeze(1)
        if keep.numel():
            picked = forward_difference_normals(
                field.density, points[keep], density[keep], step=cfg.normal_step
            )
            normals = normals.index_copy(0, keep, picked)
    return samples, density, normals


def _geometry_image(trainer, origins, dirs, pose, mode) -> torch.Tensor:
    cfg = trainer.config.render
    samples, density, normals = _normals(trainer.field, trainer.grid, origins, dirs, cfg)
    if mode == "normals":
        features = 0.5 + 0.5 * normals
    else:
        from warpnerf.ops.shading import textureless_shade

        index = torch.zeros(normals.shape[0], dtype=torch.int32)
        features = textureless_shade(normals, pose_light(pose), index, ambient=cfg.ambient)
    packed = (samples.t_starts, samples.t_ends, samples.ray_indices, samples.packed_info)
    return composite(density, features, *packed, torch.ones(3), stop_eps=cfg.stop_eps).color


@torch.no_grad()
def render_view(trainer, pose: ViewPose, mode: str) -> np.ndarray:
    """Render ``pose`` from a trainer's field in ``mode`` (one of ``view_modes(trainer)``).

    Returns:
        [H, W, 3] float32 in [0, 1] (for ``decoded``, H and W rounded down to the prior's
        latent scale).
    """
    modes = view_modes(trainer)
    if mode not in modes:
        raise ValueError(f"mode must be one of {modes}, got {mode!r}")
    field, grid, cfg = trainer.field, trainer.grid, trainer.config.render
    h, w = pose.height, pose.width
    if mode == "decoded":
        prior = trainer.prior
        s = prior.latent_scale
        pose = pose._replace(width=max(1, w // s), height=max(1, h // s))
        h, w = pose.height, pose.width
    origins, dirs = (t.reshape(-1, 3) for t in pose_rays(pose))
    if mode in ("normals", "textureless"):
        image = _geometry_image(trainer, origins, dirs, pose, mode)
    elif mode in ("shaded", "albedo"):
        shading = "lambertian" if mode == "shaded" else "albedo"
        index = torch.zeros(origins.shape[0], dtype=torch.int32)
        image = render_rays(
            field,
            grid,
            origins,
            dirs,
            shading=shading,
            light_dirs=pose_light(pose),
            image_index=index,
            background=torch.ones(3),
            config=cfg,
        ).color
    elif mode == "decoded":
        bg = _white_latent(trainer.prior, h, w)
        out = render_rays(field, grid, origins, dirs, background=bg, config=cfg)
        gain = trainer.config.latent_opacity_gain
        color = gain_opacity(out.color, out.opacity, bg, gain).reshape(1, h, w, -1)
        if trainer.latent_background_now() == "encoded":
            opacity = out.opacity.reshape(1, h, w)
            color = encoded_background(trainer.prior, color, opacity, bg.reshape(1, h, w, -1), gain)
        latents = color.permute(0, 3, 1, 2)
        return trainer.prior.decode_latents(latents)[0].float().clamp(0, 1).numpy()
    else:
        bg = None
        if mode.startswith("latent"):  # over the mean latent of white
            bg = trainer.background.reshape(-1, trainer.background.shape[-1]).mean(0)
        out = render_rays(field, grid, origins, dirs, background=bg, config=cfg)
        if mode == "opacity":
            value = out.opacity
        elif mode == "depth":  # near (bright) to far across the box around the look
            reach = float(torch.tensor(trainer.config.field.aabb).abs().max()) * math.sqrt(3.0)
            dist = float(pose.position.norm())
            near, far = max(dist - reach, 0.0), dist + reach
            depth = out.depth / out.opacity.clamp_min(1e-6)
            value = ((far - depth) / (far - near)).clamp(0, 1) * out.opacity
        else:
            channel = out.color[:, int(mode.split()[1])]
            value = (channel - channel.min()) / (channel.max() - channel.min()).clamp_min(1e-6)
        image = value[:, None].expand(-1, 3)
    return image.reshape(h, w, 3).clamp(0, 1).numpy()


def predict_step_cameras(trainer) -> Cameras | None:
    """The cameras the trainer's next step will draw (from a copy of its generator: the step
    draws them first), without touching the run's generator; None for a trainer without a
    camera box (``warpnerf fit``)."""
    cfg = trainer.config
    if not hasattr(cfg, "cameras") or not hasattr(cfg, "batch"):
        return None
    copy = torch.Generator().set_state(trainer.generator.get_state())
    return sample_training_cameras(cfg.batch, copy, ranges=cfg.cameras, resolution=cfg.resolution)
