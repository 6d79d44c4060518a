"""The README's generation table from a `warpnerf experiments convergence` folder: each prompt
and method scored where the default early stop ends the run, with its training minutes.

    python docs/scripts/stop_table.py DIR

A stopped run is the prefix of the full one, so its IoU and PSNR are the full run's curve at
the stop step, and its training time is the full run's ``train_time_s`` times the share of
the steps it keeps (the curve's scoring is not training and is not counted).
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

from warpnerf.catalogue import load_catalogue
from warpnerf.stop_tuning import default_criterion, load_runs, stop_step

METHODS = ("dreamfusion", "latent-nerf")


def rows(folder: Path) -> dict[tuple[str, str], dict]:
    """{(method, prompt): {"iou", "psnr", "steps", "minutes"}} at the default stop."""
    results = {r["key"]: r for r in json.loads((folder / "results.json").read_text())}
    criterion, out = default_criterion(), {}
    for run in load_runs([folder]):
        result = results[run["key"]]
        step = stop_step(run, criterion)
        point = run["points"].get(step, run["points"][run["steps"]])
        minutes = result["train_time_s"] * step / run["steps"] / 60.0
        out[(result["method"], result["prompt"])] = {
            "iou": point["iou"], "psnr": point["psnr"], "steps": step, "minutes": minutes,
        }  # fmt: skip
    return out


def main(argv: list[str]) -> int:
    table = rows(Path(argv[0]))
    head = " | ".join(f"{m} IoU | PSNR | steps | min" for m in ("DreamFusion", "Latent-NeRF"))
    print(f"| prompt | {head} |\n|---|" + "---|" * 8)
    for prompt in load_catalogue().prompts:
        cells = []
        for method in METHODS:
            r = table[(method, prompt)]
            cells.append(f"{r['iou']:.3f} | {r['psnr']:.2f} | {r['steps']} | {r['minutes']:.1f}")
        print(f"| {prompt} | {' | '.join(cells)} |")
    for method in METHODS:
        values = [r for (m, _), r in table.items() if m == method]
        mean = {k: statistics.fmean(r[k] for r in values) for k in ("iou", "psnr", "minutes")}
        print(f"\n{method}: mean IoU {mean['iou']:.3f}, PSNR {mean['psnr']:.2f}, "
              f"{mean['minutes']:.1f} min of training per object")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
