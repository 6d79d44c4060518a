"""The score-distillation variants compared: the experiment ``distillation``.

The plan: every variant of ``distillation.DISTILLATIONS`` x both methods x the prompts x the
seeds on the default representation, each method at its defaults but for the variant (at its
own options' defaults, with the method's guidance and weighting); the method's default
variant's runs are the method's defaults unchanged. Then the direct fit of the default
representation to every prompt on the plan's first seed: the ceiling on the charts.

Every run is labelled ``method`` ("fit" for a fit), ``representation``, ``distillation`` (None
for a fit), ``scene``, ``seed`` and ``defaults``. The report (``report``) writes
``distillation.md``: per method one row per variant (``answers.cell``: IoU, PSNR, saturation
ratio, failure and Janus rates, floaters, wall time) and every variant paired against the
method's default on the same (prompt, seed) pairs; ``results.json``; and
``distillation_quality_vs_time.png``: IoU, PSNR and saturation ratio against wall time per
method, with the Pareto front and the fit's mean as the ceiling. ``--gallery`` adds
``gallery.png``: front and back views of every variant per prompt beside the truth.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

from warpnerf import (
    _checks,
    answers,
    distillation,
    experiments,
    methods,
    representations,
    stats,
)
from warpnerf.experiments import Plan, RunSpec

#: The metrics charted against wall time: (key, axis label). Saturation's best is 1, not the top.
CHARTED = (("iou", "mean IoU"), ("psnr", "mean PSNR (dB)"), ("saturation", "saturation ratio"))


def default_variant(method: str) -> str:
    """The ``--distillation`` name of ``method``'s defaults."""
    config = experiments._config("cube", method, 0, None, representations.DEFAULT)
    return type(config.distillation).kind


def _generation(plan: Plan, scene: str, method: str, variant: str, seed: int) -> RunSpec:
    """The run of ``method`` at its defaults on the default representation, with ``variant``
    (at its options' defaults) unless that is already the method's."""
    rep = representations.DEFAULT
    defaults = variant == default_variant(method)
    change = {} if defaults else {("distillation",): distillation.CONFIGS[variant]()}
    config = experiments._config(scene, method, seed, plan.steps, rep, change)
    labels = {
        "method": method,
        "representation": rep,
        "distillation": variant,
        "scene": scene,
        "seed": seed,
        "defaults": defaults,
    }
    key = f"{method}-{variant}-{scene}-s{seed}"
    return RunSpec(key, labels, config.to_dict(), plan.eval_every)


def _fit(plan: Plan, scene: str, seed: int) -> RunSpec:
    rep = representations.DEFAULT
    spec = answers.fit_spec(plan, scene, rep, seed)
    return RunSpec(spec.key, {**spec.labels, "distillation": None}, spec.config)


def distillation_runs(plan: Plan) -> list[RunSpec]:
    """The plan (module docstring), seed-major; the fits come after the first seed's runs."""
    specs = []
    for i, seed in enumerate(plan.seed_list):
        for scene in plan.scenes:
            for method in methods.CONFIGS:
                specs += [
                    _generation(plan, scene, method, variant, seed)
                    for variant in distillation.DISTILLATIONS
                ]
        if i == 0:
            specs += [_fit(plan, scene, seed) for scene in plan.scenes]
    return specs


# --------------------------------------------------------------------------- the report


def variant_cells(results: Sequence[dict], method: str) -> dict[str, list[dict]]:
    """{variant: its runs} of ``method``, in ``DISTILLATIONS`` order."""
    cells = {name: [] for name in distillation.DISTILLATIONS}
    for r in results:
        if r["labels"]["method"] == method:
            cells.setdefault(r["labels"]["distillation"], []).append(r)
    return {k: v for k, v in cells.items() if v}


def markdown(results: Sequence[dict]) -> str:
    """``distillation.md`` (module docstring)."""
    text = [
        f"# Score-distillation variants: {len(results)} runs\n\n",
        answers.seeds_line(results) + "\n\n",
        answers.HOW_TO_READ,
        "Saturation: the renders' mean HSV saturation over the truth's on the pixels both "
        "cover (1 is the truth's; `warpnerf.evaluate`).\n",
    ]
    for method in methods.CONFIGS:
        cells = variant_cells(results, method)
        if cells:
            title = f"{method} on {representations.DEFAULT}"
            text += answers.section(title, cells, "distillation", default_variant(method))
    text += answers.fit_section(results)
    return "".join(text)


def _ceiling(results: Sequence[dict], metric: str) -> float | None:
    fits = [r["metrics"].get(metric) for r in results if r["labels"]["method"] == answers.FIT]
    interval = stats.mean_ci(fits)
    return None if interval is None else interval.estimate


def _chart(plt, results: Sequence[dict], out: Path) -> str | None:
    names = [m for m in methods.CONFIGS if variant_cells(results, m)]
    if not names:
        return None
    fig, axes = plt.subplots(
        len(CHARTED), len(names), figsize=(6 * len(names), 3.6 * len(CHARTED)), squeeze=False
    )
    for column, method in enumerate(names):
        cells = {k: answers.cell(v) for k, v in variant_cells(results, method).items()}
        for row, (metric, label) in enumerate(CHARTED):
            ax, points = axes[row][column], []
            for name, c in cells.items():
                value, time = c[metric], c["wall_time_s"]
                if value is None or time is None:
                    continue
                y = value.estimate
                err = [[y - (value.low if value.low is not None else y)]]
                err.append([(value.high if value.high is not None else y) - y])
                ax.errorbar(time.estimate, y, yerr=err, fmt="o", capsize=3)
                ax.annotate(name, (time.estimate, y), fontsize=8)
                points.append((time.estimate, y))
            if metric != "saturation":  # its best is 1, not the top: no front
                _front(ax, points)
            ceiling = _ceiling(results, metric)
            if ceiling is not None:
                name = "fit" if metric == "saturation" else "fit (ceiling)"
                ax.axhline(ceiling, color="tab:green", ls=":", label=name)
            if metric == "saturation":
                ax.axhline(1.0, color="grey", lw=0.8, label="truth")
            ax.set(title=f"{method}", xlabel="mean wall time per run (s)", ylabel=label)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    return experiments._save(plt, fig, out, "distillation_quality_vs_time.png")


def _front(ax, points: list[tuple[float, float]]) -> None:
    """The Pareto front of ``points`` (time: lower is better, score: higher is better)."""
    front = experiments.pareto_front(points)
    if len(front) < 2:
        return
    xs, ys = zip(*(points[i] for i in front), strict=True)
    ax.plot(xs, ys, "k--", lw=1, label="Pareto front")


def report(results: Sequence[dict], out: str | Path) -> dict:
    """``results.json``, ``distillation.md`` and the chart in ``out``; returns {"charts": the
    files written}."""
    matplotlib = _checks.require("matplotlib", "experiments")
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out)
    (out / "results.json").write_text(json.dumps(list(results), indent=1) + "\n")
    (out / "distillation.md").write_text(markdown(results))
    chart = _chart(plt, results, out)
    return {"charts": [chart] if chart else []}
