"""The `warpnerf` command line. Each sub-command lives in its own module, imported on use.

Errors a user can fix (bad arguments, missing files) print one line and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from warpnerf import wait_policy
from warpnerf.cli_options import RUN_COMMANDS, UsageError


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``warpnerf <command>: error: ...``), exit status 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")


def _build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The CLI's parser; the run commands' generated options only when ``command`` is one of
    them (``warpnerf --help`` imports neither torch nor Warp)."""
    parser = _Parser(
        prog="warpnerf",
        description="Text-to-3D by score distillation on Warp kernels that run on the CPU.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_bench(commands)
    catalogue = commands.add_parser(
        "catalogue", help="render the ground-truth catalogue into one PNG grid"
    )
    catalogue.add_argument("--out", required=True, help="PNG file to write")
    catalogue.add_argument("--resolution", type=int, default=96, help="pixels per view side")

    # listed here for --help; its own parser (warpnerf.prior.train.main) reads its arguments
    commands.add_parser(
        "train-prior",
        help="train the embedded prior from scratch (resumable); --help lists its options",
    )

    _add_prior(commands)
    if command in RUN_COMMANDS:
        from warpnerf import cli_runs

        cli_runs.add_parsers(commands)
    else:
        for name, text in RUN_COMMANDS.items():
            commands.add_parser(name, help=text)
    from warpnerf import cli_experiments

    if command == "experiments":
        cli_experiments.add_parser(commands)
    else:
        commands.add_parser("experiments", help=cli_experiments.HELP)
    return parser


def _add_bench(commands) -> None:
    """``warpnerf bench kernels|step``."""
    bench = commands.add_parser("bench", help="benchmarks (medians of repeated runs)")
    bench_targets = bench.add_subparsers(dest="target", required=True, metavar="TARGET")
    kernels = bench_targets.add_parser(
        "kernels",
        help="hash encoding, march + composite, Gaussian rasteriser: Warp vs torch twins and peers",
    )
    kernels.add_argument("--json", action="store_true", help="print one JSON object")
    kernels.add_argument(
        "--repeats", type=int, default=7, help="timed repetitions per case (median reported)"
    )
    kernels.add_argument(
        "--quick", action="store_true", help="small sizes, 3 repeats: checks the harness only"
    )

    step = bench_targets.add_parser(
        "step", help="one generation step's time, phase by phase (a real run's defaults)"
    )
    step.add_argument("--prompt", default="a red cube", help="a catalogue prompt")
    step.add_argument("--method", default="dreamfusion", help="dreamfusion or latent-nerf")
    step.add_argument("--backend", default="tensorf", help="ngp, nerfacto, tensorf or gaussians")
    step.add_argument("--steps", type=int, default=30, help="timed steps (median reported)")
    step.add_argument("--warmup", type=int, default=10, help="untimed steps first")
    step.add_argument("--threads", type=int, help="torch threads (default: torch's setting)")
    step.add_argument("--json", action="store_true", help="print one JSON object")
    step.add_argument(
        "--busy", type=int, default=0, help="CPU-bound processes beside the run (default 0)"
    )
    step.add_argument(
        "--emulate-bf16",
        action="store_true",
        help="bf16 MLPs even on a CPU without bf16 units (to measure what emulation costs)",
    )


def _add_prior(commands) -> None:
    """``warpnerf prior sample|gate``."""
    prior = commands.add_parser("prior", help="the diffusion prior")
    prior_commands = prior.add_subparsers(dest="prior_command", required=True, metavar="ACTION")
    sample = prior_commands.add_parser("sample", help="DDIM samples of '<prompt>, <view> view'")
    sample.add_argument("--prompt", required=True, help='a catalogue prompt, e.g. "a frog"')
    sample.add_argument("--view", required=True, help="front, side, back or top")
    sample.add_argument("--n", type=int, default=16, help="number of samples")
    sample.add_argument("--seed", type=int, default=0)
    sample.add_argument("--out", required=True, help=".npz to write (a PNG grid beside it)")
    sample.add_argument("--guidance", type=float, help="CFG scale (default: the prior's)")
    sample.add_argument("--steps", type=int, default=50, help="DDIM steps")
    sample.add_argument("--prior", help="prior folder (default: the embedded prior)")
    gate = prior_commands.add_parser(
        "gate",
        help="the quality gate: a classifier trained on held-out ground truth reads DDIM samples "
        "of every prompt x view word (scene >= 0.9, view >= 0.8 in every cell)",
    )
    gate.add_argument("--out", required=True, help=".json to write (must not exist)")
    gate.add_argument("--prior", help="prior folder (default: the embedded prior)")
    gate.add_argument(
        "--classifier",
        help=".pt to reuse, or to save a freshly trained classifier to (10 minutes) when absent",
    )
    gate.add_argument("--guidance", type=float, help="CFG scale (default: the prior's)")
    gate.add_argument("--n", type=int, default=16, help="samples per cell")
    gate.add_argument("--seed", type=int, default=0)
    gate.add_argument("--steps", type=int, default=50, help="DDIM steps")


def _run(args: argparse.Namespace) -> int:
    from warpnerf import cli_runs

    code = cli_runs.run(args)
    if code is not None:
        return code
    if args.command == "bench" and args.target == "kernels":
        from warpnerf.bench.kernels import main as bench_kernels

        return bench_kernels(repeats=args.repeats, quick=args.quick, as_json=args.json)
    if args.command == "bench" and args.target == "step":
        from warpnerf.bench.busy import busy
        from warpnerf.bench.step import main as bench_step

        with busy(args.busy):
            return bench_step(
                as_json=args.json,
                prompt=args.prompt,
                method=args.method,
                backend=args.backend,
                steps=args.steps,
                warmup=args.warmup,
                threads=args.threads,
                emulate_bf16=args.emulate_bf16,
            )
    if args.command == "experiments":
        from warpnerf import cli_experiments

        return cli_experiments.run(args)
    if args.command == "catalogue":
        from warpnerf.catalogue_png import write_catalogue_png

        if args.resolution < 8:
            raise UsageError(f"--resolution must be >= 8, got {args.resolution}")
        write_catalogue_png(args.out, resolution=args.resolution)
        print(f"wrote {args.out}")
        return 0
    if args.command == "prior" and args.prior_command == "sample":
        from warpnerf.prior.sample import sample_command

        written = sample_command(
            args.prompt,
            args.view,
            args.n,
            args.seed,
            args.out,
            guidance=args.guidance,
            steps=args.steps,
            prior_path=args.prior,
        )
        print(f"wrote {written['npz']} and {written['png']}")
        return 0
    if args.command == "prior" and args.prior_command == "gate":
        from warpnerf.prior.classifier import gate_command, gate_lines

        result = gate_command(
            args.out,
            prior_path=args.prior,
            classifier=args.classifier,
            guidance=args.guidance,
            n_per_cell=args.n,
            seed=args.seed,
            steps=args.steps,
        )
        print("\n".join([*gate_lines(result), f"wrote {args.out}"]))
        return 0
    raise UsageError(f"unknown command {args.command}")


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `warpnerf` console script (exit codes: docs/reliability.md)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv[:1] == ["train-prior"]:
            wait_policy.choose()
            from warpnerf.prior.train import main as train_main

            return train_main(argv[1:])
        command = argv[0] if argv else None
        if command in RUN_COMMANDS:  # their parsers import torch: choose before
            wait_policy.choose()
        try:
            args = _build_parser(command).parse_args(argv)
        except SystemExit as exit_:  # --help (0) or a usage error (2), already printed
            return int(exit_.code or 0)
        if command in ("bench", "prior"):
            wait_policy.choose(planned_busy=getattr(args, "busy", 0))
        return _run(args)
    except BaseException as err:  # noqa: BLE001 (every way out is one line or a bug report)
        return _report(err, argv)


def _report(err: BaseException, argv: list[str]) -> int:
    """Print what stopped the command as one line (a traceback for a bug); its exit code."""
    from warpnerf.experiments import ExperimentIncomplete
    from warpnerf.loop import Diverged, Interrupted

    if isinstance(err, Interrupted):
        out = getattr(err, "out", None) or _flag_value(argv, "--out")
        again = f"; resume with: warpnerf generate --resume --out {out}" if out else ""
        _line(f"{err}{again}" if argv[:1] == ["generate"] else str(err))
        return err.exit_code
    if isinstance(err, Diverged):
        _line(str(err))
        return 3
    if isinstance(err, ExperimentIncomplete):
        _line(str(err))
        return 4
    if isinstance(err, KeyboardInterrupt):
        _line("interrupted")
        return 130
    if isinstance(err, OSError) and not isinstance(err, FileNotFoundError) and err.strerror:
        where = f": {err.filename}" if err.filename else ""
        _line(f"error: {err.strerror}{where}")
        return 2
    if isinstance(err, (UsageError, ValueError, TypeError, FileNotFoundError)):
        _line(f"error: {err}")
        return 2
    if isinstance(err, SystemExit):
        raise err
    import traceback

    traceback.print_exception(err)
    print("warpnerf: this is a bug, please report it with the traceback above", file=sys.stderr)
    return 1


def one_line(text) -> str:
    """``text`` on one line: every line break (newlines, vertical tabs, ...) a space."""
    return " ".join(str(text).splitlines())


def _line(text: str) -> None:
    print("warpnerf: " + one_line(text), file=sys.stderr, flush=True)


def _flag_value(argv: list[str], flag: str) -> str | None:
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    return None


if __name__ == "__main__":
    sys.exit(main())
