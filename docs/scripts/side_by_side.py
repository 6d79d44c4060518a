"""Default runs of two versions of the package, one at a time, and their wall-time table.

    git archive REV warpnerf | tar -x -C /tmp/old      # the version to compare against
    python docs/scripts/side_by_side.py --old /tmp/old --out DIR [--seed 1000] [PROMPT ...]

For each prompt and method it runs ``warpnerf generate PROMPT --method M --seed S --quiet``
with the old package first on ``PYTHONPATH`` and then with this checkout's, timing each command
from start to exit, and prints the markdown table of issue 22's comparison (wall, steps, IoU,
wall ratio). Runs already in ``DIR`` are kept and only tabulated again, so an interrupted
comparison resumes. Run it on an idle machine: the two sides are compared by their wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

METHODS = ("dreamfusion", "latent-nerf")
LABELS = {"dreamfusion": "DreamFusion", "latent-nerf": "Latent-NeRF"}
PRIMITIVES = ("a red cube", "a blue sphere", "a green cylinder", "a yellow cone", "a purple torus")
HERE = Path(__file__).resolve().parents[2]


def run_dir(out: Path, side: str, method: str, prompt: str, seed: int) -> Path:
    return out / f"{side}-{method}-{prompt.replace(' ', '-')}-{seed}"


def run_once(package: Path, folder: Path, prompt: str, method: str, seed: int) -> None:
    """One ``generate`` with ``package`` first on the path; its wall seconds into wall.json."""
    if (folder / "wall.json").exists():
        return
    if folder.exists():
        raise SystemExit(f"--out: {folder} holds an unfinished run; remove it to run it again")
    env = {**os.environ, "PYTHONPATH": str(package)}
    launch = "import sys; from warpnerf.cli import main; sys.exit(main())"
    cmd = [sys.executable, "-c", launch, "generate", prompt, "--method", method]
    cmd += ["--seed", str(seed), "--out", str(folder), "--quiet"]
    start = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - start
    (folder / "wall.json").write_text(json.dumps({"wall_s": wall, "command": cmd}) + "\n")


def row(out: Path, prompt: str, method: str, seed: int) -> str:
    cells, walls = [], []
    for side in ("old", "new"):
        folder = run_dir(out, side, method, prompt, seed)
        wall = json.loads((folder / "wall.json").read_text())["wall_s"]
        summary = json.loads((folder / "summary.json").read_text())
        cells.append(f"{wall:.0f} s, {summary['steps']}, {summary['metrics']['iou']:.3f}")
        walls.append(wall)
    return f"| {prompt} | {LABELS[method]} | {cells[0]} | {cells[1]} | {walls[1] / walls[0]:.2f}x |"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--old", type=Path, required=True, help="folder holding the old warpnerf/")
    parser.add_argument("--out", type=Path, required=True, help="folder of the runs")
    parser.add_argument("--seed", type=int, default=1000, help="seed of every run")
    parser.add_argument("prompts", nargs="*", default=list(PRIMITIVES), help="catalogue prompts")
    args = parser.parse_args(argv)
    if not (args.old / "warpnerf" / "__init__.py").exists():
        parser.error(f"--old: {args.old} holds no warpnerf package")
    args.out.mkdir(parents=True, exist_ok=True)
    for prompt in args.prompts:
        for method in METHODS:
            for side, package in (("old", args.old), ("new", HERE)):
                folder = run_dir(args.out, side, method, prompt, args.seed)
                run_once(package, folder, prompt, method, args.seed)
    print("| prompt | method | old: wall, steps, IoU | new: wall, steps, IoU | wall ratio |")
    print("|---|---|---|---|---|")
    for prompt in args.prompts:
        for method in METHODS:
            print(row(args.out, prompt, method, args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
