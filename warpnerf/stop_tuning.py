"""Choose the early stop's criterion by replaying finished runs (``warpnerf.early_stop``).

A ``warpnerf experiments convergence`` folder holds full runs whose metrics.jsonl logged the
occupied fraction at every check step (``occupied``) and whose result.json holds their IoU
against the ground truth every 50 steps (``curve``). A stopped run is exactly the prefix of its
full run, so for any criterion (window, tolerance, patience, min_fraction) the step it would stop
at, and the IoU it would end with, can be read off these runs without training again.

    python -m warpnerf.stop_tuning DIR [DIR ...]            # choose (tuning seeds)
    python -m warpnerf.stop_tuning --default DIR [DIR ...]  # the default on other runs
    python -m warpnerf.stop_tuning --signal occupied DIR    # replay another logged signal

The first prints every criterion's mean and worst IoU change against the full runs and the share
of steps saved, and the criterion chosen: the most steps saved with a mean IoU loss of at most
``MEAN_LOSS`` and no run losing more than ``WORST_LOSS``. The second prints the default
criterion's outcome per run and over all (the check on evaluation seeds).
"""

from __future__ import annotations

import itertools
import json
import statistics
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

from warpnerf.early_stop import SIGNAL, StopConfig, relative_change

MEAN_LOSS = 0.005
WORST_LOSS = 0.02
WINDOWS = (100, 200, 300)
TOLERANCES = (0.005, 0.01, 0.02, 0.03, 0.05)
PATIENCES = (1, 2, 3)
MIN_FRACTIONS = (0.25, 0.4, 0.5)


@dataclass(frozen=True)
class Criterion:
    window: int
    tolerance: float
    patience: int
    min_fraction: float


def load_runs(folders: list[Path], signal: str = SIGNAL) -> list[dict]:
    """Per finished run: its key, steps, {logged step: the signal} (as "occupied"), {step: IoU}
    and {step: every metric of the curve}.

    Raises:
        ValueError: a run that never logged ``signal`` (recorded before it existed).
    """
    runs = []
    for folder in folders:
        for result_path in sorted(Path(folder).glob("runs/*/result.json")):
            result = json.loads(result_path.read_text())
            rows = [json.loads(line) for line in (result_path.parent / "metrics.jsonl").open()]
            occupied = {r["step"]: r[signal] for r in rows if signal in r}
            if not occupied:
                raise ValueError(
                    f"{result_path.parent} logged no {signal!r}: replay it with --signal occupied"
                )
            curve = {p["step"]: p["iou"] for p in result["curve"]}
            runs.append(
                {
                    "key": result["key"],
                    "steps": result["steps"],
                    "occupied": occupied,
                    "curve": curve,
                    "points": {p["step"]: p for p in result["curve"]},
                }
            )
    return runs


def stop_step(run: dict, c: Criterion, every: int = StopConfig.every) -> int:
    """The step ``c`` stops ``run`` at (its last step if it never does), as the hook checks."""
    calm = 0
    for step in range(every, run["steps"] + 1, every):
        now, before = run["occupied"].get(step), run["occupied"].get(step - c.window)
        if now is None or before is None:
            continue
        calm = calm + 1 if relative_change(now, before) < c.tolerance else 0
        if calm >= c.patience and step >= c.min_fraction * run["steps"]:
            return step
    return run["steps"]


def outcome(run: dict, c: Criterion) -> tuple[int, float]:
    """The stop step and the IoU change against the full run."""
    step = stop_step(run, c)
    final = run["curve"][run["steps"]]
    return step, run["curve"].get(step, final) - final


def replay(runs: list[dict], c: Criterion) -> dict:
    """A criterion's outcome over ``runs``: mean and worst IoU change, share of steps saved."""
    deltas, saved = [], []
    for run in runs:
        step, delta = outcome(run, c)
        deltas.append(delta)
        saved.append(1.0 - step / run["steps"])
    return {
        **asdict(c),
        "mean_delta": statistics.fmean(deltas),
        "worst_delta": min(deltas),
        "saved": statistics.fmean(saved),
    }


def choose(runs: list[dict]) -> tuple[dict | None, list[dict]]:
    """The chosen criterion (module docstring) and every criterion's outcome."""
    grid = itertools.product(WINDOWS, TOLERANCES, PATIENCES, MIN_FRACTIONS)
    rows = [replay(runs, Criterion(*c)) for c in grid]
    good = [r for r in rows if r["mean_delta"] >= -MEAN_LOSS and r["worst_delta"] >= -WORST_LOSS]
    return (max(good, key=lambda r: (r["saved"], r["mean_delta"])) if good else None), rows


def default_criterion() -> Criterion:
    d = StopConfig()
    return Criterion(d.window, d.tolerance, d.patience, d.min_fraction)


def _print_default(runs: list[dict]) -> None:
    """The default criterion per run as a markdown table (IoU and PSNR at the stop against the
    full run) and its outcome over all."""
    c = default_criterion()
    print(f"{len(runs)} runs; default criterion {json.dumps(asdict(c))}\n")
    print("| run | stops at | IoU full → stopped | PSNR full → stopped |")
    print("|---|---|---|---|")
    for run in runs:
        step = stop_step(run, c)
        full = run["points"][run["steps"]]
        stopped = run["points"].get(step, full)
        print(
            f"| {run['key']} | {step} / {run['steps']} | {full['iou']:.3f} → "
            f"{stopped['iou']:.3f} | {full['psnr']:.2f} → {stopped['psnr']:.2f} |"
        )
    print("\nover all:", json.dumps(replay(runs, c)))


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    check_default = "--default" in args
    signal = SIGNAL
    if "--signal" in args:
        at = args.index("--signal")
        if at + 1 >= len(args):
            print("--signal needs a logged field's name (e.g. occupied)", file=sys.stderr)
            return 2
        signal = args.pop(at + 1)
        args.pop(at)
    try:
        runs = load_runs([Path(a) for a in args if a != "--default"], signal)
    except ValueError as err:
        print(err, file=sys.stderr)
        return 2
    if not runs:
        print("no finished runs with a curve", file=sys.stderr)
        return 2
    if check_default:
        _print_default(runs)
        return 0
    best, rows = choose(runs)
    print(f"{len(runs)} runs; criterion: mean / worst IoU change, share of steps saved")
    for r in rows:
        print(
            f"  window {r['window']:<4} tol {r['tolerance']:<6g} patience {r['patience']} "
            f"min {r['min_fraction']:<4g}: {r['mean_delta']:+.4f} / {r['worst_delta']:+.4f}, "
            f"saved {r['saved']:.2f}"
        )
    print("chosen:", json.dumps(best))
    return 0


if __name__ == "__main__":
    sys.exit(main())
