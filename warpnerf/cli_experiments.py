"""``warpnerf experiments NAME --out DIR``: run (or resume) one of ``experiments.EXPERIMENTS``."""

from __future__ import annotations

import argparse

HELP = "the thesis's questions as run grids scored against ground truth (Ray tasks)"


def add_parser(commands) -> None:
    from warpnerf.experiments import EXPERIMENTS

    exp = commands.add_parser("experiments", help=HELP)
    exp.add_argument("name", choices=tuple(EXPERIMENTS), help="which experiment")
    exp.add_argument("--out", required=True, help="experiment folder (re-run to resume)")
    exp.add_argument("--seeds", type=int, help="seeds per cell (default: the experiment's)")
    exp.add_argument(
        "--split",
        choices=("evaluation", "tuning"),
        default="evaluation",
        help="the seeds: evaluation (1000 and up, the default: what tables report) or tuning "
        "(0-9: what defaults are chosen on)",
    )
    exp.add_argument("--steps", type=int, help="steps per run (default: the method's)")
    exp.add_argument("--scenes", help="comma-separated catalogue ids (default: the experiment's)")
    exp.add_argument(
        "--backends",
        help="comma-separated representations (convergence only; default: the default one)",
    )
    exp.add_argument("--eval-every", type=int, help="score every K steps (convergence curves)")
    exp.add_argument(
        "--executor",
        choices=("ray", "local", "inline"),
        default="ray",
        help="ray tasks (default), a local process pool, or inline in this process",
    )
    exp.add_argument("--address", help="Ray cluster address (default: start a local one)")
    exp.add_argument(
        "--workers", type=int, help="CPUs of the local Ray cluster (default: all) or pool size"
    )
    exp.add_argument("--cpus-per-task", type=int, default=1, help="CPUs and torch threads per run")
    exp.add_argument("--quiet", action="store_true", help="no progress bar")
    exp.add_argument(
        "--gallery",
        action="store_true",
        help="also draw gallery.png: each group x scene, front and back, the plan's first seed",
    )
    exp.add_argument(
        "--report-only",
        action="store_true",
        help="only (re)write the report of the runs finished so far; runs nothing",
    )


def _names(text: str | None) -> list[str] | None:
    """A comma-separated flag's names (None when the flag was not given)."""
    return None if text is None else [s.strip() for s in text.split(",") if s.strip()]


def run(args: argparse.Namespace) -> int:
    from warpnerf.experiments import OWN_REPORTS, report_finished, run_experiment, write_gallery

    if args.report_only:
        results, missing = report_finished(args.out)
        print(f"reported {len(results)} finished runs ({missing} not finished) in {args.out}")
        if args.gallery:
            print(f"wrote {write_gallery(args.out)}")
        return 0
    scenes, backends = _names(args.scenes), _names(args.backends)
    results = run_experiment(
        args.name,
        args.out,
        seeds=args.seeds,
        steps=args.steps,
        scenes=scenes,
        eval_every=args.eval_every,
        executor=args.executor,
        address=args.address,
        workers=args.workers,
        cpus_per_task=args.cpus_per_task,
        progress=not args.quiet,
        split=args.split,
        backends=backends,
    )
    file = OWN_REPORTS.get(args.name, ("table.md",))[0]
    print(f"{len(results)} runs; wrote {args.out}/{file}, results.json and charts")
    if args.gallery:
        print(f"wrote {write_gallery(args.out)}")
    return 0
