"""Direct NeRF reconstruction of a catalogue scene from its ground-truth renders (no prior).

``fit(config, out)`` trains the generation field, occupancy grid and renderer of DreamFusion
(``warpnerf.field``, ``warpnerf.occupancy_grid``, ``warpnerf.renderer``: the same modules, the
same defaults) on ground-truth images with a photometric loss. It checks the NeRF machinery
independently of any prior, and it is the upper bound every score-distillation result is
reported beside: what this field and sampler can reach when told the answer.

Data: ``views`` cameras drawn once from the benchmark's *training* distribution with the run's
generator (``sample_training_cameras``; never the evaluation poses), rendered once by
``render_scene`` (2x2 supersampled rgb and soft opacity, the benchmark's camera-relative light,
white background). One step: ``batch`` of those views drawn without replacement, then
``rays_per_step`` of their pixels without replacement (0: all of them), rendered with
Lambertian shading lit by each view's own benchmark light on white, and

    loss = mean |rgb - rgb_gt|^2 + lambda_opacity * mean (opacity - opacity_gt)^2

(the photometric term on white already carries the silhouette; the opacity term, off by
default, only sharpens it). Then one Adam step and an occupancy-grid update, as in generation.

``FitTrainer`` exposes what ``warpnerf.outputs`` reads of a generation trainer (``field``,
``grid``, ``background``, ``prior = None``, and a config with ``method == "dreamfusion"``,
``prompt``, ``field``, ``render``), so the benchmark's evaluation, the turntable and the mesh
are exactly those of a generated model. The run folder is that of ``warpnerf.run``:
``config.json``, ``metrics.jsonl``, ``checkpoint.pt`` (atomic), ``turntable.gif``, ``mesh.ply``,
``summary.json``.
"""

from __future__ import annotations

import json
import math
import statistics
import time
from dataclasses import dataclass
from dataclasses import field as dc_field
from pathlib import Path

import torch

from warpnerf import _checks, outputs, run
from warpnerf.cameras import generate_rays, sample_training_cameras
from warpnerf.catalogue import Scene, load_catalogue
from warpnerf.field import FieldConfig
from warpnerf.ops.sdf_scene import render_scene
from warpnerf.renderer import RenderConfig, render_rays
from warpnerf.trainer import (
    DEFAULT_BACKEND,
    atomic_save,
    atomic_write_text,
    build_field,
    build_grid,
    build_optimizer,
    load_checkpoint,
    resolve_backend,
    sub_configs_from_dict,
    sub_configs_to_dict,
)


def catalogue_scene(scene_id: str) -> Scene:
    """The catalogue scene ``scene_id``; ValueError listing the known ids otherwise."""
    if not isinstance(scene_id, str):
        raise TypeError(f"scene_id must be a string, got {type(scene_id).__name__}")
    catalogue = load_catalogue()
    if scene_id not in catalogue.ids:
        raise ValueError(
            f"scene_id must be a catalogue scene id, got {scene_id!r}; "
            f"known ids: {', '.join(catalogue.ids)}"
        )
    return catalogue.scene(scene_id)


@dataclass(frozen=True)
class FitConfig:
    """Everything that determines a direct fit (stored as ``config.json``)."""

    scene_id: str
    """The catalogue scene to reconstruct (``warpnerf catalogue`` shows them)."""
    steps: int = 600
    """Optimizer steps (measured on the frog: IoU 0.963 at 200 steps, 0.966 at 600 and 800;
    PSNR 32.3 dB at 200, 33.4 at 600, 33.8 at 800 and 1200)."""
    seed: int = 0
    """Seed of the run's generator (field initialisation, training cameras, batches)."""
    views: int = 100
    """Ground-truth training views, drawn once from the benchmark's training cameras."""
    batch: int = 8
    """Views drawn (without replacement) per step."""
    rays_per_step: int = 4096
    """Rays per step, drawn without replacement from the batch's pixels; 0 = every pixel.
    Measured on the frog (600 steps): 4096 rays from 8 views 31.9 dB, one whole 64x64 image
    per step 31.0 dB in the same time; 8192 rays for 300 steps (same time) 28.8 dB."""
    resolution: int = 64
    """Side of the ground-truth training images, pixels."""
    lr: float = 1e-2
    """Adam learning rate of the hash table."""
    lr_mlp: float = 1e-2
    """Adam learning rate of the MLP (10x generation's: measured on the frog at 600 steps,
    PSNR 33.4 dB against 31.9 with 1e-3, albedo error 0.057 against 0.093)."""
    lambda_opacity: float = 0.0
    """Weight of the squared error of the opacity against the ground-truth mask (0 = off;
    0.1 measured no gain on the frog: IoU 0.962 against 0.961, PSNR 32.2 against 31.9 dB)."""
    grid_resolution: int = 64
    """Occupancy-grid cells per axis."""
    grid_warmup: int = 256
    """Steps during which grid updates evaluate every cell."""
    grid_every: int = 16
    """Steps between occupancy-grid updates."""
    checkpoint_every: int = 100
    """Steps between checkpoints."""
    log_every: int = 10
    """Steps between lines of metrics.jsonl."""
    field: FieldConfig = dc_field(default_factory=FieldConfig)
    """The hash-grid field (backends ngp and nerfacto); its head must be ``albedo`` (the fit
    renders shaded RGB)."""
    render: RenderConfig = dc_field(default_factory=RenderConfig)
    """Sampling and shading of the renderer (the generation defaults)."""
    backend: str = DEFAULT_BACKEND
    """The representation, as generation's ``GenerateConfig.backend`` (the same default), so the
    upper bound is that of the field and sampler a generation run uses."""
    tensorf: object | None = None
    """``TensoRFConfig`` (filled with its defaults, albedo head, for the tensorf backend)."""
    proposal: object | None = None
    """``ProposalConfig`` (filled with its defaults for nerfacto)."""
    lambda_interlevel: float = 1.0
    """Weight of the proposal networks' interlevel loss (nerfacto), as in generation."""

    def __post_init__(self) -> None:
        catalogue_scene(self.scene_id)
        _checks.check_int("steps", self.steps, low=1)
        _checks.check_int("seed", self.seed, low=0)
        _checks.check_int("views", self.views, low=1, high=100_000)
        _checks.check_int("batch", self.batch, low=1, high=self.views)
        _checks.check_int("resolution", self.resolution, low=4, high=512)
        pixels = self.batch * self.resolution**2
        _checks.check_int("rays_per_step", self.rays_per_step, low=0, high=pixels)
        for name in ("lr", "lr_mlp"):
            _checks.check_float(name, getattr(self, name), positive=True)
        _checks.check_float("lambda_opacity", self.lambda_opacity, low=0.0)
        _checks.check_int("grid_resolution", self.grid_resolution, low=8, high=512)
        _checks.check_int("grid_warmup", self.grid_warmup, low=0)
        _checks.check_int("grid_every", self.grid_every, low=1)
        _checks.check_int("checkpoint_every", self.checkpoint_every, low=1)
        _checks.check_int("log_every", self.log_every, low=1)
        if not isinstance(self.field, FieldConfig):
            raise TypeError(f"field must be a FieldConfig, got {type(self.field).__name__}")
        if self.field.head != "albedo":
            raise ValueError(f"field.head must be 'albedo' for a fit, got {self.field.head!r}")
        if not isinstance(self.render, RenderConfig):
            raise TypeError(f"render must be a RenderConfig, got {type(self.render).__name__}")
        _checks.check_float("lambda_interlevel", self.lambda_interlevel, low=0.0)
        resolve_backend(self, "albedo")

    @property
    def method(self) -> str:
        """How ``warpnerf.outputs`` renders the field: ``dreamfusion`` (the albedo head)."""
        return "dreamfusion"

    @property
    def prompt(self) -> str:
        """The scene's catalogue prompt (``outputs.evaluate_trainer`` finds the scene by it)."""
        return catalogue_scene(self.scene_id).prompt

    def to_dict(self) -> dict:
        return sub_configs_to_dict(self)

    @classmethod
    def from_dict(cls, data: dict) -> FitConfig:
        data = dict(data)
        data.setdefault("backend", "ngp")  # fits from before backends were hash-grid fits
        data["field"] = FieldConfig.from_dict(data["field"])
        data["render"] = RenderConfig(**data["render"])
        return cls(**sub_configs_from_dict(data))


class FitTrainer:
    """The state of one fit and its step (module docstring).

    Building it draws the field's initialisation and then the training cameras from the run's
    generator and renders their ground truth (the only expensive part of construction).

    Attributes:
        config: the fit's configuration.
        scene: its catalogue scene.
        cameras: the ``views`` training cameras.
        target_rgb: [V, P, 3] ground-truth shaded colour on white, P = resolution^2 pixels.
        target_opacity: [V, P] ground-truth soft mask.
        field, grid, optimizer, generator, step: as in ``warpnerf.trainer.Trainer``.
        background: [3] white. prior: None (no prior in a fit).
    """

    def __init__(self, config: FitConfig) -> None:
        if not isinstance(config, FitConfig):
            raise TypeError(f"config must be a FitConfig, got {type(config).__name__}")
        self.config = cfg = config
        self.scene = catalogue_scene(cfg.scene_id)
        self.prior = None
        torch.manual_seed(cfg.seed)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.field = build_field(cfg, self.generator)
        self.cameras = sample_training_cameras(cfg.views, self.generator, resolution=cfg.resolution)
        rgb, opacity, _ = render_scene(self.scene, self.cameras, cfg.resolution)
        pixels = cfg.resolution**2
        self.target_rgb = rgb.reshape(cfg.views, pixels, 3)
        self.target_opacity = opacity.reshape(cfg.views, pixels)
        origins, directions = generate_rays(self.cameras)
        self.origins = origins.reshape(cfg.views, pixels, 3)
        self.directions = directions.reshape(cfg.views, pixels, 3)
        self.lights = self.cameras.light_directions.float()
        self.grid = build_grid(cfg, self.generator)
        self.optimizer = build_optimizer(self.field, cfg.lr, cfg.lr_mlp, self.grid)
        self.background = torch.ones(3)
        self.step = 0
        self.elapsed_s = 0.0  #: seconds in train_step (``run.train`` counts them)

    def sample_rays(self) -> tuple[torch.Tensor, ...]:
        """One step's rays from the run's generator.

        Returns:
            views [B] (indices of the training views), image_index [R] (each ray's view, as an
            index into ``views``), pixel [R] (its pixel in that view), R = ``rays_per_step``
            (or B * P for 0).
        """
        cfg, gen = self.config, self.generator
        views = torch.randperm(cfg.views, generator=gen)[: cfg.batch]
        pixels = cfg.resolution**2
        total = cfg.batch * pixels
        if cfg.rays_per_step:
            flat = torch.randperm(total, generator=gen)[: cfg.rays_per_step]
        else:
            flat = torch.arange(total)
        return views, flat // pixels, flat % pixels

    def train_step(self) -> dict:
        """One optimizer step; returns its log record."""
        cfg, step = self.config, self.step
        views, image_index, pixel = self.sample_rays()
        ray_views = views[image_index]
        out = render_rays(
            self.field,
            self.grid,
            self.origins[ray_views, pixel],
            self.directions[ray_views, pixel],
            shading="lambertian",
            light_dirs=self.lights[views],
            image_index=image_index,
            background=self.background,
            config=cfg.render,
        )
        loss_rgb = (out.color - self.target_rgb[ray_views, pixel]).square().mean()
        loss_opacity = (out.opacity - self.target_opacity[ray_views, pixel]).square().mean()
        loss = loss_rgb
        if cfg.lambda_opacity:
            loss = loss + cfg.lambda_opacity * loss_opacity
        if cfg.lambda_interlevel and out.interlevel is not None:
            loss = loss + cfg.lambda_interlevel * out.interlevel
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.grid.update(step, self.field.density, cfg.render.step_size, self.generator)
        self.step += 1
        mse = float(loss_rgb.detach())
        return {
            "step": self.step,
            "loss": float(loss.detach()),
            "loss_rgb": mse,
            "loss_opacity": float(loss_opacity.detach()),
            "psnr": -10.0 * math.log10(max(mse, 1e-10)),
            "opacity": float(out.opacity.detach().mean()),
            "samples": out.n_samples,
            "occupied": self.grid.occupied_fraction,
        }

    def state_dict(self) -> dict:
        return {
            "step": self.step,
            "field": self.field.state_dict(),
            "grid": self.grid.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, state: dict) -> None:
        self.step = int(state["step"])
        self.field.load_state_dict(state["field"])
        self.grid.load_state_dict(state["grid"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])

    def save(self, path: Path) -> None:
        """The state as a checkpoint at ``path`` (temp file + rename)."""
        atomic_save(self.state_dict(), Path(path))


def read_config(folder: Path) -> FitConfig:
    """The ``FitConfig`` of a fit's run folder (``run.RunError`` when malformed)."""
    path = Path(folder) / run.CONFIG
    if not path.exists():
        raise FileNotFoundError(f"{folder} is not a run folder: no {run.CONFIG}")
    try:
        return FitConfig.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise run.RunError(f"{path} is malformed: {err}") from None


def load_fit(folder: Path) -> FitTrainer:
    """The trainer of a fit's run folder with its checkpoint loaded (render, evaluate, export).

    Raises:
        FileNotFoundError: no such folder, no config.json or no checkpoint.pt.
        ValueError: a malformed config or an unreadable checkpoint (named).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"run folder {folder} does not exist")
    config = read_config(folder)
    if not (folder / run.CHECKPOINT).exists():
        raise FileNotFoundError(f"{folder} has no {run.CHECKPOINT} yet (the fit has not saved one)")
    state = load_checkpoint(folder / run.CHECKPOINT)
    trainer = FitTrainer(config)
    try:
        trainer.load_state_dict(state)
    except (KeyError, RuntimeError, TypeError) as err:
        path = folder / run.CHECKPOINT
        raise ValueError(f"checkpoint {path} does not fit its config: {err}") from None
    return trainer


def train(trainer: FitTrainer, out: Path, *, progress: bool = True) -> list[float]:
    """Run the trainer to its last step with ``run.train`` (metrics.jsonl, checkpoints every
    ``checkpoint_every`` steps and at the end). Returns the step times (seconds)."""
    return run.train(trainer, out, [], progress=progress, postfix=("psnr",))


def fit(config: FitConfig, out: Path, *, overwrite: bool = False, progress: bool = True) -> dict:
    """Fit the field to ``config.scene_id``'s ground truth in the run folder ``out``.

    A non-empty ``out`` is refused (``run.RunError``) unless ``overwrite``, before any work;
    with ``overwrite`` its old contents are removed only once the trainer has been built.

    Returns:
        The summary (also ``summary.json``): scene, prompt, steps, wall time of the training
        loop and of the ground-truth renders, median s/step, peak RSS, parameters, torch
        threads, and the benchmark's metrics of the fitted field (``outputs.evaluate_trainer``).
    """
    if not isinstance(config, FitConfig):
        raise TypeError(f"config must be a FitConfig, got {type(config).__name__}")
    out = Path(out)
    run._check_folder(out, resume=False, overwrite=overwrite)
    start = time.perf_counter()
    trainer = FitTrainer(config)
    setup = time.perf_counter() - start
    run._start_folder(out, trainer, resume=False, metrics=[])
    start = time.perf_counter()
    times = train(trainer, out, progress=progress)
    wall = time.perf_counter() - start
    summary = {
        "scene": config.scene_id,
        "prompt": config.prompt,
        "method": "fit",
        "steps": trainer.step,
        "wall_time_s": round(wall, 2),
        "setup_s": round(setup, 2),
        "s_per_step_median": statistics.median(times[5:] or times),
        "peak_rss_mb": round(run.peak_rss_mb(), 1),
        "parameters": trainer.field.num_parameters(),
        "torch_threads": torch.get_num_threads(),
    }
    outputs.write_artifacts(trainer, out, progress=progress)
    summary.update(outputs.evaluate_trainer(trainer))
    atomic_write_text(out / run.SUMMARY, json.dumps(summary, indent=2) + "\n")
    return summary
