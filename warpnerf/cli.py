"""The `warpnerf` command line. Each sub-command lives in its own module, imported on use.

Errors a user can fix (bad arguments, missing files) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


class UsageError(Exception):
    """An error in what the user asked for: printed as one line, exit status 2."""


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="warpnerf",
        description="Text-to-3D by score distillation on Warp kernels that run on the CPU.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    bench = commands.add_parser("bench", help="benchmarks (medians of repeated runs)")
    bench_targets = bench.add_subparsers(dest="target", required=True, metavar="TARGET")
    kernels = bench_targets.add_parser(
        "kernels", help="hash encoding, march + composite: Warp vs torch twins and peers"
    )
    kernels.add_argument("--json", action="store_true", help="print one JSON object")
    kernels.add_argument(
        "--repeats", type=int, default=7, help="timed repetitions per case (median reported)"
    )
    kernels.add_argument(
        "--quick", action="store_true", help="small sizes, 3 repeats: checks the harness only"
    )

    catalogue = commands.add_parser(
        "catalogue", help="render the ground-truth catalogue into one PNG grid"
    )
    catalogue.add_argument("--out", required=True, help="PNG file to write")
    catalogue.add_argument("--resolution", type=int, default=96, help="pixels per view side")
    return parser


def _run(args: argparse.Namespace) -> int:
    if args.command == "bench" and args.target == "kernels":
        from warpnerf.bench.kernels import main as bench_kernels

        return bench_kernels(repeats=args.repeats, quick=args.quick, as_json=args.json)
    if args.command == "catalogue":
        from warpnerf.catalogue_png import write_catalogue_png

        if args.resolution < 8:
            raise UsageError(f"--resolution must be >= 8, got {args.resolution}")
        write_catalogue_png(args.out, resolution=args.resolution)
        print(f"wrote {args.out}")
        return 0
    raise UsageError(f"unknown command {args.command}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `warpnerf` console script."""
    args = _build_parser().parse_args(argv)
    try:
        return _run(args)
    except (UsageError, ValueError, TypeError, FileNotFoundError) as err:
        print(f"warpnerf: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
