"""The thesis's questions answered on the finished system: the experiment ``answers``.

The plan is the union of three blocks, each run once (``unique``):

- representations: every registered representation x both methods x the prompts x the seeds,
  each pair at its defaults (``GenerateConfig.defaults``);
- max-t schedules: every ``experiments.SCHEDULES`` entry x both methods x the prompts x the
  seeds on the default representation. Its default-schedule cell is the representations block's
  default-representation cell (the same config): planned once, read by both comparisons;
- the direct fit (``warpnerf.fit``) of every representation to every prompt's ground truth,
  on the plan's first seed: the ceiling each generation result is read against.

Every run is labelled ``method`` ("fit" for a fit), ``representation``, ``schedule`` (the name
of its max-t schedule in ``SCHEDULES``; None for a fit), ``scene``, ``seed`` and ``defaults``
(the pair's defaults, unchanged). The report (``report``: ``answers.md``, ``results.json`` and
the pictures of ``answers_charts``) compares every representation with the default and every
schedule with constant 0.98 on the same (prompt, seed) pairs (``stats.paired``).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from warpnerf import experiments, methods, representations, sds, stats
from warpnerf.experiments import SCHEDULES, TUNING_SEEDS, Plan, RunSpec

FIT = "fit"
#: A run whose Janus score is at least this (2 of the 3 back views) shows its front behind.
JANUS_RUN = 0.5
#: The schedule every other is compared with.
BASELINE_SCHEDULE = "0.98"
#: The metrics compared pairwise: (key, name, digits).
COMPARED = (("iou", "IoU", 3), ("psnr", "PSNR", 2))

# --------------------------------------------------------------------------- the plan


def schedule_name(text: str) -> str:
    """The name in ``SCHEDULES`` of the max-t schedule ``text`` (its CLI form), or the text."""
    parsed = sds.parse_t_schedule(text)
    return next((n for n, t in SCHEDULES.items() if sds.parse_t_schedule(t) == parsed), text)


def _generation(plan: Plan, scene: str, method: str, rep: str, seed: int, schedule=None):
    """The run of ``method`` on ``rep`` at its defaults, or with the max-t schedule named
    ``schedule`` when that is not already the default."""
    config = experiments._config(scene, method, seed, plan.steps, rep)
    name = schedule_name(config.schedule.t_schedule)
    defaults = schedule is None or schedule == name
    if not defaults:
        change = {("schedule", "t_schedule"): SCHEDULES[schedule]}
        config, name = experiments._config(scene, method, seed, plan.steps, rep, change), schedule
    labels = {
        "method": method,
        "representation": rep,
        "schedule": name,
        "scene": scene,
        "seed": seed,
        "defaults": defaults,
    }
    key = f"{method}-{rep}-t{name.replace(':', '_')}-{scene}-s{seed}"
    return RunSpec(key, labels, config.to_dict(), plan.eval_every)


def _fit_config(scene: str, rep: str, seed: int, steps: int | None, overrides=None):
    """The fit's defaults for ``scene`` on ``rep`` at ``seed`` (and ``steps``), with
    ``overrides`` ({field path: value})."""
    from warpnerf.fit import FitConfig

    values = {("seed",): seed} | ({("steps",): steps} if steps is not None else {})
    return FitConfig.defaults(scene, rep, {**values, **(overrides or {})})


def fit_spec(plan: Plan, scene: str, rep: str, seed: int) -> RunSpec:
    """The direct fit of ``rep`` to ``scene``'s ground truth at ``seed`` (the fit's defaults)."""
    labels = {
        "method": FIT,
        "representation": rep,
        "schedule": None,
        "scene": scene,
        "seed": seed,
        "defaults": True,
    }
    config = _fit_config(scene, rep, seed, plan.steps)
    return RunSpec(f"fit-{rep}-{scene}-s{seed}", labels, config.to_dict())


def unique(specs: Sequence[RunSpec]) -> list[RunSpec]:
    """``specs`` without the ones whose config (and scoring) an earlier one already has."""
    seen, kept = set(), []
    for spec in specs:
        ident = json.dumps([spec.config, spec.eval_every], sort_keys=True)
        if ident not in seen:
            seen.add(ident)
            kept.append(spec)
    return kept


def answers_runs(plan: Plan) -> list[RunSpec]:
    """The plan (module docstring), seed-major; the fits come after the first seed's runs."""
    reps, specs = tuple(representations.CONFIGS), []
    for i, seed in enumerate(plan.seed_list):
        for scene in plan.scenes:
            for method in methods.CONFIGS:
                specs += [_generation(plan, scene, method, rep, seed) for rep in reps]
                specs += [
                    _generation(plan, scene, method, representations.DEFAULT, seed, name)
                    for name in SCHEDULES
                ]
        if i == 0:
            specs += [fit_spec(plan, scene, rep, seed) for scene in plan.scenes for rep in reps]
    return unique(specs)


# --------------------------------------------------------------------------- cells


def representation_cells(results: Sequence[dict], method: str) -> dict[str, list[dict]]:
    """{representation: its runs at the pair's defaults} of ``method``, in registry order."""
    cells = {rep: [] for rep in representations.CONFIGS}
    for r in results:
        if r["labels"]["method"] == method and r["labels"]["defaults"]:
            cells.setdefault(r["labels"]["representation"], []).append(r)
    return {k: v for k, v in cells.items() if v}


def schedule_cells(results: Sequence[dict], method: str) -> dict[str, list[dict]]:
    """{schedule: its runs on the default representation} of ``method``, in ``SCHEDULES``
    order."""
    cells = {name: [] for name in SCHEDULES}
    for r in results:
        labels = r["labels"]
        if labels["method"] == method and labels["representation"] == representations.DEFAULT:
            cells.setdefault(labels["schedule"], []).append(r)
    return {k: v for k, v in cells.items() if v}


def is_janus(result: dict) -> bool:
    janus = result["metrics"].get("janus")
    return janus is not None and janus >= JANUS_RUN


def cell(runs: Sequence[dict]) -> dict:
    """A cell's statistics: metric means with t intervals, failure and Janus rates with Wilson
    intervals (Janus over the runs of asymmetric prompts), and its mean costs."""

    def mean(key, metric=True):
        return stats.mean_ci((r["metrics"] if metric else r)[key] for r in runs)

    scored = [r for r in runs if r["metrics"].get("janus") is not None]
    return {
        "runs": len(runs),
        **{k: mean(k) for k in ("iou", "psnr", "floater")},
        "saturation": stats.mean_ci(r["metrics"].get("saturation") for r in runs),
        "failure": stats.proportion(sum(bool(r["failed"]) for r in runs), len(runs)),
        "janus": stats.proportion(sum(map(is_janus, scored)), len(scored)),
        **{k: mean(k, False) for k in ("wall_time_s", "s_per_step", "parameters")},
    }


def _pairs(runs: Sequence[dict], metric: str) -> dict:
    return {(r["labels"]["scene"], r["labels"]["seed"]): r["metrics"][metric] for r in runs}


def comparisons(cells: dict[str, list[dict]], baseline: str) -> list[tuple[str, str, object]]:
    """(option, metric, ``stats.Paired`` or None) of every option against ``baseline`` on the
    metrics of ``COMPARED``; none when the baseline has no runs."""
    if baseline not in cells:
        return []
    rows = []
    for option, runs in cells.items():
        if option != baseline:
            for metric, _, _ in COMPARED:
                base = _pairs(cells[baseline], metric)
                rows.append((option, metric, stats.paired(_pairs(runs, metric), base)))
    return rows


# --------------------------------------------------------------------------- the report


def seeds_line(runs: Sequence[dict]) -> str:
    """Which seeds a table was computed on; tuning seeds are flagged loudly."""
    seeds = sorted({r["labels"]["seed"] for r in runs})
    prompts = len({r["labels"]["scene"] for r in runs})
    if any(s in TUNING_SEEDS for s in seeds):
        return (
            f"**TUNING SEEDS {seeds}: these seeds chose the defaults; this table is not a "
            f"result.** {prompts} prompts."
        )
    return f"Computed on evaluation seeds {seeds}, {prompts} prompts."


def _ci(interval, digits: int = 3) -> str:
    if interval is None:
        return "–"
    if interval.low is None:
        return f"{interval.estimate:.{digits}f} (one run)"
    return f"{interval.estimate:.{digits}f} ({interval.low:.{digits}f}–{interval.high:.{digits}f})"


def _mean(interval, digits: int = 3, thousands: bool = False) -> str:
    if interval is None:
        return "–"
    return f"{interval.estimate:{',' if thousands else ''}.{digits}f}"


def _rate(interval) -> str:
    if interval is None:
        return "–"
    hits = round(interval.estimate * interval.n)
    return f"{hits}/{interval.n} ({interval.low:.2f}–{interval.high:.2f})"


def _table(head: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


CELL_HEAD = (
    "runs",
    "IoU (95% CI)",
    "PSNR (95% CI)",
    "failures (95% CI)",
    "Janus runs (95% CI)",
    "floater (95% CI)",
    "saturation (95% CI)",
    "wall s",
    "s/step",
    "parameters",
)


def _cell_row(name: str, runs: Sequence[dict]) -> list[str]:
    c = cell(runs)
    return [
        name,
        str(c["runs"]),
        _ci(c["iou"]),
        _ci(c["psnr"], 2),
        _rate(c["failure"]),
        _rate(c["janus"]),
        _ci(c["floater"]),
        _ci(c["saturation"], 2),
        _mean(c["wall_time_s"], 0),
        _mean(c["s_per_step"]),
        _mean(c["parameters"], 0, thousands=True),
    ]


def cells_table(cells: dict[str, list[dict]], what: str) -> str:
    """Markdown: one row per cell (``cell``)."""
    return _table((what, *CELL_HEAD), [_cell_row(str(k), v) for k, v in cells.items()])


def comparisons_table(cells: dict[str, list[dict]], baseline: str, what: str) -> str:
    """Markdown: every option against ``baseline``, paired on (prompt, seed)."""
    head = (
        what,
        "metric",
        "pairs",
        f"{what} − {baseline}: mean (95% bootstrap CI)",
        "higher / lower / tied",
        "sign test p",
        "verdict",
    )
    digits = {k: d for k, _, d in COMPARED}
    names = {k: n for k, n, _ in COMPARED}
    rows = []
    for option, metric, p in comparisons(cells, baseline):
        if p is None:
            rows.append([option, names[metric], "0", "–", "–", "–", "no common pairs"])
            continue
        d = digits[metric]
        diff = f"{p.mean:+.{d}f} ({p.low:+.{d}f} – {p.high:+.{d}f})"
        rows.append(
            [
                option,
                names[metric],
                str(p.n),
                diff,
                f"{p.wins} / {p.losses} / {p.ties}",
                f"{p.p:.3g}",
                p.verdict(option, baseline),
            ]
        )
    return _table(head, rows)


HOW_TO_READ = (
    "Means with their 95% Student-t interval over prompts × seeds (the runs taken as "
    "independent). Rates with their 95% Wilson interval: a failure is a run with IoU < "
    f"{experiments.FAILURE_IOU}, a Janus run one with a Janus score ≥ {JANUS_RUN} (two of the "
    "three back views look like the truth's front; asymmetric prompts only). Paired "
    "comparisons use the runs of the same prompt and seed: the mean difference with a 95% "
    f"percentile-bootstrap interval ({stats.RESAMPLES} resamples, seed {stats.BOOTSTRAP_SEED}) "
    "and the exact two-sided sign test (ties dropped). *Cannot tell apart*: the interval holds "
    f"0 and p ≥ {stats.ALPHA}.\n"
)


def section(title: str, cells: dict[str, list[dict]], what: str, baseline: str) -> list[str]:
    """A cells table and its paired comparisons against ``baseline``."""
    runs = [r for rs in cells.values() for r in rs]
    text = [f"\n## {title}\n\n", seeds_line(runs) + "\n\n", cells_table(cells, what)]
    text += [f"\n### Paired against {baseline}\n\n", seeds_line(runs) + "\n\n"]
    text.append(comparisons_table(cells, baseline, what))
    return text


def fit_section(results: Sequence[dict]) -> list[str]:
    """The fit ceiling: per representation over prompts, and per prompt."""
    fits = [r for r in results if r["labels"]["method"] == FIT]
    if not fits:
        return []
    cells = {
        rep: [r for r in fits if r["labels"]["representation"] == rep]
        for rep in dict.fromkeys(r["labels"]["representation"] for r in fits)
    }
    rows = []
    for rep, runs in cells.items():
        c = cell(runs)
        cost = [_mean(c["wall_time_s"], 0), _mean(c["parameters"], 0, thousands=True)]
        rows.append([rep, str(c["runs"]), _ci(c["iou"]), _ci(c["psnr"], 2), *cost])
    head = ("representation", "fits", "IoU (95% CI)", "PSNR (95% CI)", "wall s", "parameters")
    per_prompt = [
        {
            "representation": r["labels"]["representation"],
            "scene": r["labels"]["scene"],
            "iou": r["metrics"]["iou"],
        }
        for r in fits
    ]
    return [
        "\n## The fit ceiling (each representation fitted to the ground truth)\n\n",
        seeds_line(fits) + "\n\n",
        _table(head, rows),
        "\nIoU by prompt:\n\n",
        experiments.pivot_table(per_prompt, ("representation",)),
    ]


def markdown(results: Sequence[dict]) -> str:
    """``answers.md``: per method the representations and the schedules, each with its paired
    comparisons, then the fit ceiling (module docstring)."""
    seeds = seeds_line(results)
    text = [f"# The answers: {len(results)} runs\n\n", seeds + "\n\n", HOW_TO_READ]
    default = representations.DEFAULT
    for method in methods.CONFIGS:
        reps = representation_cells(results, method)
        if reps:
            title = f"Representations, {method} (each at its defaults)"
            text += section(title, reps, "representation", default)
        schedules = schedule_cells(results, method)
        if schedules:
            title = f"Max-t schedules, {method} on {default}"
            text += section(title, schedules, "schedule", BASELINE_SCHEDULE)
    text += fit_section(results)
    return "".join(text)


def report(results: Sequence[dict], out: str | Path) -> dict:
    """``results.json``, ``answers.md`` and the pictures (``answers_charts.write_charts``) of
    the answers experiment in ``out``; returns {"charts": the files written}."""
    from warpnerf import answers_charts

    out = Path(out)
    (out / "results.json").write_text(json.dumps(list(results), indent=1) + "\n")
    (out / "answers.md").write_text(markdown(results))
    return {"charts": answers_charts.write_charts(results, out)}
