"""The run-folder commands of the CLI: generate, render, evaluate, export, fit, view.

Every argument is checked, and the run folder read, before anything is written; files are
written atomically, so a failing command leaves what the user had as it was.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import re
from pathlib import Path

import numpy as np
import torch

from warpnerf.methods import METHODS
from warpnerf.trainer import BACKENDS, DEFAULT_BACKEND


def add_parsers(commands) -> None:
    """Add the sub-commands to the CLI's sub-parser collection."""
    gen = commands.add_parser("generate", help="text to 3D by score distillation (a run folder)")
    gen.add_argument("prompt", nargs="?", help='e.g. "a red cube" (omit with --resume)')
    gen.add_argument("--method", choices=METHODS, default="dreamfusion")
    gen.add_argument(
        "--backend",
        choices=BACKENDS,
        default=DEFAULT_BACKEND,
        help="NeRF representation: hash grid + occupancy grid (ngp), + proposal sampling "
        "(nerfacto), or TensoRF's vector-matrix factors (tensorf)",
    )
    gen.add_argument("--steps", type=int, help="optimizer steps (default: the config's)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--out", help="run folder (default runs/<prompt>-<method>-s<seed>)")
    gen.add_argument("--prior", help="diffusers prior folder (default: the embedded prior)")
    gen.add_argument("--t-schedule", help="max-t schedule: constant, constant:V, linear:END, ...")
    gen.add_argument(
        "--guidance",
        type=float,
        help="classifier-free guidance scale of SDS "
        "(default 10 for DreamFusion, 5 for Latent-NeRF)",
    )
    gen.add_argument(
        "--lr",
        type=float,
        help="Adam learning rate of the hash table or TensoRF factors "
        "(default 0.02 for DreamFusion on TensoRF, else 0.01)",
    )
    gen.add_argument(
        "--lr-decay", type=float, help="learning-rate factor over the run, exponential (0, 1]"
    )
    gen.add_argument(
        "--latent-opacity-gain",
        type=float,
        help="Latent-NeRF: exponent k of the VAE-calibrated blend 1 - (1 - A)^k (1: linear)",
    )
    gen.add_argument(
        "--latent-background",
        choices=("white", "encoded"),
        help="Latent-NeRF: the background latents, the white image's latent (white, the default) "
        "or the VAE's own around each render (encoded; docs/results.md section 7)",
    )
    gen.add_argument(
        "--encoded-from",
        type=float,
        help="Latent-NeRF with --latent-background encoded: fraction of the run over the white "
        "latent first (default 0)",
    )
    gen.add_argument(
        "--size-hold",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="Latent-NeRF on TensoRF: freeze the density once the object is as big as the "
        "prior's own samples of the prompt (default on there)",
    )
    gen.add_argument(
        "--lambda-entropy",
        type=float,
        help="weight of the opacity entropy regulariser "
        "(default 100 for DreamFusion on TensoRF, else 0.01)",
    )
    gen.add_argument(
        "--perp-neg",
        type=float,
        help="weight of view-negative Perp-Neg guidance against the Janus problem: back views "
        "take the front view as their negative (default 1 for DreamFusion, 0 for Latent-NeRF)",
    )
    gen.add_argument(
        "--entropy-ramp",
        type=float,
        help="fraction of the run over which the entropy weight rises from 0 (default 0)",
    )
    gen.add_argument("--batch", type=int, help="cameras per step")
    gen.add_argument("--resolution", type=int, help="DreamFusion render side")
    gen.add_argument("--resume", action="store_true", help="continue the run in --out")
    gen.add_argument("--overwrite", action="store_true", help="replace an existing run in --out")
    gen.add_argument("--quiet", action="store_true", help="no progress bar")
    gen.add_argument("--viewer", action="store_true", help="serve the web viewer while training")
    _viewer_arguments(gen)

    render = commands.add_parser("render", help="render a run from cameras in a JSON file")
    render.add_argument("run", help="run folder")
    render.add_argument("--cameras", required=True, help="JSON list of camera dicts")
    render.add_argument("--out", required=True, help=".npz to write (rgb, opacity)")
    render.add_argument("--shading", choices=("lit", "albedo"), default="lit")

    evaluate = commands.add_parser("evaluate", help="score a run against its ground truth")
    evaluate.add_argument("run", help="run folder")

    export = commands.add_parser("export", help="export a run's mesh (marching cubes)")
    export.add_argument("run", help="run folder")
    export.add_argument("--mesh", required=True, help="out.ply or out.obj")
    export.add_argument("--resolution", type=int, default=128, help="density grid side")
    export.add_argument("--threshold", type=float, help="density iso level (default 10)")

    fit = commands.add_parser("fit", help="fit the field directly to a catalogue scene")
    fit.add_argument("scene", help="catalogue scene id, e.g. cube")
    fit.add_argument("--out", help="run folder (default runs/fit-<scene>-s<seed>)")
    fit.add_argument("--steps", type=int)
    fit.add_argument("--seed", type=int, default=0)
    fit.add_argument(
        "--backend", choices=BACKENDS, default=DEFAULT_BACKEND, help="as generate's --backend"
    )
    fit.add_argument("--overwrite", action="store_true")
    fit.add_argument("--quiet", action="store_true")

    view = commands.add_parser("view", help="open a run in the web viewer (viser)")
    view.add_argument("run", help="run folder")
    _viewer_arguments(view)


def _viewer_arguments(parser) -> None:
    parser.add_argument("--port", type=int, default=8080, help="viewer port (default 8080)")
    parser.add_argument(
        "--host", default="127.0.0.1", help="viewer interface (default 127.0.0.1: this machine)"
    )


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-") or "run"


def _generate(args) -> int:
    from warpnerf.run import generate, read_config
    from warpnerf.trainer import GenerateConfig

    hook = None
    if args.viewer:  # checked before the run starts
        from warpnerf.viewer import TrainingViewer, ViewerConfig

        hook = TrainingViewer(ViewerConfig(host=args.host, port=args.port))
    elif args.port != 8080 or args.host != "127.0.0.1":
        raise ValueError("--port and --host need --viewer")

    if args.resume:
        if not args.out:
            raise ValueError("--resume needs --out, the run folder to continue")
        stored = read_config(Path(args.out))
        if args.prompt is not None and args.prompt != stored.prompt:
            raise ValueError(
                f"--resume: {args.out} is a run of {stored.prompt!r}, not {args.prompt!r}"
            )
        if hook is not None:
            hook.folder = Path(args.out)
        summary = generate(None, Path(args.out), resume=True, progress=not args.quiet, hook=hook)
    else:
        if args.prompt is None or not args.prompt.strip():
            raise ValueError("prompt must be a non-empty string (or pass --resume --out DIR)")
        options = {
            "method": args.method,
            "seed": args.seed,
            "prior": args.prior,
            "backend": args.backend,
        }
        for name, key in (
            ("steps", "steps"),
            ("t_schedule", "t_schedule"),
            ("guidance", "guidance_scale"),
            ("lr", "lr"),
            ("lr_decay", "lr_decay"),
            ("latent_opacity_gain", "latent_opacity_gain"),
            ("latent_background", "latent_background"),
            ("lambda_entropy", "lambda_entropy"),
            ("entropy_ramp", "entropy_ramp"),
            ("perp_neg", "perp_neg"),
            ("size_hold", "size_hold"),
            ("encoded_from", "encoded_from"),
            ("batch", "batch"),
            ("resolution", "resolution"),
        ):
            if getattr(args, name) is not None:
                options[key] = getattr(args, name)
        config = GenerateConfig(prompt=args.prompt, **options)
        out = Path(args.out or f"runs/{_slug(args.prompt)}-{args.method}-s{args.seed}")
        progress = not args.quiet
        if hook is not None:
            hook.folder = out
        summary = generate(config, out, overwrite=args.overwrite, progress=progress, hook=hook)
        args.out = str(out)
    metrics = summary.get("metrics") or {}
    line = f"wrote {args.out}: {summary['steps']} steps in {summary['wall_time_s']:.0f} s"
    if metrics:
        line += f", IoU {metrics['iou']:.3f}, PSNR {metrics['psnr']:.2f}"
    print(line, flush=True)
    if hook is not None and hook.viewer is not None:
        hook.viewer.finish_training()
        print(f"viewer still at {hook.viewer.url} (Ctrl-C to stop)", flush=True)
        hook.viewer.serve_forever()
        hook.viewer.close()
    return 0


def _view(args) -> int:
    from warpnerf.run import load_run
    from warpnerf.viewer import Viewer, ViewerConfig, read_metrics

    config = ViewerConfig(host=args.host, port=args.port)
    trainer = load_run(Path(args.run))
    viewer = Viewer(trainer, Path(args.run), config, training=False)
    records = [r for r in read_metrics(Path(args.run)) if "loss" in r]
    viewer.show_record(records[-1] if records else None)
    print(f"viewing {args.run} at {viewer.url} (Ctrl-C to stop)", flush=True)
    viewer.serve_forever()
    viewer.close()
    return 0


CAMERA_KEYS = ("azimuth", "elevation", "distance", "fovy", "resolution")


def read_cameras(path: str):
    """Cameras from a JSON list of {"azimuth", "elevation", "distance", "fovy", "resolution"}
    (degrees; all views one resolution). Errors name the entry and the key."""
    from warpnerf.cameras import Cameras

    try:
        data = json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"--cameras {path} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"--cameras {path} is not valid JSON: {err}") from None
    if not isinstance(data, list) or not data:
        raise ValueError(f"--cameras {path} must hold a non-empty JSON list of camera objects")
    for i, cam in enumerate(data):
        if not isinstance(cam, dict):
            raise ValueError(f"--cameras entry {i} must be an object with keys {CAMERA_KEYS}")
        missing = [k for k in CAMERA_KEYS if k not in cam]
        if missing:
            raise ValueError(f"--cameras entry {i} lacks {missing} (needs {CAMERA_KEYS})")
        for k in CAMERA_KEYS:
            value = cam[k]
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not math.isfinite(value)
            ):
                raise ValueError(f"--cameras entry {i}: {k} must be a finite number, got {value!r}")
        if cam["resolution"] != int(cam["resolution"]) or not 1 <= cam["resolution"] <= 1024:
            raise ValueError(f"--cameras entry {i}: resolution must be an integer in [1, 1024]")
    sides = {int(c["resolution"]) for c in data}
    if len(sides) > 1:
        raise ValueError(f"--cameras: all views must share one resolution, got {sorted(sides)}")
    columns = [torch.tensor([float(c[k]) for c in data]) for k in CAMERA_KEYS[:4]]
    return Cameras(*columns, resolution=sides.pop())


def _atomic_npz(path: Path, **arrays) -> None:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buffer.getvalue())
    os.replace(tmp, path)


def _render(args) -> int:
    from warpnerf.outputs import render_views
    from warpnerf.run import load_run

    out = Path(args.out)
    if out.suffix != ".npz":
        raise ValueError(f"--out must end in .npz, got {args.out}")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"--out: folder {out.parent} does not exist")
    cameras = read_cameras(args.cameras)
    trainer = load_run(Path(args.run))
    shading = "lambertian" if args.shading == "lit" else "albedo"
    if shading == "albedo" and trainer.config.method != "dreamfusion":
        raise ValueError("--shading albedo needs a dreamfusion run (a latent field has no albedo)")
    views = render_views(trainer, cameras, shading=shading)
    rgb = views.rgb if shading == "lambertian" else views.albedo
    _atomic_npz(
        out, rgb=rgb.numpy().astype(np.float32), opacity=views.opacity.numpy().astype(np.float32)
    )
    print(f"wrote {out}: {len(cameras)} views at {cameras.resolution}x{cameras.resolution}")
    return 0


def _evaluate(args) -> int:
    from warpnerf.outputs import evaluate_trainer
    from warpnerf.run import SUMMARY, load_run
    from warpnerf.trainer import atomic_write_text

    folder = Path(args.run)
    trainer = load_run(folder)
    result = evaluate_trainer(trainer)
    if result["metrics"] is None:
        raise ValueError(f"{trainer.config.prompt!r} is not a catalogue prompt: no ground truth")
    path = folder / SUMMARY
    summary = json.loads(path.read_text()) if path.exists() else {}
    summary.update(result)
    atomic_write_text(path, json.dumps(summary, indent=2) + "\n")
    m = result["metrics"]
    janus = "n/a" if m["janus"] is None else f"{m['janus']:.2f}"
    print(
        f"{folder}: IoU {m['iou']:.3f}  PSNR {m['psnr']:.2f}  floater {m['floater']:.3f}  "
        f"Janus {janus}  (written to {path})"
    )
    return 0


def _export(args) -> int:
    from warpnerf.outputs import MESH_THRESHOLD, write_mesh
    from warpnerf.run import load_run

    mesh = Path(args.mesh)
    if mesh.suffix.lower() not in (".ply", ".obj"):
        raise ValueError(f"--mesh must end in .ply or .obj, got {args.mesh}")
    if not 8 <= args.resolution <= 512:
        raise ValueError(f"--resolution must be in [8, 512], got {args.resolution}")
    threshold = MESH_THRESHOLD if args.threshold is None else args.threshold
    if not (math.isfinite(threshold) and threshold > 0):
        raise ValueError(f"--threshold must be a positive number, got {threshold}")
    trainer = load_run(Path(args.run))
    write_mesh(trainer, mesh, resolution=args.resolution, threshold=threshold)
    print(f"wrote {mesh}")
    return 0


def _fit(args) -> int:
    from warpnerf.fit import FitConfig, fit

    options = {"scene_id": args.scene, "seed": args.seed, "backend": args.backend}
    if args.steps is not None:
        options["steps"] = args.steps
    config = FitConfig(**options)
    out = Path(args.out or f"runs/fit-{_slug(args.scene)}-s{args.seed}")
    summary = fit(config, out, overwrite=args.overwrite, progress=not args.quiet)
    m = summary.get("metrics") or {}
    print(
        f"wrote {out}: IoU {m.get('iou', float('nan')):.3f}, PSNR {m.get('psnr', float('nan')):.2f}"
    )
    return 0


HANDLERS = {
    "generate": _generate,
    "render": _render,
    "evaluate": _evaluate,
    "export": _export,
    "fit": _fit,
    "view": _view,
}


def run(args: argparse.Namespace) -> int | None:
    """Run a run-folder command; None when ``args.command`` is not one of them."""
    handler = HANDLERS.get(args.command)
    return None if handler is None else handler(args)
