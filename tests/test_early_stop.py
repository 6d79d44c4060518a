"""The early stop (warpnerf.early_stop): a run stops once its occupied fraction stops changing,
after the schedule has reached its last value, and a stopped run is the prefix of the unstopped
one."""

from __future__ import annotations

import json

import pytest
from tiny import tiny_config

from warpnerf import sds
from warpnerf.early_stop import StopConfig, relative_change
from warpnerf.generation import generate


def _config(**stop):
    overrides = {("run", "steps"): 16, ("run", "early_stop"): True, ("run", "stop", "every"): 2}
    overrides[("run", "stop", "window")] = 2
    overrides.update({("run", "stop", k): v for k, v in stop.items()})
    return tiny_config("dreamfusion", "tensorf", overrides)


def test_a_calm_run_stops_after_its_minimum_and_is_the_prefix_of_the_full_run(
    tmp_path, prior, one_torch_thread
):
    stopping = _config(tolerance=100.0, patience=2, min_fraction=0.5)
    summary = generate(stopping, tmp_path / "stop", progress=False, prior=prior, artifacts=False)
    # checks at 2, 4, 6, ...: calm from the second on, two calm by step 6, not before step 8
    assert summary["steps"] == 8 and summary["stopped_early"]
    assert "converged" in summary["stop_reason"]
    full = _config(tolerance=100.0, patience=10**9)
    generate(full, tmp_path / "full", progress=False, prior=prior, artifacts=False, stop_after=8)
    rows = [json.loads(r) for r in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    stopped = [
        json.loads(r) for r in (tmp_path / "stop" / "metrics.jsonl").read_text().splitlines()
    ]
    assert [r["loss"] for r in rows if r["step"] <= 8] == [r["loss"] for r in stopped]
    checks = [r for r in stopped if r["step"] in (4, 6, 8)]
    assert all(isinstance(r.get("occupied_change"), float) for r in checks)
    # every row logs the grid's share and the field's own
    assert all(0.0 < r["occupied_field"] <= 1.0 and "occupied" in r for r in stopped)


def test_a_run_that_keeps_changing_runs_to_its_last_step(tmp_path, prior, one_torch_thread):
    summary = generate(
        _config(tolerance=0.0), tmp_path / "run", progress=False, prior=prior, artifacts=False
    )
    assert summary["steps"] == 16 and not summary["stopped_early"]


def test_a_resume_of_a_stopped_run_does_nothing(tmp_path, prior, one_torch_thread):
    config = _config(tolerance=100.0, patience=1, min_fraction=0.0)
    first = generate(config, tmp_path / "run", progress=False, prior=prior, artifacts=False)
    again = generate(
        None, tmp_path / "run", resume=True, progress=False, prior=prior, artifacts=False
    )
    assert first["steps"] == again["steps"] == 4


def test_schedules_say_when_they_are_finished():
    assert sds.ConstantMaxT(0.5).finished(0, 100)
    linear = sds.LinearMaxT(0.98, 0.5, 0.0, 0.6)
    assert not linear.finished(59, 100) and linear.finished(60, 100)
    adaptive = sds.AdaptiveMaxT(duration=0.2)
    assert not adaptive.finished(99, 100)
    adaptive.settled_at = 40
    assert not adaptive.finished(59, 100) and adaptive.finished(60, 100)
    overridden = sds.override_t_max(linear, 10, 0.7, 100)
    assert overridden.finished(60, 100) and not overridden.finished(30, 100)


def test_the_change_is_relative_to_the_fraction_now():
    assert relative_change(0.2, 0.1) == 0.5 and relative_change(0.1, 0.1) == 0.0
    assert relative_change(0.0, 0.0) == 0.0 and relative_change(0.0, 0.1) == float("inf")


def test_a_window_that_is_not_a_multiple_of_the_check_interval_is_refused():
    with pytest.raises(ValueError, match="window must be a multiple of every"):
        StopConfig(every=50, window=120)


def test_the_criterion_replay_reads_stop_steps_and_iou_off_full_runs():
    from warpnerf.stop_tuning import Criterion, choose, replay, stop_step

    # the occupied fraction shrinks until step 300 and then holds; the IoU peaks at 400
    occupied = {s: max(0.1, 0.4 - s / 1000) for s in range(10, 1210, 10)}
    curve = {s: min(0.9, s / 400 * 0.9) - (0.01 if s > 600 else 0.0) for s in range(50, 1250, 50)}
    run = {"key": "r", "steps": 1200, "occupied": occupied, "curve": curve}
    # window 100: calm from the check at 400 (300 -> 400 unchanged); three calm checks by 500
    assert stop_step(run, Criterion(100, 0.01, 3, 0.25)) == 500
    assert stop_step(run, Criterion(100, 0.01, 3, 0.75)) == 900
    assert stop_step(run, Criterion(300, 0.01, 1, 0.0)) == 600
    assert stop_step(run, Criterion(100, 0.0, 3, 0.25)) == 1200  # never calm: the full run
    row = replay([run], Criterion(100, 0.01, 3, 0.25))
    assert row["saved"] == 1 - 500 / 1200 and abs(row["mean_delta"] - 0.01) < 1e-12
    best, rows = choose([run])
    assert best["saved"] == max(r["saved"] for r in rows if r["worst_delta"] >= -0.02)


def test_the_replay_reads_the_signal_the_stop_watches(tmp_path, capsys):
    from warpnerf.early_stop import SIGNAL
    from warpnerf.stop_tuning import load_runs, main

    folder = tmp_path / "runs" / "r"
    folder.mkdir(parents=True)
    result = {"key": "r", "steps": 100, "curve": [{"step": 100, "iou": 0.9, "psnr": 20.0}]}
    (folder / "result.json").write_text(json.dumps(result))
    rows = [{"step": s, "occupied": 0.2, "other": 0.1 * s} for s in (50, 100)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert load_runs([tmp_path], "other")[0]["occupied"] == {50: 5.0, 100: 10.0}
    assert load_runs([tmp_path], "occupied")[0]["occupied"] == {50: 0.2, 100: 0.2}
    if SIGNAL not in rows[0]:
        with pytest.raises(ValueError, match=f"logged no '{SIGNAL}'"):
            load_runs([tmp_path])
    assert main(["--signal", "missing", str(tmp_path)]) == 2
    assert "logged no 'missing'" in capsys.readouterr().err
    assert main(["--default", "--signal", "other", str(tmp_path)]) == 0


def test_the_stop_is_on_by_default_except_on_gaussians(prior):
    from warpnerf.early_stop import EarlyStop
    from warpnerf.generation import Generation, RunConfig

    assert RunConfig().early_stop
    hooks = {}
    for backend in ("tensorf", "gaussians"):
        run = Generation(tiny_config("dreamfusion", backend), prior)
        hooks[backend] = [type(h) for h in run.step_hooks]
    assert EarlyStop in hooks["tensorf"] and EarlyStop not in hooks["gaussians"]
