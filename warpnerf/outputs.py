"""What a trained field shows: benchmark-lit renders, evaluation, turntable, mesh.

``render_views`` renders a trained field the way the ground truth is rendered: for the RGB
head, ``rgb`` is albedo x Lambertian shading with the benchmark's camera-relative light on
white (``shading="albedo"`` gives the albedo alone); for the latent head, ``rgb`` is the VAE
decoding of the latent render at the prior's latent size (for 64x64 views; other sizes are
rendered at side / latent_scale and decoded to their size) and ``opacity`` is rendered at the
full resolution. Rendering runs under ``torch.no_grad`` in chunks of cameras.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import torch

from warpnerf import export, methods
from warpnerf.cameras import Cameras, evaluation_cameras
from warpnerf.catalogue import load_catalogue
from warpnerf.evaluate import failure, ground_truth, score_views
from warpnerf.methods import white_latent
from warpnerf.renderer import render_images

#: Density above which a point is inside the exported mesh (opacity 1 - exp(-10 * 0.01) ~ 0.1
#: over a hundredth of the box: a clearly solid surface, below the blob's interior).
MESH_THRESHOLD = 10.0
MESH_RESOLUTION = 128


class Views(NamedTuple):
    rgb: torch.Tensor  #: [N, H, W, 3] in [0, 1] on white
    opacity: torch.Tensor  #: [N, H, W]
    albedo: torch.Tensor | None  #: [N, H, W, 3] (RGB head only)


@torch.no_grad()
def render_views(trainer, cameras: Cameras, shading: str = "lambertian", chunk: int = 8) -> Views:
    """Render ``cameras`` from a trainer's field (module docstring)."""
    rgbs, opacities, albedos = [], [], []
    field, grid, cfg = trainer.field, trainer.grid, trainer.config
    for start in range(0, len(cameras), chunk):
        cams = cameras[start : start + chunk]
        if cfg.method == "dreamfusion":
            out = render_images(
                field,
                grid,
                cams,
                shading=shading,
                background=trainer.background,
                config=cfg.render,
            )
            rgbs.append(out.image.clamp(0, 1))
            opacities.append(out.opacity)
            alb = render_images(field, grid, cams, background=torch.ones(3), config=cfg.render)
            albedos.append(alb.image.clamp(0, 1))
        else:
            prior = trainer.prior
            side = cams.resolution // prior.latent_scale
            latents, _ = methods.latent_nerf_latents(
                field,
                grid,
                cams,
                prior,
                background=white_latent(prior, side),
                render=cfg.render,
                opacity_gain=cfg.latent_opacity_gain,
                resolution=side,
                latent_background=trainer.latent_background_now(),
            )
            rgbs.append(prior.decode_latents(latents).float().clamp(0, 1))
            opacities.append(render_images(field, grid, cams, config=cfg.render).opacity)
    albedo = torch.cat(albedos) if albedos else None
    return Views(torch.cat(rgbs), torch.cat(opacities).clamp(0, 1), albedo)


def evaluate_trainer(trainer) -> dict:
    """The benchmark's metrics of the trainer's field, when its prompt names a catalogue scene
    ({"metrics": None} otherwise)."""
    scene = load_catalogue().by_prompt(trainer.config.prompt)
    if scene is None:
        return {"scene": None, "metrics": None}
    gt = ground_truth(scene)
    views = render_views(trainer, evaluation_cameras())
    metrics = score_views(scene, views.rgb, views.opacity, views.albedo, gt=gt)
    metrics["failed"] = failure(metrics)
    return {"scene": scene.id, "metrics": metrics}


def write_turntable(trainer, path: Path, frames: int = 36, resolution: int = 64) -> Path:
    cams = export.turntable_cameras(frames, resolution=resolution)
    return export.write_gif(path, render_views(trainer, cams).rgb, fps=12)


def write_mesh(
    trainer, path: Path, resolution: int = MESH_RESOLUTION, threshold: float = MESH_THRESHOLD
) -> Path:
    """Marching cubes on the density at ``threshold``; in a .ply, vertex colours from the albedo
    head (none for a latent head or an .obj)."""
    field = trainer.field
    density = export.density_grid(field.density, resolution, trainer.config.field.aabb)
    vertices, faces = export.extract_mesh(density, threshold, trainer.config.field.aabb)
    colors = None
    if len(vertices) and trainer.config.method == "dreamfusion" and Path(path).suffix == ".ply":
        with torch.no_grad():
            colors = field(vertices.float().contiguous())[1].clamp(0, 1)
    return export.write_mesh(path, vertices, faces, colors)


def write_artifacts(trainer, out: Path, progress: bool = False) -> None:
    """``turntable.gif`` and ``mesh.ply`` in the run folder."""
    write_turntable(trainer, Path(out) / "turntable.gif")
    write_mesh(trainer, Path(out) / "mesh.ply")
