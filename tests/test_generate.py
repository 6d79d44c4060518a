"""Score distillation end to end: the oracle recovers the cube, smoke runs of both methods,
resume after a kill, the run-folder commands and their bad-input errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from warpnerf import cli
from warpnerf.cameras import CameraRanges
from warpnerf.field import FieldConfig
from warpnerf.methods import ShadingConfig
from warpnerf.ops.hash_encoding import HashGridConfig
from warpnerf.outputs import evaluate_trainer
from warpnerf.prior.interface import load_prior
from warpnerf.prior.oracle import OraclePrior
from warpnerf.run import RunError, generate, load_run
from warpnerf.trainer import GenerateConfig, Trainer

TINY_FIELD = FieldConfig(
    encoding=HashGridConfig(num_levels=4, log2_hashmap_size=12, max_resolution=64)
)
REPO = Path(__file__).resolve().parents[1]


def tiny_config(method: str, **kw) -> GenerateConfig:
    base = dict(
        prompt="a red cube",
        method=method,
        steps=6,
        batch=1,
        resolution=16,
        backend="ngp",  # the tiny hash grid (test_backends.py runs the other backends)
        field=TINY_FIELD,
        log_every=2,
        checkpoint_every=3,
    )
    base.update(kw)
    return GenerateConfig(**base)


@pytest.fixture(scope="module")
def prior():
    return load_prior()


@pytest.fixture(scope="module")
def tiny_runs(prior, tmp_path_factory):
    """One finished tiny run per method (shared by the command tests)."""
    root = tmp_path_factory.mktemp("runs")
    runs = {}
    for method in ("dreamfusion", "latent-nerf"):
        out = root / method
        summary = generate(tiny_config(method), out, progress=False, prior=prior)
        runs[method] = (out, summary)
    return runs


@pytest.mark.slow
def test_oracle_dreamfusion_recovers_the_cube(one_torch_thread):
    """Rendering, SDS and gradients together: an exact denoiser of ground-truth cube renders
    all around the object turns the initial blob (IoU ~0.79 against the cube: a sphere) into
    the cube (IoU >= 0.8 by the benchmark protocol). Measured 0.85 at 100 steps."""
    oracle = OraclePrior.from_catalogue(
        "a red cube", 0.0, 15.0, n_views=96, spread=180.0, resolution=32
    )
    field = FieldConfig(
        encoding=HashGridConfig(num_levels=8, log2_hashmap_size=14, max_resolution=128)
    )
    config = GenerateConfig(
        prompt="a red cube",
        backend="ngp",
        steps=100,
        resolution=32,
        guidance_scale=1.0,
        field=field,
        shading=ShadingConfig(warmup=1.0),
        lambda_orientation=0.0,
        lr=3e-2,
        t_schedule="linear:0.2",
        cameras=CameraRanges(elevation=(0.0, 30.0), distance=(2.3, 2.3), fovy=(45.0, 45.0)),
    )
    trainer = Trainer(config, oracle)
    before = evaluate_trainer(trainer)["metrics"]["iou"]
    for _ in range(config.steps):
        trainer.train_step()
    after = evaluate_trainer(trainer)["metrics"]
    assert before < 0.8
    assert after["iou"] >= 0.8, after["per_view"]["iou"]


@pytest.mark.parametrize("method", ["dreamfusion", "latent-nerf"])
def test_smoke_run_writes_the_run_folder(tiny_runs, method):
    out, summary = tiny_runs[method]
    for name in (
        "config.json",
        "checkpoint.pt",
        "metrics.jsonl",
        "turntable.gif",
        "mesh.ply",
        "summary.json",
    ):
        assert (out / name).is_file(), name
    assert summary["steps"] == 6 and summary["method"] == method
    assert summary["scene"] == "cube" and 0.0 <= summary["metrics"]["iou"] <= 1.0
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6]
    assert all(np.isfinite(r["loss"]) for r in rows)
    assert json.loads((out / "summary.json").read_text())["parameters"] > 0


def _killed_run(out: Path, config: GenerateConfig, kill_at_step: int) -> None:
    """Start the run in a subprocess and SIGKILL it once its checkpoint has reached
    ``kill_at_step`` (so the kill lands mid-run, between checkpoints)."""
    script = (
        "import sys, torch; torch.set_num_threads(int(sys.argv[3]));"
        "from warpnerf.run import generate; from warpnerf.trainer import GenerateConfig;"
        "import json; cfg = GenerateConfig.from_dict(json.loads(sys.argv[2]));"
        "generate(cfg, sys.argv[1], progress=False, artifacts=False)"
    )
    args = [
        sys.executable,
        "-c",
        script,
        str(out),
        json.dumps(config.to_dict()),
        str(torch.get_num_threads()),
    ]
    proc = subprocess.Popen(args, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            ckpt = out / "checkpoint.pt"
            if ckpt.exists():
                try:
                    step = torch.load(ckpt, weights_only=False)["step"]
                except Exception:  # caught mid-rename: try again
                    step = -1
                if step >= kill_at_step:
                    break
            time.sleep(0.05)
        assert proc.poll() is None, f"run ended before the kill: {proc.stderr.read()[-2000:]}"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()


@pytest.mark.slow
def test_resume_after_kill_ends_where_an_uninterrupted_run_ends(prior, tmp_path):
    config = tiny_config("latent-nerf", steps=12, checkpoint_every=4, log_every=2)
    reference = tmp_path / "reference"
    generate(config, reference, progress=False, prior=prior, artifacts=False)
    killed = tmp_path / "killed"
    _killed_run(killed, config, kill_at_step=4)
    state = torch.load(killed / "checkpoint.pt", weights_only=False)
    assert 4 <= state["step"] < 12
    generate(None, killed, resume=True, progress=False, prior=prior, artifacts=False)
    a, b = load_run(reference, prior), load_run(killed, prior)
    assert a.step == b.step == 12
    for (name, x), (_, y) in zip(
        a.field.state_dict().items(), b.field.state_dict().items(), strict=True
    ):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-6, msg=name)
    assert torch.equal(a.grid.mask, b.grid.mask)
    rows = lambda p: [json.loads(s)["step"] for s in (p / "metrics.jsonl").read_text().splitlines()]  # noqa: E731
    assert rows(killed) == rows(reference)


def test_existing_folder_is_never_overwritten(prior, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(RunError, match="--resume or --overwrite"):
        generate(tiny_config("latent-nerf"), out, progress=False, prior=prior)
    assert (out / "keep.txt").read_text() == "mine"
    with pytest.raises(RunError, match="cannot resume"):
        generate(None, out, resume=True, progress=False, prior=prior)


def _cli(argv, capsys) -> tuple[int, str]:
    code = cli.main(argv)
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["generate", ""], "prompt must be a non-empty string"),
        (["generate", "a flying teapot"], "the prior does not know: flying, teapot"),
        (["generate", "a red cube", "--steps", "0"], "steps must be in [1"),
        (["generate", "a red cube", "--method", "nerf"], "invalid choice: 'nerf'"),
        (["generate", "a red cube", "--t-schedule", "cosine"], "unknown t schedule"),
        (["generate", "a red cube", "--lr-decay", "2"], "lr_decay must be"),
        (["generate", "a red cube", "--latent-opacity-gain", "0.5"], "latent_opacity_gain must be"),
        (["generate", "a red cube", "--lr", "0"], "lr must be"),
        (["generate", "a red cube", "--lambda-entropy", "-1"], "lambda_entropy must be"),
        (["generate", "a red cube", "--perp-neg", "-1"], "perp_neg must be"),
        (["generate", "a red cube", "--entropy-ramp", "2"], "entropy_ramp must be"),
        (["generate", "a red cube", "--latent-background", "grey"], "invalid choice: 'grey'"),
    ],
)
def test_generate_bad_input_is_one_line_exit_2(argv, message, capsys, tmp_path):
    out = tmp_path / "never"
    code, err = _cli([*argv, "--out", str(out)], capsys)
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert not out.exists()


def test_generate_refuses_existing_run_without_flags(tiny_runs, capsys):
    out, _ = tiny_runs["latent-nerf"]
    before = (out / "checkpoint.pt").read_bytes()
    code, err = _cli(["generate", "a red cube", "--out", str(out)], capsys)
    assert code == 2 and "--resume or --overwrite" in err
    assert (out / "checkpoint.pt").read_bytes() == before


def _cams(path: Path, cams) -> Path:
    path.write_text(json.dumps(cams))
    return path


def test_render_command_writes_rgb_and_opacity(tiny_runs, tmp_path, capsys):
    out, _ = tiny_runs["dreamfusion"]
    cams = [
        {"azimuth": a, "elevation": 15, "distance": 2.3, "fovy": 45, "resolution": 32}
        for a in (0, 90, 180)
    ]
    npz = tmp_path / "r.npz"
    code, err = _cli(
        ["render", str(out), "--cameras", str(_cams(tmp_path / "c.json", cams)), "--out", str(npz)],
        capsys,
    )
    assert code == 0, err
    data = np.load(npz)
    assert data["rgb"].shape == (3, 32, 32, 3) and data["rgb"].dtype == np.float32
    assert data["opacity"].shape == (3, 32, 32)
    assert 0.0 <= data["rgb"].min() and data["rgb"].max() <= 1.0
    code, _ = _cli(
        [
            "render",
            str(out),
            "--cameras",
            str(tmp_path / "c.json"),
            "--out",
            str(npz),
            "--shading",
            "albedo",
        ],
        capsys,
    )
    assert code == 0


def test_render_latent_run_decodes_rgb(tiny_runs, tmp_path, capsys):
    out, _ = tiny_runs["latent-nerf"]
    cams = [{"azimuth": 0, "elevation": 15, "distance": 2.3, "fovy": 45, "resolution": 64}]
    npz = tmp_path / "r.npz"
    code, err = _cli(
        ["render", str(out), "--cameras", str(_cams(tmp_path / "c.json", cams)), "--out", str(npz)],
        capsys,
    )
    assert code == 0, err
    data = np.load(npz)
    assert data["rgb"].shape == (1, 64, 64, 3) and data["opacity"].shape == (1, 64, 64)


@pytest.mark.parametrize(
    "cams, message",
    [
        ("not json", "not valid JSON"),
        ([], "non-empty JSON list"),
        ([{"azimuth": 0, "elevation": 15, "distance": 2.3, "fovy": 45}], "lacks ['resolution']"),
        (
            [{"azimuth": "x", "elevation": 15, "distance": 2.3, "fovy": 45, "resolution": 8}],
            "azimuth must be a finite number",
        ),
        (
            [{"azimuth": 0, "elevation": 15, "distance": -1, "fovy": 45, "resolution": 8}],
            "distance must be in",
        ),
        (
            [
                {"azimuth": 0, "elevation": 15, "distance": 2, "fovy": 45, "resolution": 8},
                {"azimuth": 0, "elevation": 15, "distance": 2, "fovy": 45, "resolution": 16},
            ],
            "one resolution",
        ),
    ],
)
def test_render_bad_cameras_leave_the_output_alone(tiny_runs, tmp_path, capsys, cams, message):
    out, _ = tiny_runs["dreamfusion"]
    path = tmp_path / "c.json"
    path.write_text(cams if isinstance(cams, str) else json.dumps(cams))
    npz = tmp_path / "r.npz"
    npz.write_bytes(b"precious")
    code, err = _cli(["render", str(out), "--cameras", str(path), "--out", str(npz)], capsys)
    assert code == 2 and message in err and len(err.splitlines()) == 1, err
    assert npz.read_bytes() == b"precious"


def test_unreadable_checkpoint_is_one_line_error(tiny_runs, tmp_path, capsys):
    src, _ = tiny_runs["dreamfusion"]
    run = tmp_path / "broken"
    run.mkdir()
    (run / "config.json").write_text((src / "config.json").read_text())
    (run / "checkpoint.pt").write_bytes(b"\x00 not a checkpoint")
    for argv in (["evaluate", str(run)], ["export", str(run), "--mesh", str(tmp_path / "m.ply")]):
        code, err = _cli(argv, capsys)
        assert code == 2 and "cannot read checkpoint" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "m.ply").exists()


def test_evaluate_and_export_commands(tiny_runs, tmp_path, capsys):
    out, _ = tiny_runs["dreamfusion"]
    code, err = _cli(["evaluate", str(out)], capsys)
    assert code == 0, err
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["metrics"]) >= {"iou", "psnr", "floater", "janus"}
    for suffix in (".ply", ".obj"):
        code, err = _cli(["export", str(out), "--mesh", str(tmp_path / f"m{suffix}")], capsys)
        assert code == 0, err
    code, err = _cli(["export", str(out), "--mesh", str(tmp_path / "m.stl")], capsys)
    assert code == 2 and ".ply or .obj" in err


def test_lr_decay_scales_every_group_exponentially(prior, one_torch_thread):
    """lr(step) = lr * lr_decay ** (step / steps) in every Adam group, set before each step
    (so a resumed run, whose optimizer state holds the last lr, continues the same curve)."""
    config = tiny_config("latent-nerf", steps=4, lr_decay=0.1)
    trainer = Trainer(config, prior)
    base = [g["lr"] for g in trainer.optimizer.param_groups]
    assert base == [config.lr, config.lr_mlp]
    for step in range(config.steps):
        trainer.train_step()
        for group, lr in zip(trainer.optimizer.param_groups, base, strict=True):
            assert group["lr"] == pytest.approx(lr * 0.1 ** (step / 4), rel=1e-12)
    constant = Trainer(tiny_config("latent-nerf", steps=2), prior)
    constant.train_step()
    assert [g["lr"] for g in constant.optimizer.param_groups] == base
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="lr_decay"):
            tiny_config("latent-nerf", lr_decay=bad)
