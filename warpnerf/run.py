"""A generation run as a folder: create or resume it, train with progress, write its outputs.

``generate(config, out)`` refuses an existing non-empty folder unless ``resume`` (continue from
its checkpoint, with the folder's own config) or ``overwrite`` (start again; the old contents
are removed only once the new run's arguments and prompt have been checked). Every check runs
before anything is written. The loop writes ``metrics.jsonl`` and an atomic checkpoint every
``checkpoint_every`` steps; on resume, metric lines past the checkpoint's step are dropped so the
record matches the state. At the end: ``checkpoint.pt``, ``turntable.gif``, ``mesh.ply`` and
``summary.json`` (``wall_time_s``: this session's training and outputs; ``train_time_s``: time
in training steps over every session of the run; s/step; peak RSS; parameters; and the
benchmark's metrics when the prompt is in the catalogue).
"""

from __future__ import annotations

import json
import resource
import shutil
import statistics
import time
from pathlib import Path

import torch
from tqdm import tqdm

from warpnerf import outputs
from warpnerf.prior.interface import load_prior
from warpnerf.trainer import GenerateConfig, Trainer, atomic_write_text, load_checkpoint

CONFIG, CHECKPOINT, METRICS, SUMMARY = (
    "config.json",
    "checkpoint.pt",
    "metrics.jsonl",
    "summary.json",
)


class RunError(ValueError):
    """A run folder that cannot be used as asked (message names the folder and the fix)."""


def read_config(folder: Path) -> GenerateConfig:
    path = Path(folder) / CONFIG
    if not path.exists():
        raise FileNotFoundError(f"{folder} is not a run folder: no {CONFIG}")
    try:
        return GenerateConfig.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise RunError(f"{path} is malformed: {err}") from None


def _check_folder(out: Path, resume: bool, overwrite: bool) -> None:
    if resume and overwrite:
        raise RunError("choose one of resume and overwrite")
    if resume:
        if not (out / CONFIG).exists():
            raise RunError(f"cannot resume {out}: it holds no {CONFIG}")
        return
    if out.exists() and not out.is_dir():
        raise RunError(f"out {out} exists and is not a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise RunError(f"{out} exists and is not empty: pass --resume or --overwrite")


def _load_metrics(path: Path, up_to: int) -> list[dict]:
    if not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [r for r in rows if r["step"] <= up_to]


def prepare(config: GenerateConfig | None, out: Path, *, resume=False, overwrite=False, prior=None):
    """Check everything and build the trainer; returns (trainer, metrics so far). Writes nothing.

    With ``resume`` the folder's config is used (``config`` must be None or equal to it) and the
    checkpoint, if any, is loaded.
    """
    out = Path(out)
    _check_folder(out, resume, overwrite)
    if resume:
        stored = read_config(out)
        if config is not None and config.to_dict() != stored.to_dict():
            raise RunError(f"{out} was started with another config: resume without changing it")
        config = stored
    if config is None:
        raise RunError("config is required for a new run")
    prior = prior if prior is not None else load_prior(config.prior)
    trainer = Trainer(config, prior)
    metrics: list[dict] = []
    if resume and (out / CHECKPOINT).exists():
        trainer.load_state_dict(load_checkpoint(out / CHECKPOINT))
        metrics = _load_metrics(out / METRICS, trainer.step)
    return trainer, metrics


def _start_folder(out: Path, trainer: Trainer, resume: bool, metrics: list[dict]) -> None:
    if not resume and out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    if not resume:
        atomic_write_text(out / CONFIG, json.dumps(trainer.config.to_dict(), indent=2) + "\n")
    atomic_write_text(out / METRICS, "".join(json.dumps(r) + "\n" for r in metrics))


def train(
    trainer,
    out: Path,
    metrics: list[dict],
    *,
    progress=True,
    stop_after=None,
    postfix=("loss", "t_max"),
    hook=None,
):
    """Run the remaining steps, logging and checkpointing; ``stop_after`` (tests) stops after
    that many steps of this call as if killed, without a final checkpoint. ``postfix``: the
    record keys the progress bar shows (beside s/step). Serves ``warpnerf fit`` too. Returns
    step times.

    ``hook(trainer, record, log)`` (the viewer, ``warpnerf.viewer``) runs on this thread once
    before the first step (record None: set up only) and after every step, once its record is
    logged and before that step's checkpoint: outside any step, so it may render, change the
    trainer, save, or wait (pause); ``log(row)`` appends a line to metrics.jsonl. Its time is
    not in the record's ``s_per_step``."""
    cfg = trainer.config
    times: list[float] = []
    bar = tqdm(total=cfg.steps, initial=trainer.step, disable=not progress, desc=cfg.method)
    with open(Path(out) / METRICS, "a") as log:

        def write(row: dict) -> None:
            log.write(json.dumps(row) + "\n")
            log.flush()

        if hook is not None:
            hook(trainer, None, write)
        while trainer.step < cfg.steps:
            start = time.perf_counter()
            record = trainer.train_step()
            times.append(time.perf_counter() - start)
            trainer.elapsed_s += times[-1]
            record["s_per_step"] = times[-1]
            bar.update(1)
            if (
                trainer.step % cfg.log_every == 0
                or trainer.step == cfg.steps
                or "size_ratio" in record
            ):
                write(record)  # every size-hold check too: the ratio's curve and the hold's step
                shown = {k: f"{record[k]:.3g}" for k in postfix}
                bar.set_postfix(**shown, s_step=f"{statistics.median(times[-20:]):.3f}")
            if hook is not None:
                hook(trainer, record, write)
            if stop_after is not None and len(times) >= stop_after:
                bar.close()
                return times
            if trainer.step % cfg.checkpoint_every == 0 and trainer.step < cfg.steps:
                trainer.save(out / CHECKPOINT)
    bar.close()
    trainer.save(Path(out) / CHECKPOINT)
    return times


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def generate(
    config: GenerateConfig | None,
    out: Path,
    *,
    resume: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    prior=None,
    stop_after: int | None = None,
    artifacts: bool = True,
    hook=None,
) -> dict | None:
    """Create (or resume) the run folder ``out`` and train it to the end (module docstring).

    ``hook``: called between steps (``train``), e.g. ``warpnerf.viewer.Viewer.hook``.
    Returns the summary dict (None when ``stop_after`` stopped it early).
    """
    out = Path(out)
    trainer, metrics = prepare(config, out, resume=resume, overwrite=overwrite, prior=prior)
    _start_folder(out, trainer, resume, metrics)
    start = time.perf_counter()
    times = train(trainer, out, metrics, progress=progress, stop_after=stop_after, hook=hook)
    if stop_after is not None and trainer.step < trainer.config.steps:
        return None
    wall = time.perf_counter() - start
    summary = {
        "prompt": trainer.config.prompt,
        "method": trainer.config.method,
        "steps": trainer.step,
        "wall_time_s": round(wall, 2),
        "train_time_s": round(trainer.elapsed_s, 2),
        "s_per_step_median": statistics.median(times[5:] or times) if times else None,
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "parameters": trainer.field.num_parameters(),
        "torch_threads": torch.get_num_threads(),
        "size_hold": trainer.size_hold_state(),
    }
    if artifacts:
        outputs.write_artifacts(trainer, out, progress=progress)
        summary.update(outputs.evaluate_trainer(trainer))
    atomic_write_text(out / SUMMARY, json.dumps(summary, indent=2) + "\n")
    return summary


def load_run(folder: Path, prior=None) -> Trainer:
    """The trainer of a run folder with its checkpoint loaded (for render, evaluate, export);
    a ``warpnerf fit`` folder gives its ``FitTrainer``.

    Raises:
        FileNotFoundError: no such folder, no config.json or no checkpoint.pt.
        ValueError: a malformed config or an unreadable checkpoint (named).
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"run folder {folder} does not exist")
    if (folder / CONFIG).exists() and '"scene_id"' in (folder / CONFIG).read_text():
        from warpnerf.fit import load_fit  # a `warpnerf fit` folder

        return load_fit(folder)
    config = read_config(folder)
    if not (folder / CHECKPOINT).exists():
        raise FileNotFoundError(f"{folder} has no {CHECKPOINT} yet (the run has not saved one)")
    state = load_checkpoint(folder / CHECKPOINT)
    trainer = Trainer(config, prior if prior is not None else load_prior(config.prior))
    try:
        trainer.load_state_dict(state)
    except (KeyError, RuntimeError, TypeError) as err:
        raise ValueError(
            f"checkpoint {folder / CHECKPOINT} does not fit its config: {err}"
        ) from None
    return trainer
