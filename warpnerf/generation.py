"""Text to 3D: a generation run's config, its state, and ``generate`` into a run folder.

``GenerateConfig`` nests one dataclass per part: the method (``warpnerf.methods``), the
representation (``warpnerf.representations``), the run (steps, seed, cameras, checkpoints), the
max-t schedule, the regularisers and the prior. ``GenerateConfig.defaults`` is how a run is
configured: each part's own defaults, then the method's tuning for the representation
(``Method.tune``), then the caller's overrides (dotted field paths, as the CLI's flags give).

``Generation`` is one run's state (prior, method, representation, optimizer, generator, step,
schedule, step hooks) and the ``loop.Task`` that ``loop.Loop`` trains; ``generate`` runs it
in a locked ``RunFolder`` (new, ``resume`` or ``overwrite``) and writes the outputs and summary.
All randomness comes from the one generator in the checkpoint and every kernel is
deterministic, so a resumed run continues exactly as the uninterrupted run would.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import torch

from warpnerf import (
    _checks,
    configs,
    distillation,
    loop,
    methods,
    representations,
    schema_v1,
    sds,
    summary,
)
from warpnerf.cameras import TRAINING_RANGES, CameraRanges, sample_training_cameras
from warpnerf.distillation import DistillationOptions, SDSOptions
from warpnerf.early_stop import EarlyStop, StopConfig
from warpnerf.loop import Loop, new_guard
from warpnerf.methods import DreamFusionConfig, MethodConfig
from warpnerf.regularisers import RegularisersConfig
from warpnerf.representations import RepresentationConfig, TensoRFConfig
from warpnerf.runfolder import CONFIG, SUMMARY, RunFolder, RunFolderError
from warpnerf.step import Guide, StepResult, sds_step


@dataclass(frozen=True)
class RunConfig:
    """The run's length, randomness, cameras and bookkeeping."""

    steps: int = 1200
    """Optimizer steps."""
    seed: int = 0
    """Seed of the run's generator and of the representation's initialisation."""
    batch: int = 2
    """Cameras per step."""
    cameras: CameraRanges = TRAINING_RANGES
    """The box the step's cameras are drawn from (default: the benchmark's training box)."""
    lr_decay: float = 1.0
    """Factor every learning rate reaches at the end, exponentially in the step (1: constant)."""
    checkpoint_every: int = 100
    """Steps between checkpoints."""
    log_every: int = 10
    """Steps between lines of metrics.jsonl."""
    checkpoint_seconds: float = 60.0
    """Wall-time seconds between checkpoints at most (a kill loses less than this)."""
    max_skipped: int = 5
    """Non-finite steps in a row (not applied) before a rollback to the last checkpoint."""
    max_rollbacks: int = 3
    """Rollbacks (each halving the learning rates) before the run stops as diverged."""
    turntable: bool = True
    """Write turntable.gif at the end."""
    mesh: bool = True
    """Write mesh.ply (marching cubes on the density) at the end."""
    evaluate: bool = True
    """Score the result against the ground truth at the end (catalogue prompts)."""
    early_stop: bool = True
    """Stop once the geometry has stopped changing (``warpnerf.early_stop``; not on Gaussians);
    steps is the bound."""
    stop: StopConfig = field(default_factory=StopConfig)
    """When a run counts as done."""

    def __post_init__(self) -> None:
        _checks.check_int("steps", self.steps, low=1)
        _checks.check_int("seed", self.seed, low=0)
        _checks.check_int("batch", self.batch, low=1, high=64)
        if not isinstance(self.cameras, CameraRanges):
            raise TypeError(f"cameras must be a CameraRanges, got {type(self.cameras).__name__}")
        _checks.check_float("lr_decay", self.lr_decay, positive=True, high=1.0)
        _checks.check_int("checkpoint_every", self.checkpoint_every, low=1)
        _checks.check_int("log_every", self.log_every, low=1)
        _checks.check_float("checkpoint_seconds", self.checkpoint_seconds, positive=True)
        _checks.check_int("max_skipped", self.max_skipped, low=1)
        _checks.check_int("max_rollbacks", self.max_rollbacks, low=0)


def _from_schema_2(data: dict) -> dict:
    """A schema-2 (or migrated schema-1) dict as schema 3's: the early stop was off unless the
    file says otherwise, and the size of the renders it compared (``side``) is gone."""
    run = dict(data.get("run", {}))
    run.setdefault("early_stop", False)
    if "stop" in run:
        run["stop"] = {k: v for k, v in run["stop"].items() if k != "side"}
    return {**data, "run": run}


@dataclass(frozen=True)
class ScheduleConfig:
    """Which noise levels SDS samples (``warpnerf.sds``)."""

    t_min: float = 0.02
    """Lowest t as a fraction of the prior's timesteps."""
    t_schedule: str = "constant"
    """Max-t schedule: constant, constant:V, linear:END, linear:START:END, adaptive, ..."""
    weighting: str = "sds"
    """w(t): sds (1 - abar), uniform or fantasia3d."""

    def __post_init__(self) -> None:
        sds.timestep_bounds(self.t_min, 0.98 if self.t_min <= 0.98 else 1.0, 1000)
        sds.parse_t_schedule(self.t_schedule)
        if self.weighting not in sds.WEIGHTINGS:
            raise ValueError(
                f"weighting must be one of {tuple(sds.WEIGHTINGS)}, got {self.weighting!r}"
            )


@dataclass(frozen=True)
class PriorConfig:
    """The diffusion prior."""

    path: str | None = None
    """A diffusers prior folder (e.g. a local Stable Diffusion); None: the embedded prior."""


@dataclass(frozen=True)
class GenerateConfig:
    """Everything that determines a generation run (its ``config.json``).

    Build it with ``GenerateConfig.defaults``: the dataclass defaults are each part's own, and
    ``defaults`` adds the method's tuning for the representation.
    """

    kind: ClassVar[str] = "generate"

    prompt: str
    """The text prompt (without a view word; one is appended per camera)."""
    method: MethodConfig = field(default_factory=DreamFusionConfig)
    """The score-distillation method and its options."""
    representation: RepresentationConfig = field(default_factory=TensoRFConfig)
    """The NeRF representation and its options."""
    run: RunConfig = field(default_factory=RunConfig)
    """Steps, seed, cameras and bookkeeping."""
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    """The noise levels SDS samples."""
    regularisers: RegularisersConfig = field(default_factory=RegularisersConfig)
    """Losses beside SDS."""
    prior: PriorConfig = field(default_factory=PriorConfig)
    """The diffusion prior."""
    distillation: DistillationOptions = field(default_factory=SDSOptions)
    """The score-distillation variant (sds, vsd, csd, nfsd, ism) and its options."""

    def __post_init__(self) -> None:
        if not isinstance(self.prompt, str) or not self.prompt.strip():
            raise ValueError(
                f"prompt must be a non-empty string, got {_checks.cut(repr(self.prompt))}"
            )
        parts = (
            ("method", tuple(methods.CONFIGS.values())),
            ("representation", tuple(representations.CONFIGS.values())),
            ("run", (RunConfig,)),
            ("schedule", (ScheduleConfig,)),
            ("regularisers", (RegularisersConfig,)),
            ("prior", (PriorConfig,)),
            ("distillation", tuple(distillation.CONFIGS.values())),
        )
        for name, allowed in parts:
            if not isinstance(getattr(self, name), allowed):
                kinds = " or ".join(c.__name__ for c in allowed)
                raise TypeError(f"{name} must be a {kinds}, got {getattr(self, name)!r}")
        self.method.check(self.representation)

    @classmethod
    def defaults(
        cls,
        prompt: str,
        method: str = methods.DEFAULT,
        representation: str = representations.DEFAULT,
        overrides: dict[tuple[str, ...], object] | None = None,
    ) -> GenerateConfig:
        """The config of a run of ``method`` on ``representation`` (module docstring).

        Args:
            prompt: the prompt. method, representation: kinds (``methods.CONFIGS``,
                ``representations.CONFIGS``). overrides: {field path: value}.
        """
        method_cls = configs.choose_kind(tuple(methods.CONFIGS.values()), method, "method")
        rep_cls = configs.choose_kind(
            tuple(representations.CONFIGS.values()), representation, "representation"
        )
        config = cls(prompt, method=method_cls(), representation=rep_cls())
        return configs.replace_paths(method_cls.tune(config), overrides or {})

    @property
    def steps(self) -> int:
        return self.run.steps

    def to_dict(self) -> dict:
        return {"schema": configs.SCHEMA_VERSION, **configs.to_dict(self)}

    @classmethod
    def from_dict(cls, data: dict) -> GenerateConfig:
        """From ``to_dict``'s dict, or a config.json written before the schema (``migrate``)."""
        data = dict(data)
        schema = data.pop("schema", 1)
        if schema < 2:
            data = schema_v1.generation(data)
        if schema < 3:
            data = _from_schema_2(data)
        data.pop("kind", None)
        for part, registry in (
            ("method", methods.CONFIGS),
            ("representation", representations.CONFIGS),
            ("distillation", distillation.CONFIGS),
        ):
            if part in data:
                data[part] = configs.from_registry(registry, data[part], part)
        return configs.from_dict(cls, data)


def build_optimizer(representation) -> torch.optim.Adam:
    """Adam (eps 1e-15 as Instant-NGP) over the representation's groups, attached to it
    (``Representation.attach``: Gaussians edit it when they densify)."""
    optimizer = torch.optim.Adam(representation.param_groups(), betas=(0.9, 0.99), eps=1e-15)
    representation.attach(optimizer)
    return optimizer


class Generation:
    """One generation run's state and step (module docstring).

    Args:
        config: the run's config. prior: its loaded prior (the prompt is checked against it
            here, before any work). folder: where checkpoints go (None: nowhere).
    """

    def __init__(self, config: GenerateConfig, prior, folder: RunFolder | None = None) -> None:
        self.config, self.prior, self.folder = config, prior, folder
        cfg = config
        self.schedule = sds.parse_t_schedule(cfg.schedule.t_schedule)
        variant = distillation.build(
            cfg.distillation, prior, cfg.method.guidance, cfg.schedule.weighting
        )
        self.guide = Guide(prior, cfg.prompt, variant, cfg.method.perp_neg)
        self.method = cfg.method.build(prior)
        torch.manual_seed(cfg.run.seed)
        self.generator = torch.Generator().manual_seed(cfg.run.seed)
        self.representation = cfg.representation.build(self.method.head, self.generator)
        self.optimizer = build_optimizer(self.representation)
        self.regularisers = [
            *cfg.regularisers.build(),
            *self.method.regularisers(),
            *self.representation.regularisers(),
        ]
        self.step_hooks = self.method.hooks(self.representation, cfg)
        if cfg.run.early_stop and self.representation.occupancy_is_geometry:
            self.step_hooks.append(EarlyStop(self, cfg.run.stop))
        self.stop_reason: str | None = None
        self.lr_decay = cfg.run.lr_decay
        self.guard = new_guard()
        self.step = 0
        self.elapsed_s = 0.0  #: seconds in steps, over every session of the run

    @property
    def steps(self) -> int:
        return self.config.run.steps

    @property
    def done(self) -> bool:
        """At the last step, or stopped early."""
        return self.step >= self.steps or self.stop_reason is not None

    def step_cameras(self, generator: torch.Generator) -> object:
        """The step's cameras, drawn from ``generator`` (the step's first draw)."""
        run = self.config.run
        resolution = self.method.render_resolution
        return sample_training_cameras(
            run.batch, generator, ranges=run.cameras, resolution=resolution
        )

    def compute(self) -> StepResult:
        """This step's losses (``step.sds_step``) at the schedule's t range."""
        cameras = self.step_cameras(self.generator)
        t_min = self.config.schedule.t_min
        t_max = self.schedule.t_max(self.step, self.steps)
        result = sds_step(
            self.method,
            self.representation,
            self.guide,
            cameras,
            (t_min, max(t_max, t_min)),
            self.generator,
            step=self.step,
            steps=self.steps,
            regularisers=self.regularisers,
        )
        result.record["t_max"] = t_max
        return result

    def observe(self, record: dict) -> None:
        """After the update: the schedule reads the sampler's occupied fraction."""
        occupied = self.representation.occupied_fraction
        self.schedule.observe(self.step - 1, occupied=occupied, total_steps=self.steps)

    def loss_bound(self) -> float:
        """The largest loss of a sane step (``loop.sds_loss_bound``)."""
        latents = self.prior.latent_channels, self.prior.latent_size
        method = self.config.method
        return loop.sds_loss_bound(*latents, method.guidance, method.perp_neg)

    def views(self):
        """How the representation is shown now (``Method.views``)."""
        return self.method.views(self.representation, self.step, self.steps)

    def hook_state(self, name: str) -> dict | None:
        """The state of the step hook ``name`` (e.g. ``size_hold``), None without it."""
        hooks = [h for h in self.step_hooks if h.name == name]
        return hooks[0].state_dict() if hooks else None

    def summary_fields(self) -> dict:
        cfg = self.config
        return {
            "prompt": cfg.prompt,
            "method": cfg.method.kind,
            "backend": cfg.representation.kind,
            "seed": cfg.run.seed,
            "size_hold": self.hook_state("size_hold"),
            "skipped_steps": self.guard["skipped"],
            "rollbacks": self.guard["rollbacks"],
            "stopped_early": self.stop_reason is not None,
            "stop_reason": self.stop_reason,
        }

    # ------------------------------------------------------------------ checkpoints

    def state_dict(self) -> dict:
        return {
            "schema": configs.SCHEMA_VERSION,
            "step": self.step,
            "elapsed_s": self.elapsed_s,
            **self.representation.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "schedule": self.schedule.to_config(),
            "guard": dict(self.guard),
            "stop_reason": self.stop_reason,
            "distillation": self.guide.distillation.state_dict(),
            **{hook.name: hook.state_dict() for hook in self.step_hooks},
        }

    def load_state_dict(self, state: dict) -> None:
        self.step = int(state["step"])
        self.elapsed_s = float(state.get("elapsed_s", 0.0))
        self.representation.load_state_dict(state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.schedule = sds.schedule_from_config(state["schedule"])
        self.guard = {**loop.new_guard(), **state.get("guard", {})}
        self.guide.distillation.load_state_dict(state.get("distillation", {}))
        self.stop_reason = state.get("stop_reason")
        for hook in self.step_hooks:
            if state.get(hook.name) is not None:
                hook.load_state_dict(state[hook.name])

    def save(self) -> None:
        if self.folder is not None:
            self.folder.save_checkpoint(self.state_dict())

    def restore(self) -> int | None:
        """Go back to the folder's checkpoint; its step (None without a folder)."""
        if self.folder is None:
            return None
        self.load_state_dict(self.folder.load_checkpoint(CHECKPOINT_KEYS))
        return self.step


#: Keys a generation checkpoint must have.
CHECKPOINT_KEYS = ("step", "field", "grid", "optimizer", "generator", "schedule")


def load_generation(folder: RunFolder, config: GenerateConfig, prior=None) -> Generation:
    """The run of ``folder`` (config read by the caller) with its checkpoint loaded."""
    from warpnerf.prior.interface import load_prior

    state = folder.load_checkpoint(CHECKPOINT_KEYS)
    run = Generation(config, prior if prior is not None else load_prior(config.prior.path), folder)
    try:
        run.load_state_dict(state)
    except (KeyError, RuntimeError, TypeError, ValueError) as err:
        path = folder.file("checkpoint.pt")
        raise RunFolderError(f"checkpoint {path} does not fit its config: {err}") from None
    return run


def read_config(folder: RunFolder) -> GenerateConfig:
    """The ``GenerateConfig`` in ``folder`` (RunFolderError naming the file when malformed)."""
    data = folder.read_json(CONFIG)
    try:
        return GenerateConfig.from_dict(data)
    except (configs.ConfigError, TypeError, ValueError, KeyError) as err:
        raise RunFolderError(f"{folder.file(CONFIG)} is malformed: {err}") from None


def generate(
    config: GenerateConfig | None,
    out: str | Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    prior=None,
    stop_after: int | None = None,
    artifacts: bool = True,
    hook=None,
    notify=print,
) -> dict | None:
    """Create (or resume) the run folder ``out`` and train it to the end (module docstring).

    A non-empty ``out`` is refused unless ``resume`` (continue from its checkpoint with its own
    config, or with more steps: ``config`` must be None, the folder's, or the folder's with
    more steps) or ``overwrite`` (its contents are removed only once the new run has been
    built). A resume of a finished run changes no file and returns its summary. ``hook``:
    between steps (``loop.BetweenSteps``), e.g. the viewer. ``notify``: one-line notices (a
    resume without a checkpoint, a torn metrics line). Returns the summary (None when
    ``stop_after`` stopped it early).

    Raises:
        loop.Interrupted: SIGINT / SIGTERM (the checkpoint is written).
        loop.Diverged: the run diverged (summary.json records it; the folder is resumable).
    """
    folder = RunFolder(out)
    with folder:
        run, rows = _prepare(config, folder, resume, overwrite, prior, notify)
        if resume and run.done and folder.has(SUMMARY):
            return folder.read_json(SUMMARY)  # finished: nothing to do
        if not resume:
            folder.clear()
        if not resume or read_config(folder) != run.config:
            folder.write_json(CONFIG, run.config.to_dict())
        folder.write_metrics(rows)
        start = time.perf_counter()
        try:
            times = _train(run, folder, hook, progress, stop_after)
        except loop.Diverged as err:
            result = summary.build(run, [], time.perf_counter() - start)
            folder.write_json(SUMMARY, {**result, "diverged": True, "why": str(err)})
            raise
        if not run.done:
            return None
        result = {**summary.build(run, times, time.perf_counter() - start), "diverged": False}
        if artifacts:
            result.update(_outputs(run, folder, progress))
        folder.write_json(SUMMARY, result)
        return result


def _outputs(run: Generation, folder: RunFolder, progress: bool) -> dict:
    """The outputs the run's config asks for, with progress; the evaluation's dict and each
    output's seconds (``output_s``)."""
    from warpnerf import outputs

    cfg, views, result = run.config.run, run.views(), {}
    jobs = [
        (
            "turntable",
            cfg.turntable,
            lambda: outputs.write_turntable(views, folder.file("turntable.gif"), progress=progress),
        ),
        ("mesh", cfg.mesh, lambda: outputs.write_mesh(views, folder.file("mesh.ply"))),
        (
            "evaluation",
            cfg.evaluate,
            lambda: result.update(outputs.evaluate(views, run.config.prompt)),
        ),
    ]
    seconds = {}
    for name, wanted, job in jobs:
        if wanted:
            start = time.perf_counter()
            job()
            seconds[name] = time.perf_counter() - start
            if progress:
                print(f"{name}: {seconds[name]:.1f} s", flush=True)
    return {**result, "output_s": seconds}


def _train(run: Generation, folder: RunFolder, hook, progress: bool, stop_after) -> list[float]:
    cfg = run.config.run
    with folder.metrics_writer() as log:
        runner = Loop(
            run,
            log,
            log_every=cfg.log_every,
            checkpoint_every=cfg.checkpoint_every,
            checkpoint_seconds=cfg.checkpoint_seconds,
            max_skipped=cfg.max_skipped,
            max_rollbacks=cfg.max_rollbacks,
            hook=hook,
            progress=progress,
            desc=run.config.method.kind,
        )
        return runner.run(stop_after=stop_after)


def _prepare(config, folder: RunFolder, resume: bool, overwrite: bool, prior, notify):
    """Check the folder and build the run (and load its checkpoint on resume); writes nothing.
    Returns the run and the metrics rows to keep."""
    from warpnerf.prior.interface import load_prior

    if resume and overwrite:
        raise RunFolderError("choose one of resume and overwrite")
    if resume:
        if not folder.has(CONFIG):
            raise RunFolderError(f"cannot resume {folder.path}: it holds no {CONFIG}")
        stored = read_config(folder)
        if config is not None and not _extends(stored, config):
            raise RunFolderError(f"{folder.path} was started with another config")
        config = config or stored
    elif not folder.is_empty() and not overwrite:
        raise RunFolderError(f"{folder.path} exists and is not empty: pass --resume or --overwrite")
    if config is None:
        raise RunFolderError("config is required for a new run")
    prior = prior if prior is not None else load_prior(config.prior.path)
    run = Generation(config, prior, folder)
    rows: list[dict] = []
    if resume and folder.has("checkpoint.pt"):
        run.load_state_dict(folder.load_checkpoint(CHECKPOINT_KEYS))
        rows, torn = folder.read_metrics(up_to=run.step)
        if torn:
            notify(f"{folder.file('metrics.jsonl')}: dropped a torn last line (a kill mid-write)")
    elif resume:
        notify(f"{folder.path} has no checkpoint yet: starting again from step 0")
    return run, rows


def _extends(stored: GenerateConfig, config: GenerateConfig) -> bool:
    """Whether ``config`` is ``stored`` or ``stored`` with more steps (a resume may extend a
    run: the max-t schedule and the learning-rate decay then span the new length)."""
    longer = configs.replace_paths(stored, {("run", "steps"): config.run.steps})
    return config.run.steps >= stored.run.steps and longer == config
