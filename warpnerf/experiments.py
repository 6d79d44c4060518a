"""The thesis's questions as experiments: every run an independent task, on Ray or in process.

Four experiments (``EXPERIMENTS``), each a grid of generation runs (``RunSpec``) scored by the
benchmark protocol against the ground-truth catalogue:

- ``defaults`` (the README's generation table): both methods exactly as ``warpnerf generate``
  runs them with no options (default backend, steps and settings) on all ten catalogue
  prompts; the one command that re-measures the table after the prior or a default changes.

- ``methods`` (the thesis's Fig. 4.2 as a table): DreamFusion x {nerfacto, ngp, tensorf} and
  Latent-NeRF x {nerfacto, ngp} on the five seed prompts and the five primitives.
- ``schedules`` (Figs. 4.4-4.5): DreamFusion with the max t annealed 0.98 -> {0.98, 0.75, 0.5,
  0.25}, plus the adaptive schedule (``sds.AdaptiveMaxT``), on banana and blue jay, with IoU
  against step (evaluated every ``eval_every`` steps).
- ``capacity``: one knob at a time from the defaults (hash-table size, levels, occupancy
  resolution, TensoRF ranks); the knee is the smallest model within 1% of the best quality.
- ``answers`` (``warpnerf.answers``): every representation and every schedule with both
  methods on all ten prompts, and the direct fit's ceiling, compared pairwise (``stats``) in a
  report of its own, ``answers.md``.

``run_experiment`` writes into one folder: ``plan.json`` (every run's spec), ``runs/<key>/``
(the run folder; ``result.json`` once it finished), then ``results.json`` (every finished run),
``table.md`` and PNG charts (``report``). Finished runs are skipped when an experiment is run
again, so an interrupted experiment resumes; an unfinished run starts again from step 0 (runs
are minutes long; the unit of resumption is the run).

Each run is a Ray task (``ray.remote(num_cpus=cpus_per_task, max_calls=1)``: a fresh worker
process per run, so its peak RSS is its own) when ``executor="ray"``; ``ray.init()`` starts a
local cluster by default, ``address`` joins an existing one (whose workers must have warpnerf
installed). ``executor="local"`` runs them without Ray, in a pool of ``workers`` fresh processes
(one per run as well); ``executor="inline"`` one after the other in this process (tests and
debugging; peak RSS is then the process's high-water mark, marked ``rss_shared``).
"""

from __future__ import annotations

import json
import math
import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

from warpnerf import _checks

#: Scene ids of the thesis's five prompts and of the five primitives.
SEED_SCENES = ("pineapple", "frog", "banana", "castle", "bluejay")
PRIMITIVES = ("cube", "sphere", "cylinder", "cone", "torus")
#: The thesis's anneal targets of the max t (from 0.98), and the adaptive schedule.
SCHEDULES = {
    "0.98": "constant:0.98",
    "0.75": "linear:0.98:0.75",
    "0.5": "linear:0.98:0.5",
    "0.25": "linear:0.98:0.25",
    "adaptive": "adaptive:0.98:0.5",
}
#: (method, backend) pairs of the methods experiment (the thesis ran no Latent-NeRF TensoRF).
METHOD_BACKENDS = (
    ("dreamfusion", "nerfacto"),
    ("dreamfusion", "ngp"),
    ("dreamfusion", "tensorf"),
    ("latent-nerf", "nerfacto"),
    ("latent-nerf", "ngp"),
)
FAILURE_IOU = 0.5
#: Seeds that choose defaults (tuning), and seeds every table a user reads is measured on
#: (evaluation): a default is chosen on the first and reported on the second.
TUNING_SEEDS = tuple(range(10))
EVALUATION_SEEDS = tuple(range(1000, 1010))
SPLITS = {"tuning": TUNING_SEEDS, "evaluation": EVALUATION_SEEDS}
RESULT = "result.json"
EXECUTORS = ("ray", "local", "inline")


@dataclass(frozen=True)
class RunSpec:
    """One run of an experiment: a unique folder name, labels for tables, the run's config."""

    key: str
    labels: dict
    config: dict
    """``GenerateConfig.to_dict()``, or ``FitConfig.to_dict()`` for a direct fit."""
    eval_every: int | None = None
    """Score the field every this many steps (the convergence curve); None: only at the end."""

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Plan:
    """What an experiment runs (``--seeds``, ``--steps``, ``--scenes``, ``--split`` override
    the defaults)."""

    seeds: int
    steps: int | None
    scenes: tuple[str, ...]
    eval_every: int | None
    split: str = "evaluation"
    backends: tuple[str, ...] = ()
    """The representations of an experiment that takes them (``BACKEND_EXPERIMENTS``);
    empty: the default one."""

    @property
    def seed_list(self) -> tuple[int, ...]:
        """The first ``seeds`` seeds of the split (``TUNING_SEEDS`` or ``EVALUATION_SEEDS``)."""
        return SPLITS[self.split][: self.seeds]


def _config(
    scene: str,
    method: str,
    seed: int,
    steps: int | None,
    backend: str = "ngp",
    overrides: dict | None = None,
):
    """The defaults of ``method`` on ``backend`` for ``scene``'s prompt at ``seed`` (and
    ``steps``), with ``overrides`` ({field path: value})."""
    from warpnerf.catalogue import load_catalogue
    from warpnerf.generation import GenerateConfig

    prompt = load_catalogue().scene(scene).prompt
    values = {("run", "seed"): seed, **(overrides or {})}
    if steps is not None:
        values[("run", "steps")] = steps
    return GenerateConfig.defaults(prompt, method, backend, values)


def _spec(key: str, labels: dict, config, eval_every=None) -> RunSpec:
    return RunSpec(key, labels, config.to_dict(), eval_every)


# Plans are seed-major: every cell's seed 0 comes before any seed 1, so an experiment stopped
# part way (and reported with --report-only) covers every cell evenly.


def defaults_runs(plan: Plan) -> list[RunSpec]:
    from warpnerf import methods, representations

    specs = []
    for seed in plan.seed_list:
        for scene in plan.scenes:
            for method in methods.CONFIGS:
                cfg = _config(scene, method, seed, plan.steps, representations.DEFAULT)
                labels = {"method": method, "scene": scene, "seed": seed}
                specs.append(_spec(f"{method}-{scene}-s{seed}", labels, cfg, plan.eval_every))
    return specs


def methods_runs(plan: Plan) -> list[RunSpec]:
    specs = []
    for seed in plan.seed_list:
        for scene in plan.scenes:
            for method, backend in METHOD_BACKENDS:
                cfg = _config(scene, method, seed, plan.steps, backend)
                labels = {"method": method, "backend": backend, "scene": scene, "seed": seed}
                key = f"{method}-{backend}-{scene}-s{seed}"
                specs.append(_spec(key, labels, cfg, plan.eval_every))
    return specs


def schedules_runs(plan: Plan) -> list[RunSpec]:
    specs = []
    for seed in plan.seed_list:
        for scene in plan.scenes:
            for name, text in SCHEDULES.items():
                schedule = {("schedule", "t_schedule"): text}
                cfg = _config(scene, "dreamfusion", seed, plan.steps, overrides=schedule)
                labels = {"schedule": name, "scene": scene, "seed": seed}
                specs.append(_spec(f"tmax{name}-{scene}-s{seed}", labels, cfg, plan.eval_every))
    return specs


def _capacity_variants() -> list[tuple[str, str, dict]]:
    """(knob, value, config overrides) of the hash grid's capacity sweep, one knob at a time."""
    encoding = ("representation", "field", "encoding")
    variants = [
        ("log2_T", str(k), {(*encoding, "log2_hashmap_size"): k}) for k in (12, 14, 16, 18, 19)
    ]
    variants += [("levels", str(n), {(*encoding, "num_levels"): n}) for n in (4, 8, 12, 16)]
    grid = ("representation", "grid", "resolution")
    variants += [("occupancy", str(r), {grid: r}) for r in (32, 64, 128)]
    return variants


def _tensorf_variants() -> list[tuple[str, str, dict]]:
    field = ("representation", "field")
    return [
        ("ranks", f"{d}/{a}", {(*field, "density_rank"): d, (*field, "appearance_rank"): a})
        for d, a in ((4, 12), (8, 24), (16, 48), (24, 72))
    ]


def convergence_runs(plan: Plan) -> list[RunSpec]:
    """Both methods' defaults with the early stop's check logged every 50 steps but no stop
    (its patience out of reach): the data ``stop_tuning`` chooses the criterion from."""
    from warpnerf import methods, representations

    logging = {("run", "early_stop"): True, ("run", "stop", "patience"): 10**9}
    specs = []
    for seed in plan.seed_list:
        for backend in plan.backends or (representations.DEFAULT,):
            # the default representation's keys carry no backend (older folders resume)
            tag = "" if backend == representations.DEFAULT else f"{backend}-"
            for scene in plan.scenes:
                for method in methods.CONFIGS:
                    cfg = _config(scene, method, seed, plan.steps, backend, logging)
                    labels = {"method": method, "backend": backend, "scene": scene, "seed": seed}
                    key = f"{method}-{tag}{scene}-s{seed}"
                    specs.append(_spec(key, labels, cfg, plan.eval_every))
    return specs


def capacity_runs(plan: Plan, method: str = "latent-nerf") -> list[RunSpec]:
    specs = []
    sweeps = [("ngp", v) for v in _capacity_variants()]
    sweeps += [("tensorf", v) for v in _tensorf_variants()]
    for seed in plan.seed_list:
        for scene in plan.scenes:
            for backend, (knob, value, change) in sweeps:
                cfg = _config(scene, method, seed, plan.steps, backend, change)
                labels = {
                    "backend": backend,
                    "knob": knob,
                    "value": value,
                    "scene": scene,
                    "seed": seed,
                }
                key = f"{backend}-{knob}{value.replace('/', '-')}-{scene}-s{seed}"
                specs.append(_spec(key, labels, cfg, plan.eval_every))
    return specs


def _answers_runs(plan: Plan) -> list[RunSpec]:
    from warpnerf import answers

    return answers.answers_runs(plan)


def _answers_report(results: Sequence[dict], out: Path) -> dict:
    from warpnerf import answers

    return answers.report(results, out)


def _distillation_runs(plan: Plan) -> list[RunSpec]:
    from warpnerf import distillation_experiment

    return distillation_experiment.distillation_runs(plan)


def _distillation_report(results: Sequence[dict], out: Path) -> dict:
    from warpnerf import distillation_experiment

    return distillation_experiment.report(results, out)


#: name -> (build the specs, default plan, the labels that group runs in tables and charts)
EXPERIMENTS: dict[str, tuple[Callable[[Plan], list[RunSpec]], Plan, tuple[str, ...]]] = {
    "defaults": (defaults_runs, Plan(1, None, PRIMITIVES + SEED_SCENES, None), ("method",)),
    "methods": (methods_runs, Plan(3, None, SEED_SCENES + PRIMITIVES, None), ("method", "backend")),
    "schedules": (schedules_runs, Plan(5, None, ("banana", "bluejay"), 100), ("schedule",)),
    "convergence": (
        convergence_runs,
        Plan(1, None, PRIMITIVES + SEED_SCENES, 50),
        ("method", "backend"),
    ),
    "capacity": (
        capacity_runs,
        Plan(1, None, ("cube", "pineapple", "frog", "bluejay"), None),
        ("backend", "knob", "value"),
    ),
    "answers": (
        _answers_runs,
        Plan(3, None, PRIMITIVES + SEED_SCENES, None),
        ("method", "representation", "schedule"),
    ),
    "distillation": (
        _distillation_runs,
        Plan(3, None, PRIMITIVES + SEED_SCENES, None),
        ("method", "distillation"),
    ),
}
#: The experiments that take ``--backends``.
BACKEND_EXPERIMENTS = ("convergence",)
#: Experiments with a report of their own: name -> (its file, the function that writes it, in
#: place of ``report``'s table.md and charts).
OWN_REPORTS: dict[str, tuple[str, Callable[[Sequence[dict], Path], dict]]] = {
    "answers": ("answers.md", _answers_report),
    "distillation": ("distillation.md", _distillation_report),
}


def plan_runs(
    name: str,
    *,
    seeds: int | None = None,
    steps: int | None = None,
    scenes: Sequence[str] | None = None,
    eval_every: int | None = None,
    split: str = "evaluation",
    backends: Sequence[str] | None = None,
) -> list[RunSpec]:
    """The specs of experiment ``name`` (defaults from ``EXPERIMENTS``) on the seeds of
    ``split`` (``SPLITS``), checked up front."""
    from warpnerf import representations
    from warpnerf.catalogue import load_catalogue

    if name not in EXPERIMENTS:
        raise ValueError(f"experiment must be one of {tuple(EXPERIMENTS)}, got {name!r}")
    build, default, _ = EXPERIMENTS[name]
    if split not in SPLITS:
        raise ValueError(f"split must be one of {tuple(SPLITS)}, got {split!r}")
    if seeds is not None:
        _checks.check_int("seeds", seeds, low=1, high=len(SPLITS[split]))
    if steps is not None:
        _checks.check_int("steps", steps, low=1)
    if eval_every is not None:
        _checks.check_int("eval_every", eval_every, low=1)
    known = load_catalogue().ids
    if scenes is not None:
        scenes = tuple(scenes)
        unknown = [s for s in scenes if s not in known]
        if not scenes or unknown:
            raise ValueError(f"scenes must be catalogue ids {known}, got {list(scenes)}")
    if backends is not None:
        if name not in BACKEND_EXPERIMENTS:
            raise ValueError(f"backends applies only to {BACKEND_EXPERIMENTS}, not to {name!r}")
        backends = tuple(backends)
        unknown = [b for b in backends if b not in representations.CONFIGS]
        if not backends or unknown:
            raise ValueError(
                f"backends must be among {tuple(representations.CONFIGS)}, got {list(backends)}"
            )
    plan = Plan(
        seeds if seeds is not None else default.seeds,
        steps if steps is not None else default.steps,
        scenes if scenes is not None else default.scenes,
        eval_every if eval_every is not None else default.eval_every,
        split,
        backends or (),
    )
    return build(plan)


# --------------------------------------------------------------------------- one run


def execute_run(spec: dict, folder: str, threads: int = 1, shared_process: bool = False) -> dict:
    """Train one run in ``folder`` (restarting an unfinished one), score it, write and return its
    result (``RESULT``): the run's summary (``summary.build``) with ``wall_time_s`` training plus
    the final scoring; the scoring along the way (``curve_eval_s``) is in neither. The body of
    every task; imports inside so a Ray worker needs only the package. ``shared_process``: the
    run shares its process with others (``inline``), so its ``peak_rss_mb`` is not its own. A
    spec of a direct fit (its config's ``kind`` is ``fit``) runs ``warpnerf.fit`` instead."""
    if spec["config"].get("kind") == "fit":
        return _execute_fit(spec, folder, threads, shared_process)
    import torch

    from warpnerf import outputs, summary
    from warpnerf.generation import GenerateConfig, Generation
    from warpnerf.loop import Loop
    from warpnerf.prior.interface import load_prior
    from warpnerf.runfolder import CONFIG, RunFolder

    torch.set_num_threads(threads)
    config = GenerateConfig.from_dict(spec["config"])
    eval_every = spec.get("eval_every")
    curve, curve_s = [], 0.0  # scoring along the way is the experiment's cost, not the run's

    def score_along(run, record, log) -> None:  # between steps: outside the step times
        nonlocal curve_s
        if record is None or not eval_every or run.step % eval_every or run.step >= run.steps:
            return
        t1 = time.perf_counter()
        metrics = outputs.evaluate(run.views(), config.prompt)["metrics"]
        curve.append({"step": run.step, **_headline(metrics)})
        curve_s += time.perf_counter() - t1

    with RunFolder(folder) as run_folder:
        run = Generation(config, load_prior(config.prior.path), run_folder)
        run_folder.clear()
        run_folder.write_json(CONFIG, config.to_dict())
        run_folder.write_metrics([])
        start = time.perf_counter()
        with run_folder.metrics_writer() as log:
            loop = Loop(
                run,
                log,
                log_every=config.run.log_every,
                checkpoint_every=config.run.checkpoint_every,
                hook=score_along,
                progress=False,
            )
            times = loop.run()
        evaluation = outputs.evaluate(run.views(), config.prompt)
        metrics = evaluation["metrics"]
        if eval_every:
            curve.append({"step": run.step, **_headline(metrics)})
        result = summary.build(run, times, time.perf_counter() - start - curve_s)
        result.update(_result_fields(spec, evaluation, result, shared_process, curve, curve_s))
        run_folder.write_json(RESULT, result)
    return result


def _execute_fit(spec: dict, folder: str, threads: int, shared_process: bool) -> dict:
    """``execute_run`` of a direct fit (``warpnerf.fit``): its summary, scored, as ``RESULT``."""
    import torch

    from warpnerf.fit import FitConfig, fit
    from warpnerf.runfolder import atomic_write_json

    torch.set_num_threads(threads)
    config = FitConfig.from_dict(spec["config"])
    # an unfinished fit restarts; no turntable or mesh, as the generation runs here
    result = fit(config, folder, overwrite=True, progress=False, artifacts=False)
    evaluation = {"scene": result["scene"], "metrics": result.pop("metrics")}
    result.update(_result_fields(spec, evaluation, result, shared_process))
    atomic_write_json(Path(folder) / RESULT, result)
    return result


def _result_fields(spec, evaluation, summary, shared_process, curve=(), curve_s=0.0) -> dict:
    """What an experiment adds to a run's summary: its key and labels, the headline metrics,
    failure, the scoring along the way, and where it ran (``_where``)."""
    metrics = evaluation["metrics"]
    return {
        "key": spec["key"],
        "labels": spec["labels"],
        "scene": evaluation["scene"],
        "metrics": _headline(metrics),
        "failed": metrics["iou"] < FAILURE_IOU,
        "s_per_step": summary["s_per_step_median"],
        "curve_eval_s": round(curve_s, 3),
        "rss_shared": shared_process,
        "curve": list(curve),
        **_where(),
    }


def _where() -> dict:
    """The host and process that ran a run, and its Ray node's id when a Ray task ran it."""
    import os
    import socket
    import sys

    ray = sys.modules.get("ray")
    node = ray.get_runtime_context().get_node_id() if ray and ray.is_initialized() else None
    return {"host": socket.gethostname(), "pid": os.getpid(), "ray_node": node}


def _headline(metrics: dict) -> dict:
    keys = ("iou", "psnr", "janus", "floater", "albedo_error", "saturation")
    return {k: metrics.get(k) for k in keys}


# --------------------------------------------------------------------------- the experiment


class ExperimentIncomplete(Exception):
    """Some runs failed or were killed; the finished ones are reported and a re-run retries
    the others (the CLI prints one line and exits 4)."""


def run_experiment(
    name: str,
    out: str | Path,
    *,
    seeds: int | None = None,
    steps: int | None = None,
    scenes: Sequence[str] | None = None,
    eval_every: int | None = None,
    executor: str = "ray",
    address: str | None = None,
    workers: int | None = None,
    cpus_per_task: int = 1,
    progress: bool = True,
    split: str = "evaluation",
    backends: Sequence[str] | None = None,
) -> list[dict]:
    """Run (or resume) experiment ``name`` into ``out`` and write its report (module docstring).

    Args:
        executor: one of ``EXECUTORS`` (module docstring).
        workers: Ray CPUs of a local cluster (default: all cores; ignored with ``address``), or
            the processes of the ``local`` pool (default 1).
        cpus_per_task: CPUs (and torch threads) of each run.

    Returns:
        The results of every run of the plan.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    _checks.require("matplotlib", "experiments")  # before anything runs or is written
    if executor == "ray":
        _checks.require("ray", "experiments")
    _checks.check_int("cpus_per_task", cpus_per_task, low=1, high=256)
    if workers is not None:
        _checks.check_int("workers", workers, low=1, high=4096)
    specs = plan_runs(
        name,
        seeds=seeds,
        steps=steps,
        scenes=scenes,
        eval_every=eval_every,
        split=split,
        backends=backends,
    )
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"out {out} exists and is not a folder")
    _check_plan(out, name, specs)
    out.mkdir(parents=True, exist_ok=True)
    plan_doc = {"experiment": name, "runs": [s.to_dict() for s in specs]}
    (out / "plan.json").write_text(json.dumps(plan_doc, indent=1) + "\n")
    aliases = _aliases(specs)
    todo = [
        s for s in specs if s.key not in aliases and not (out / "runs" / s.key / RESULT).exists()
    ]
    errors: dict[str, str] = {}
    if todo:
        runner = {"ray": _run_ray, "local": _run_pool, "inline": _run_inline}[executor]
        errors = runner(todo, out, address, workers, cpus_per_task, progress)
    _fill_aliases(out, specs, aliases)
    done = [s for s in specs if (out / "runs" / s.key / RESULT).exists()]
    results = [_read_result(out / "runs" / s.key) for s in done]
    if results:
        report(name, results, out)
    if errors:
        first = next(iter(errors.items()))
        raise ExperimentIncomplete(
            f"{len(errors)} of {len(specs)} runs failed (the others are reported; re-run to retry "
            f"them): {first[0]}: {first[1]}"
        )
    return results


def _aliases(specs: Sequence[RunSpec]) -> dict[str, str]:
    """Runs whose config (and scoring) equals an earlier run's -> that run's key. A run is
    deterministic given its config, so e.g. the capacity sweep's default model, which every
    knob's sweep contains, is trained once."""
    first: dict[str, str] = {}
    aliases = {}
    for spec in specs:
        ident = json.dumps([spec.config, spec.eval_every], sort_keys=True)
        if ident in first:
            aliases[spec.key] = first[ident]
        else:
            first[ident] = spec.key
    return aliases


def _fill_aliases(out: Path, specs: Sequence[RunSpec], aliases: dict[str, str]) -> None:
    """Give every alias whose run finished that run's result, under its own key and labels."""
    by_key = {s.key: s for s in specs}
    for key, source in aliases.items():
        src, dst = out / "runs" / source / RESULT, out / "runs" / key / RESULT
        if src.exists() and not dst.exists():
            result = json.loads(src.read_text())
            result.update(key=key, labels=by_key[key].labels, same_run_as=source)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_text(json.dumps(result, indent=2) + "\n")


def report_finished(out: str | Path) -> tuple[list[dict], int]:
    """Report the runs of the experiment in ``out`` that have finished so far (while it is still
    running, or after an interruption); returns (their results, the number still missing)."""
    out = Path(out)
    path = out / "plan.json"
    if not path.exists():
        raise FileNotFoundError(f"{out} holds no experiment (no plan.json)")
    plan_doc = json.loads(path.read_text())
    specs = [RunSpec(**r) for r in plan_doc["runs"]]
    _fill_aliases(out, specs, _aliases(specs))
    keys = [s.key for s in specs]
    done = [k for k in keys if (out / "runs" / k / RESULT).exists()]
    results = [_read_result(out / "runs" / k) for k in done]
    if results:
        report(plan_doc["experiment"], results, out)
    return results, len(keys) - len(done)


def _check_plan(out: Path, name: str, specs: list[RunSpec]) -> None:
    """An existing experiment folder must hold the same experiment (its runs may differ in
    number: a re-run with more seeds adds runs; a run whose config changed is refused)."""
    path = out / "plan.json"
    if not path.exists():
        if out.exists() and any(out.iterdir()):
            raise ValueError(f"out {out} is not empty and holds no experiment (plan.json)")
        return
    old = json.loads(path.read_text())
    if old.get("experiment") != name:
        raise ValueError(f"out {out} holds experiment {old.get('experiment')!r}, not {name!r}")
    before = {r["key"]: r["config"] for r in old["runs"]}
    changed = [
        s.key
        for s in specs
        if s.key in before and before[s.key] != json.loads(json.dumps(s.config))
    ]
    if changed:
        raise ValueError(
            f"out {out} holds runs {changed[:3]} with another config (other --steps?): "
            "use a new --out"
        )


def _read_result(folder: Path) -> dict:
    return json.loads((folder / RESULT).read_text())


def _bar(total: int, progress: bool):
    from tqdm import tqdm

    return tqdm(total=total, disable=not progress, desc="runs")


def _run_pool(todo, out, address, workers, cpus_per_task, progress) -> dict[str, str]:
    """Each run in a fresh spawned process (``max_tasks_per_child=1``), ``workers`` at a time."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    pool = ProcessPoolExecutor(
        max_workers=workers or 1,
        mp_context=multiprocessing.get_context("spawn"),
        max_tasks_per_child=1,
    )
    bar, errors = _bar(len(todo), progress), {}
    with pool:
        futures = {
            pool.submit(execute_run, s.to_dict(), str(out / "runs" / s.key), cpus_per_task): s.key
            for s in todo
        }
        for future in as_completed(futures):
            try:
                future.result()
            except Exception as err:  # a run's error (or its process's death) is that run's
                errors[futures[future]] = f"{type(err).__name__}: {err}"
            bar.update(1)
    bar.close()
    return errors


def _run_inline(todo, out, address, workers, cpus_per_task, progress) -> dict[str, str]:
    bar, errors = _bar(len(todo), progress), {}
    for spec in todo:
        try:
            execute_run(spec.to_dict(), str(out / "runs" / spec.key), cpus_per_task, True)
        except Exception as err:  # one bad run must not lose the others
            errors[spec.key] = f"{type(err).__name__}: {err}"
        bar.update(1)
    bar.close()
    return errors


def _run_ray(todo, out, address, workers, cpus_per_task, progress) -> dict[str, str]:
    ray = _checks.require("ray", "experiments")

    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": workers}
        ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
        started = True
    try:
        task = ray.remote(num_cpus=cpus_per_task, max_calls=1)(execute_run)
        keys = {}
        for s in todo:
            ref = task.remote(s.to_dict(), str((out / "runs" / s.key).resolve()), cpus_per_task)
            keys[ref] = s.key
        pending, errors = list(keys), {}
        bar = _bar(len(pending), progress)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                ray.get(done[0])
            except Exception as err:  # a task's error (or its worker's death) is that run's
                errors[keys[done[0]]] = f"{type(err).__name__}: {err}"
            bar.update(1)
        bar.close()
        return errors
    finally:
        if started:
            ray.shutdown()


# --------------------------------------------------------------------------- statistics


def wilson_interval(failures: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a proportion ``failures / n`` (n >= 1)."""
    _checks.check_int("n", n, low=1)
    _checks.check_int("failures", failures, low=0, high=n)
    p = failures / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points (cost, quality) no other point beats: lower or equal cost and higher
    or equal quality, one of them strictly. Sorted by cost."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], -points[i][1]))
    front, best = [], -math.inf
    for i in order:
        if points[i][1] > best:
            front.append(i)
            best = points[i][1]
    return front


def knee(rows: Sequence[dict], tolerance: float = 0.01) -> dict | None:
    """The smallest model (``parameters``) whose ``iou`` is within ``tolerance`` (relative) of the
    best ``iou`` among ``rows``; None for no rows."""
    rows = [r for r in rows if r.get("iou") is not None]
    if not rows:
        return None
    best = max(r["iou"] for r in rows)
    good = [r for r in rows if r["iou"] >= best * (1 - tolerance)]
    return min(good, key=lambda r: (r["parameters"], -r["iou"]))


def _stats(values: Iterable[float | None]) -> tuple[float | None, float | None, int]:
    vals = [v for v in values if v is not None and not (isinstance(v, float) and math.isnan(v))]
    if not vals:
        return None, None, 0
    spread = statistics.stdev(vals) if len(vals) > 1 else 0.0
    return statistics.fmean(vals), spread, len(vals)


def summarise(results: Sequence[dict], group_by: Sequence[str]) -> list[dict]:
    """One row per group of runs (the labels ``group_by``): means and standard deviations of
    the metrics and costs, the failure rate with its 95% interval, and the runs' count."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        # .get: runs recorded before a label existed (convergence's backend) group as None
        groups.setdefault(tuple(r["labels"].get(k) for k in group_by), []).append(r)
    rows = []
    for key, runs in groups.items():
        row = dict(zip(group_by, key, strict=True))
        for metric in ("iou", "psnr", "janus", "floater"):
            mean, spread, _ = _stats(r["metrics"][metric] for r in runs)
            row[metric], row[metric + "_sd"] = mean, spread
        for cost in ("wall_time_s", "s_per_step", "parameters"):
            row[cost] = _stats(r[cost] for r in runs)[0]
        # a run that shared its process (inline) has no peak memory of its own
        row["peak_rss_mb"] = _stats(
            r["peak_rss_mb"] for r in runs if not r.get("rss_shared", False)
        )[0]
        failures = sum(bool(r["failed"]) for r in runs)
        row["runs"], row["failures"] = len(runs), failures
        row["failure_rate"] = failures / len(runs)
        row["failure_ci"] = wilson_interval(failures, len(runs))
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- report


def _fmt(value, sd=None, digits=3) -> str:
    if value is None:
        return "–"
    text = f"{value:.{digits}f}"
    return text if sd is None else f"{text} ± {sd:.{digits}f}"


def markdown_table(rows: Sequence[dict], group_by: Sequence[str]) -> str:
    head = list(group_by) + [
        "IoU",
        "PSNR",
        "Janus",
        "floater",
        "fail (95% CI)",
        "wall s",
        "s/step",
        "params",
        "peak MB",
        "runs",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lo, hi = r["failure_ci"]
        cells = [str(r[k]) for k in group_by] + [
            _fmt(r["iou"], r["iou_sd"]),
            _fmt(r["psnr"], r["psnr_sd"], 2),
            _fmt(r["janus"], digits=2),
            _fmt(r["floater"]),
            f"{r['failures']}/{r['runs']} ({lo:.2f}–{hi:.2f})",
            _fmt(r["wall_time_s"], digits=0),
            _fmt(r["s_per_step"]),
            f"{int(r['parameters']):,}",
            _fmt(r["peak_rss_mb"], digits=0),
            str(r["runs"]),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def pivot_table(per_scene: Sequence[dict], group_by: Sequence[str], metric: str = "iou") -> str:
    """Markdown: one row per group, one column per scene, the mean ``metric`` in each cell."""
    scenes = list(dict.fromkeys(r["scene"] for r in per_scene))
    groups = list(dict.fromkeys(tuple(r[k] for k in group_by) for r in per_scene))
    cell = {(tuple(r[k] for k in group_by), r["scene"]): r[metric] for r in per_scene}
    digits = 2 if metric == "psnr" else 3
    head = "| " + " | ".join([*group_by, *scenes]) + " |"
    lines = [head, "|" + "---|" * (len(group_by) + len(scenes))]
    for g in groups:
        values = [_fmt(cell.get((g, s)), digits=digits) for s in scenes]
        lines.append("| " + " | ".join([*map(str, g), *values]) + " |")
    return "\n".join(lines) + "\n"


def report(name: str, results: Sequence[dict], out: Path) -> dict:
    """``results.json``, ``table.md`` (overall and per scene) and the charts of an experiment
    (or its own report: ``OWN_REPORTS``)."""
    out = Path(out)
    if name in OWN_REPORTS:
        return OWN_REPORTS[name][1](results, out)
    group_by = EXPERIMENTS[name][2]
    overall = summarise(results, group_by)
    per_scene = summarise(results, ("scene", *group_by))
    (out / "results.json").write_text(json.dumps(list(results), indent=1) + "\n")
    tuning = sorted({r["labels"]["seed"] for r in results if r["labels"]["seed"] in TUNING_SEEDS})
    seeds = "tuning seeds (these chose the defaults)" if tuning else "evaluation seeds"
    text = [f"# Experiment `{name}`: {len(results)} runs on {seeds}\n", "## Overall\n"]
    text.append(markdown_table(overall, group_by))
    pivots = (
        ("iou", "Mean IoU"),
        ("psnr", "Mean PSNR (dB)"),
        ("janus", "Janus"),
        ("floater", "Floater score"),
    )
    for metric, title in pivots:
        text += [f"\n## {title} by scene\n", pivot_table(per_scene, group_by, metric)]
    text += ["\n## Per scene\n", markdown_table(per_scene, ("scene", *group_by))]
    extra = {}
    if name == "capacity":
        text.append("\n## Knee (smallest model within 1% of the best mean IoU)\n")
        for backend in sorted({r["backend"] for r in overall}):
            rows = [r for r in overall if r["backend"] == backend]
            k = knee(rows)
            if k is not None:
                extra[backend] = {key: k[key] for key in ("knob", "value", "iou", "parameters")}
                text.append(
                    f"- {backend}: {k['knob']} = {k['value']} "
                    f"(IoU {k['iou']:.3f}, {int(k['parameters']):,} parameters)\n"
                )
        text.append("\n### Per scene (a scene may need less, or more, than the mean says)\n")
        for scene in sorted({r["scene"] for r in per_scene}):
            for backend in sorted({r["backend"] for r in per_scene}):
                rows = [r for r in per_scene if r["scene"] == scene and r["backend"] == backend]
                k = knee(rows)
                if k is not None:
                    extra.setdefault("per_scene", {})[f"{scene}/{backend}"] = {
                        key: k[key] for key in ("knob", "value", "iou", "parameters")
                    }
                    text.append(
                        f"- {scene}, {backend}: {k['knob']} = {k['value']} "
                        f"(IoU {k['iou']:.3f}, {int(k['parameters']):,} parameters)\n"
                    )
    (out / "table.md").write_text("".join(text))
    charts = write_charts(name, results, overall, group_by, out)
    return {"overall": overall, "per_scene": per_scene, "knee": extra, "charts": charts}


def _label(row: dict, group_by: Sequence[str]) -> str:
    return " / ".join(str(row[k]) for k in group_by)


def write_charts(name, results, overall, group_by, out: Path) -> list[str]:
    """Quality (IoU, PSNR) against wall time with the Pareto front, failure rates with 95%
    intervals, IoU against step (when runs were scored along the way) and, for the capacity
    sweep, IoU against parameters. Returns the files written."""
    matplotlib = _checks.require("matplotlib", "experiments")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = [
        _quality_chart(plt, name, overall, group_by, out),
        _failure_chart(plt, name, overall, group_by, out),
    ]
    if any(r.get("curve") for r in results):
        written.append(_convergence_chart(plt, results, group_by, out))
    if name == "capacity":
        written.append(_capacity_chart(plt, overall, out))
    return written


def _save(plt, fig, out: Path, file: str) -> str:
    fig.tight_layout()
    fig.savefig(out / file, dpi=110)
    plt.close(fig)
    return file


def _quality_chart(plt, name, overall, group_by, out: Path) -> str:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for ax, metric in zip(axes, ("iou", "psnr"), strict=True):
        pts = [(r["wall_time_s"], r[metric]) for r in overall if r[metric] is not None]
        rows = [r for r in overall if r[metric] is not None]
        for r in rows:
            ax.errorbar(
                r["wall_time_s"], r[metric], yerr=r[metric + "_sd"] or 0, fmt="o", capsize=3
            )
            ax.annotate(_label(r, group_by), (r["wall_time_s"], r[metric]), fontsize=7)
        front = pareto_front(pts)
        if front:
            ax.plot(
                [pts[i][0] for i in front],
                [pts[i][1] for i in front],
                "k--",
                lw=1,
                label="Pareto front",
            )
            ax.legend(fontsize=8)
        ax.set_xlabel("wall time per run (s)")
        ax.set_ylabel({"iou": "mean IoU", "psnr": "mean PSNR (dB)"}[metric])
        ax.grid(alpha=0.3)
    fig.suptitle(f"{name}: quality against time (mean ± sd over runs)")
    return _save(plt, fig, out, "quality_vs_time.png")


def _failure_chart(plt, name, overall, group_by, out: Path) -> str:
    fig, ax = plt.subplots(figsize=(max(5, 0.8 * len(overall) + 2), 3.6))
    labels = [_label(r, group_by) for r in overall]
    rates = [r["failure_rate"] for r in overall]
    lo = [r["failure_rate"] - r["failure_ci"][0] for r in overall]
    hi = [r["failure_ci"][1] - r["failure_rate"] for r in overall]
    ax.bar(range(len(rates)), rates, yerr=[lo, hi], capsize=4, color="tab:red", alpha=0.7)
    ax.set_xticks(range(len(rates)), labels, rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1)
    ax.set_ylabel(f"failure rate (IoU < {FAILURE_IOU})")
    ax.set_title(f"{name}: failure rate with 95% Wilson intervals")
    return _save(plt, fig, out, "failure_rates.png")


def _convergence_chart(plt, results, group_by, out: Path) -> str:
    scenes = sorted({r["labels"]["scene"] for r in results})
    fig, axes = plt.subplots(1, len(scenes), figsize=(5 * len(scenes), 3.8), squeeze=False)
    for ax, scene in zip(axes[0], scenes, strict=True):
        groups: dict[str, list[list[dict]]] = {}
        for r in results:
            if r["labels"]["scene"] == scene and r.get("curve"):
                groups.setdefault(_label(r["labels"], group_by), []).append(r["curve"])
        for label, curves in groups.items():
            steps = sorted({p["step"] for c in curves for p in c})
            means = [
                statistics.fmean(p["iou"] for c in curves for p in c if p["step"] == s)
                for s in steps
            ]
            ax.plot(steps, means, marker="o", ms=3, label=label)
        ax.set_title(scene)
        ax.set_xlabel("step")
        ax.set_ylabel("mean IoU over seeds")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(plt, fig, out, "convergence.png")


def _capacity_chart(plt, overall, out: Path) -> str:
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for knob in sorted({r["knob"] for r in overall}):
        rows = sorted((r for r in overall if r["knob"] == knob), key=lambda r: r["parameters"])
        ax.plot([r["parameters"] for r in rows], [r["iou"] for r in rows], "o-", label=knob)
        for r in rows:
            ax.annotate(r["value"], (r["parameters"], r["iou"]), fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("parameters")
    ax.set_ylabel("mean IoU")
    ax.set_title("capacity: quality against model size")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(plt, fig, out, "capacity.png")


# --------------------------------------------------------------------------- gallery


def gallery_cameras(azimuths: Sequence[float] = (0.0, 180.0), resolution: int = 64):
    """The gallery's cameras: ``azimuths`` at elevation 15, distance 2.3, fovy 45."""
    import torch

    from warpnerf.cameras import Cameras

    azimuths = torch.tensor(list(azimuths), dtype=torch.float32)
    return Cameras(azimuths, 15.0, 2.3, 45.0, resolution=resolution)


def paste_views(canvas, images, x: int, y: int) -> None:
    """Paste ``images`` [n, H, W, 3] side by side into the PIL ``canvas`` at (x, y)."""
    import torch
    from PIL import Image

    strip = torch.cat(list(images.clamp(0, 1)), dim=1)  # [H, n*W, 3]
    pixels = (strip.numpy() * 255).round().astype("uint8")
    canvas.paste(Image.fromarray(pixels), (x, y))


def finished_views(out: Path, key: str, prior, cams):
    """The RGB [n, H, W, 3] of run ``key`` of experiment ``out`` (an alias's source run) at
    ``cams``; None when it has not finished or kept no checkpoint."""
    from warpnerf.runs import load_run

    folder = out / "runs" / key
    if not (folder / RESULT).exists():
        return None
    folder = out / "runs" / _read_result(folder).get("same_run_as", key)
    if not (folder / "checkpoint.pt").exists():
        return None
    return load_run(folder, prior).views().images(cams).rgb


def write_gallery(
    out: str | Path,
    *,
    seed: int | None = None,
    azimuths: Sequence[float] = (0.0, 180.0),
    resolution: int = 64,
    with_truth: bool = True,
) -> Path:
    """``gallery.png``: one row per group of the experiment (its ``group_by`` labels), one cell
    per scene holding seed ``seed``'s run (default: the plan's first seed) seen from
    ``azimuths`` (front and back by default: a second face shows in the back view), lit like
    the benchmark, and a first row of the ground truth. Only finished runs with a checkpoint
    are drawn; missing cells stay blank."""
    from PIL import Image, ImageDraw

    from warpnerf.catalogue import load_catalogue
    from warpnerf.evaluate import ground_truth
    from warpnerf.prior.interface import load_prior

    out = Path(out)
    plan_doc = json.loads((out / "plan.json").read_text())
    group_by = EXPERIMENTS[plan_doc["experiment"]][2]
    if seed is None:
        seed = plan_doc["runs"][0]["labels"]["seed"] if plan_doc["runs"] else 0
    runs = [r for r in plan_doc["runs"] if r["labels"]["seed"] == seed]
    scenes = list(dict.fromkeys(r["labels"]["scene"] for r in runs))
    rows = list(dict.fromkeys(_label(r["labels"], group_by) for r in runs))
    cams = gallery_cameras(azimuths, resolution)
    cell_w, cell_h, left, top = resolution * len(azimuths), resolution, 150, 16
    names = (["ground truth"] if with_truth else []) + rows
    canvas = Image.new("RGB", (left + cell_w * len(scenes), top + cell_h * len(names)), "white")
    draw = ImageDraw.Draw(canvas)
    for c, scene in enumerate(scenes):
        draw.text((left + c * cell_w + 2, 2), scene, fill="black")
        if with_truth:
            gt = ground_truth(load_catalogue().scene(scene), cams)
            paste_views(canvas, gt.rgb, left + c * cell_w, top)
    for r, name in enumerate(names):
        draw.text((2, top + r * cell_h + cell_h // 2 - 6), name, fill="black")
    prior = load_prior()
    offset = 1 if with_truth else 0
    for spec in runs:
        rgb = finished_views(out, spec["key"], prior, cams)
        if rgb is not None:
            row = rows.index(_label(spec["labels"], group_by)) + offset
            column = scenes.index(spec["labels"]["scene"])
            paste_views(canvas, rgb, left + column * cell_w, top + row * cell_h)
    path = out / "gallery.png"
    canvas.save(path)
    return path


# --------------------------------------------------------------------------- colour


def saturation(rgb, mask):
    """Mean HSV saturation ``(max - min) / max`` of ``rgb`` [..., 3] over ``mask`` [...] (bool);
    None when the mask is empty."""
    from warpnerf.evaluate import hsv_saturation

    return float(hsv_saturation(rgb)[mask].mean()) if bool(mask.any()) else None


def colour_report(out: str | Path) -> list[dict]:
    """Per finished DreamFusion run: the mean saturation of its albedo against the ground
    truth's, over the pixels that are foreground in both (the evaluation views); > 1 is more
    saturated than the truth (the thesis saw oversaturated Instant-NGP colours). Written to
    ``colour.json`` in ``out``; aliased runs are skipped."""
    from warpnerf.cameras import evaluation_cameras
    from warpnerf.catalogue import load_catalogue
    from warpnerf.evaluate import ground_truth
    from warpnerf.generation import GenerateConfig
    from warpnerf.prior.interface import load_prior
    from warpnerf.runs import load_run

    out = Path(out)
    plan_doc = json.loads((out / "plan.json").read_text())
    prior, cams, rows = load_prior(), evaluation_cameras(), []
    for spec in plan_doc["runs"]:
        folder = out / "runs" / spec["key"]
        if spec["config"].get("kind") == "fit":
            continue
        kind = GenerateConfig.from_dict(spec["config"]).method.kind
        if kind != "dreamfusion" or not (folder / RESULT).exists():
            continue
        if "same_run_as" in _read_result(folder) or not (folder / "checkpoint.pt").exists():
            continue
        views = load_run(folder, prior).views().images(cams)
        gt = ground_truth(load_catalogue().scene(spec["labels"]["scene"]), cams)
        both = (gt.opacity > 0.5) & (views.opacity > 0.5)
        op = views.opacity[..., None].clamp_min(1e-3)
        albedo = ((views.albedo - (1 - op)) / op).clamp(0, 1)  # un-composite from white
        ours, truth = saturation(albedo, both), saturation(gt.albedo, both)
        ratio = None if ours is None or not truth else ours / truth
        rows.append(
            {
                "key": spec["key"],
                "labels": spec["labels"],
                "saturation": ours,
                "truth_saturation": truth,
                "ratio": ratio,
            }
        )
    (out / "colour.json").write_text(json.dumps(rows, indent=1) + "\n")
    return rows
