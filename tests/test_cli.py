"""The `warpnerf` command line: sub-commands run, and bad arguments give one line and status 2."""

import json
import subprocess
import sys

import pytest

from warpnerf.cli import main


def test_bench_kernels_quick_json(capsys):
    assert main(["bench", "kernels", "--quick", "--json", "--repeats", "1"]) == 0
    result = json.loads(capsys.readouterr().out)
    entry = result["hash_encoding"]["log2_T=12"]
    for key in ("warp_fwd_bwd_ms", "torch_fwd_bwd_ms", "speedup"):
        assert entry[key] > 0
    assert entry["speedup"] == pytest.approx(entry["torch_fwd_bwd_ms"] / entry["warp_fwd_bwd_ms"])
    march = result["march_composite"]
    assert march["samples"] > 0 and march["speedup"] > 0
    assert set(result["targets"]) >= {"march_composite_speedup"}


def test_catalogue_writes_a_png(tmp_path, capsys):
    out = tmp_path / "catalogue.png"
    assert main(["catalogue", "--out", str(out), "--resolution", "16"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert str(out) in capsys.readouterr().out


def test_bad_argument_is_one_line_and_status_2(tmp_path):
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "warpnerf.cli",
            "catalogue",
            "--out",
            str(tmp_path / "c.png"),
            "--resolution",
            "2",
        ],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2
    assert (
        run.stderr.strip().splitlines()[-1] == "warpnerf: error: --resolution must be >= 8, got 2"
    )
    assert not (tmp_path / "c.png").exists()


def test_bench_repeats_must_be_positive(capsys):
    assert main(["bench", "kernels", "--quick", "--repeats", "0"]) == 2
    assert "repeats must be >= 1" in capsys.readouterr().err


@pytest.mark.parametrize("backend", ["ngp", "tensorf"])
@pytest.mark.parametrize("method", ["dreamfusion", "latent-nerf"])
def test_bench_step_accounts_for_the_whole_step(capsys, method, backend):
    args = ["bench", "step", "--method", method, "--backend", backend, "--json"]
    args += ["--steps", "2", "--warmup", "1"]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    phases = result["phases_s_per_step"]
    must = {"march", "field", "composite", "sds", "backward", "optimizer"}
    if method == "dreamfusion":
        must.add("vae encode")
    assert must <= {k for k, v in phases.items() if v > 0}
    # every phase is disjoint and "other" is the remainder: they add up to the mean step
    mean = sum(result["s_per_step"]) / result["steps"]
    assert sum(phases.values()) == pytest.approx(mean, rel=1e-6)
    assert min(phases.values()) >= 0.0
    backward = result["backward_s_per_step"]
    own = {"ngp": "hash encoding (warp)", "tensorf": "tensorf sampling (warp)"}[backend]
    assert backward[own] > 0 and backward["composite (warp)"] > 0
    assert ("vae encoder (conv)" in backward) == (method == "dreamfusion")
    assert sum(backward.values()) <= phases["backward"] * 1.05
    # the timers are gone afterwards: torch's own backward is back
    import torch

    assert torch.Tensor.backward.__name__ == "backward"


def test_bench_step_bad_steps_is_one_line(capsys):
    assert main(["bench", "step", "--steps", "0"]) == 2
    assert "steps must be >= 1" in capsys.readouterr().err
