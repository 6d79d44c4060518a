"""Experiments: the plans, the statistics (Wilson interval, Pareto front, knee), the report, and
reduced experiments run in process and as Ray tasks, resumed without redoing finished runs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from tiny import tiny_representation

from warpnerf import cli, experiments
from warpnerf.experiments import (
    knee,
    pareto_front,
    plan_runs,
    run_experiment,
    summarise,
    wilson_interval,
)
from warpnerf.generation import GenerateConfig


@pytest.mark.parametrize(
    ("name", "count", "labels"),
    [
        ("defaults", 2 * 10, {"method", "scene", "seed"}),
        ("methods", 5 * 10 * 3, {"method", "backend", "scene", "seed"}),
        ("schedules", 5 * 2 * 5, {"schedule", "scene", "seed"}),
        ("capacity", (12 + 4) * 4, {"backend", "knob", "value", "scene", "seed"}),
    ],
)
def test_default_plans_cover_the_issue_grid(name, count, labels):
    specs = plan_runs(name)
    assert len(specs) == count
    assert len({s.key for s in specs}) == count  # one folder per run
    for spec in specs:
        assert set(spec.labels) == labels
        config = GenerateConfig.from_dict(json.loads(json.dumps(spec.config)))
        assert config.to_dict() == spec.config  # a task rebuilds exactly this run
        assert config.run.seed == spec.labels["seed"]


def test_defaults_runs_are_what_generate_runs_without_options():
    from warpnerf.catalogue import load_catalogue

    specs = plan_runs("defaults")
    assert [s.labels["scene"] for s in specs[::2]] == list(load_catalogue().ids)  # all ten
    for spec in specs:
        prompt = load_catalogue().scene(spec.labels["scene"]).prompt
        seed = {("run", "seed"): spec.labels["seed"]}  # `generate PROMPT --seed S`
        plain = GenerateConfig.defaults(prompt, spec.labels["method"], overrides=seed)
        assert spec.config == plain.to_dict()


def test_experiments_run_on_the_evaluation_seeds_unless_told():
    seeds = {s.labels["seed"] for s in plan_runs("methods", seeds=2)}
    assert seeds == set(experiments.EVALUATION_SEEDS[:2])
    tuning = {s.labels["seed"] for s in plan_runs("methods", seeds=2, split="tuning")}
    assert tuning == set(experiments.TUNING_SEEDS[:2])
    assert not set(experiments.TUNING_SEEDS) & set(experiments.EVALUATION_SEEDS)


def test_plans_set_what_their_labels_say():
    by_key = {s.key: s for s in plan_runs("methods", seeds=1, split="tuning")}
    spec = by_key["dreamfusion-tensorf-frog-s0"]
    kinds = (spec.config["method"]["kind"], spec.config["representation"]["kind"])
    assert kinds == ("dreamfusion", "tensorf")
    assert spec.config["prompt"] == "a frog"
    assert not any(
        s.labels["method"] == "latent-nerf" and s.labels["backend"] == "tensorf"
        for s in by_key.values()
    )  # the thesis's grid
    sched = {s.labels["schedule"]: s.config["schedule"]["t_schedule"]
             for s in plan_runs("schedules")}  # fmt: skip
    assert sched == {
        "0.98": "constant:0.98",
        "0.75": "linear:0.98:0.75",
        "0.5": "linear:0.98:0.5",
        "0.25": "linear:0.98:0.25",
        "adaptive": "adaptive:0.98:0.5",
    }
    plan = plan_runs("capacity", seeds=1, scenes=["cube"], split="tuning")
    cap = {s.key: s.config["representation"] for s in plan}
    assert cap["ngp-log2_T12-cube-s0"]["field"]["encoding"]["log2_hashmap_size"] == 12
    assert cap["ngp-levels4-cube-s0"]["field"]["encoding"]["num_levels"] == 4
    assert cap["ngp-occupancy128-cube-s0"]["grid"]["resolution"] == 128
    ranks = cap["tensorf-ranks8-24-cube-s0"]["field"]
    assert (ranks["density_rank"], ranks["appearance_rank"]) == (8, 24)
    conv = plan_runs("convergence", seeds=1, scenes=["cube"], backends=["ngp", "tensorf"])
    kinds = {s.key: s.config["representation"]["kind"] for s in conv}
    # the default representation keeps the keys of folders recorded before --backends
    assert kinds == {
        "dreamfusion-ngp-cube-s1000": "ngp",
        "latent-nerf-ngp-cube-s1000": "ngp",
        "dreamfusion-cube-s1000": "tensorf",
        "latent-nerf-cube-s1000": "tensorf",
    }
    assert {s.labels["backend"] for s in conv} == {"ngp", "tensorf"}
    assert all(s.config["run"]["stop"]["patience"] > 10**6 for s in conv)  # logged, no stop


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"name": "ablation"}, "experiment must be one of"),
        ({"name": "methods", "seeds": 0}, "seeds must be in"),
        ({"name": "methods", "steps": 0}, "steps must be in"),
        ({"name": "methods", "scenes": ["teapot"]}, "scenes must be catalogue ids"),
        ({"name": "methods", "scenes": []}, "scenes must be catalogue ids"),
        ({"name": "schedules", "eval_every": 0}, "eval_every must be in"),
        ({"name": "methods", "backends": ["ngp"]}, "backends applies only to"),
        ({"name": "convergence", "backends": ["voxels"]}, "backends must be among"),
        ({"name": "convergence", "backends": []}, "backends must be among"),
    ],
)
def test_plan_bad_input(kwargs, message):
    with pytest.raises(ValueError, match=message):
        plan_runs(**kwargs)


def test_wilson_interval_known_values():
    # reference values of the 95% Wilson score interval (z = 1.96)
    lo, hi = wilson_interval(0, 10)
    assert lo == pytest.approx(0.0, abs=1e-12) and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson_interval(5, 10)
    assert (lo, hi) == (pytest.approx(0.2366, abs=1e-4), pytest.approx(0.7634, abs=1e-4))
    lo, hi = wilson_interval(10, 10)
    assert lo == pytest.approx(0.7225, abs=1e-4) and hi == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(ValueError, match="failures must be in"):
        wilson_interval(3, 2)


def test_pareto_front_and_knee():
    pts = [(1.0, 0.5), (2.0, 0.7), (3.0, 0.6), (4.0, 0.9), (4.0, 0.8), (0.5, 0.4)]
    assert pareto_front(pts) == [5, 0, 1, 3]
    rows = [
        {"parameters": 100, "iou": 0.70},
        {"parameters": 400, "iou": 0.795},
        {"parameters": 800, "iou": 0.80},
        {"parameters": 1600, "iou": 0.79},
    ]
    assert knee(rows)["parameters"] == 400  # within 1% of 0.80, the smallest
    assert knee(rows, tolerance=0.0)["parameters"] == 800
    assert knee([]) is None


def _fake(labels, iou, wall=10.0):
    return {
        "labels": labels,
        "metrics": {"iou": iou, "psnr": 20 * iou, "janus": None, "floater": 0.01},
        "failed": iou < 0.5,
        "wall_time_s": wall,
        "s_per_step": wall / 100,
        "parameters": 1000,
        "peak_rss_mb": 500.0,
    }


def test_summarise_means_spreads_and_failure_rates():
    runs = [
        _fake({"backend": "ngp", "scene": "cube", "seed": s}, v)
        for s, v in enumerate((0.9, 0.7, 0.4))
    ]
    (row,) = summarise(runs, ("backend",))
    assert row["iou"] == pytest.approx((0.9 + 0.7 + 0.4) / 3)
    assert row["iou_sd"] == pytest.approx(
        math.sqrt(((0.9 - 2 / 3) ** 2 + (0.7 - 2 / 3) ** 2 + (0.4 - 2 / 3) ** 2) / 2)
    )
    assert (row["failures"], row["runs"]) == (1, 3)
    assert row["failure_ci"] == wilson_interval(1, 3)
    assert row["janus"] is None
    assert row["peak_rss_mb"] == 500.0
    for r in runs:
        r["rss_shared"] = True  # inline runs: no peak memory of their own
    assert summarise(runs, ("backend",))[0]["peak_rss_mb"] is None


def test_identical_runs_are_trained_once():
    specs = plan_runs("capacity", seeds=1, scenes=["cube"], split="tuning")
    aliases = experiments._aliases(specs)
    # the default model appears in the table-size, levels and occupancy sweeps (at whatever
    # values the defaults have), and only there
    rep = GenerateConfig.defaults("a red cube", "latent-nerf", "ngp").representation
    default = f"ngp-log2_T{rep.field.encoding.log2_hashmap_size}-cube-s0"
    assert default in {s.key for s in specs}
    assert aliases == {
        f"ngp-levels{rep.field.encoding.num_levels}-cube-s0": default,
        f"ngp-occupancy{rep.grid.resolution}-cube-s0": default,
    }


def test_saturation_formula():
    import torch

    rgb = torch.tensor([[[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.8, 0.4, 0.4], [0.0, 0.0, 0.0]]])
    every = torch.ones(1, 4, dtype=torch.bool)
    assert experiments.saturation(rgb, every) == pytest.approx((1.0 + 0.0 + 0.5 + 0.0) / 4)
    assert experiments.saturation(rgb, torch.tensor([[True, False, False, False]])) == 1.0
    assert experiments.saturation(rgb, torch.zeros(1, 4, dtype=torch.bool)) is None


@pytest.fixture
def tiny_plans(monkeypatch):
    """Every planned run at the tests' tiny size (``tiny.tiny_representation``): the
    experiment's machinery is under test, not the runs. The workers get the specs' configs."""
    real = experiments._config

    def tiny(scene, method, seed, steps, backend="ngp", overrides=None):
        small = {**tiny_representation(backend), ("run", "batch"): 1}
        if method == "dreamfusion":
            small[("method", "resolution")] = 16
        else:
            small[("method", "size_hold")] = False
        return real(scene, method, seed, steps, backend, {**small, **(overrides or {})})

    monkeypatch.setattr(experiments, "_config", tiny)


def _key_times(out):
    return {p.parent.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*/result.json")}


@pytest.mark.slow
def test_reduced_schedules_experiment_runs_reports_and_resumes(
    tmp_path, one_torch_thread, tiny_plans
):
    out = tmp_path / "schedules"
    kw = dict(seeds=1, steps=2, scenes=["cube"], eval_every=1, executor="inline", progress=False)
    results = run_experiment("schedules", out, **kw)
    assert all(r["rss_shared"] for r in results)  # one process: its high-water mark
    assert len(results) == 5
    from warpnerf import outputs
    from warpnerf.runs import load_run

    for r in results:
        folder = out / "runs" / r["key"]  # a generate run's folder: its log and checkpoint
        again = outputs.evaluate(load_run(folder).views(), "a red cube")["metrics"]
        assert r["metrics"]["iou"] == pytest.approx(again["iou"], abs=1e-12)  # the final state
        assert [p["step"] for p in r["curve"]] == [1, 2]  # scored along the way and at the end
        assert r["curve"][-1]["iou"] == r["metrics"]["iou"]
        assert r["parameters"] == load_run(folder).representation.num_parameters()
        assert r["s_per_step"] > 0
        rows = [json.loads(x) for x in (folder / "metrics.jsonl").read_text().splitlines()]
        assert [row["step"] for row in rows] == [2] and "loss" in rows[0]
        assert (folder / "checkpoint.pt").exists()
    table = (out / "table.md").read_text()
    for name in ("0.98", "0.75", "0.5", "0.25", "adaptive"):
        assert f"| {name} |" in table
    for png in ("quality_vs_time.png", "failure_rates.png", "convergence.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    before = _key_times(out)
    half = next(r["key"] for r in results if r["labels"]["schedule"] == "0.5")
    (out / "runs" / half / "result.json").unlink()  # as if killed mid-run
    partial, missing = experiments.report_finished(out)
    assert (len(partial), missing) == (4, 1)
    assert "| 0.5 |" not in (out / "table.md").read_text()
    again = run_experiment("schedules", out, **{**kw, "executor": "local"})  # a process pool
    after = _key_times(out)
    assert len(again) == 5
    redone = {k for k in after if after[k] != before.get(k)}
    assert redone == {half}  # finished runs were skipped
    redo = next(r for r in again if r["key"] == half)
    assert redo["rss_shared"] is False  # its own process
    colour = experiments.colour_report(out)
    assert len(colour) == 5 and json.loads((out / "colour.json").read_text()) == colour
    for row in colour:  # the red cube's truth is saturated; two steps from a grey blob are not
        assert row["truth_saturation"] > 0.8 and row["ratio"] < 0.5
    from PIL import Image

    gallery = Image.open(experiments.write_gallery(out, seed=results[0]["labels"]["seed"]))
    assert gallery.size == (150 + 2 * 64, 16 + 6 * 64)  # truth + 5 schedules, 1 scene x 2 views
    cell = np.asarray(gallery)[16 + 64 : 16 + 128, 150 : 150 + 64]  # the 0.98 run, front view
    assert (cell < 250).any(axis=-1).mean() > 0.05  # something was drawn, not a blank cell
    with pytest.raises(ValueError, match="another config"):
        run_experiment("schedules", out, **{**kw, "steps": 3})
    with pytest.raises(ValueError, match="holds experiment 'schedules'"):
        run_experiment("methods", out, **kw)


@pytest.mark.slow
def test_methods_experiment_as_ray_tasks_every_backend(tmp_path, tiny_plans):
    """Each (method, backend) of the thesis's grid runs as a Ray task in its own worker."""
    pytest.importorskip("ray")
    out = tmp_path / "methods"
    results = run_experiment(
        "methods", out, seeds=1, steps=2, scenes=["cube"], workers=2, progress=False
    )
    got = {(r["labels"]["method"], r["labels"]["backend"]) for r in results}
    assert got == set(experiments.METHOD_BACKENDS)
    params = {(r["labels"]["method"], r["labels"]["backend"]): r["parameters"] for r in results}
    assert params["dreamfusion", "tensorf"] != params["dreamfusion", "ngp"]
    assert params["dreamfusion", "nerfacto"] > params["dreamfusion", "ngp"]  # + proposal nets
    assert all(r["torch_threads"] == 1 and r["rss_shared"] is False for r in results)
    assert "| dreamfusion | nerfacto |" in (out / "table.md").read_text()


def test_the_default_gallery_draws_the_plans_runs(tmp_path):
    from PIL import Image

    specs = plan_runs("schedules", seeds=1, scenes=["cube"])  # the evaluation seeds
    plan = {"experiment": "schedules", "runs": [s.to_dict() for s in specs]}
    (tmp_path / "plan.json").write_text(json.dumps(plan))
    gallery = Image.open(experiments.write_gallery(tmp_path))  # no run finished: blank cells
    assert gallery.size == (150 + 2 * 64, 16 + 6 * 64)  # truth + 5 schedules, 1 scene x 2 views


def test_experiments_cli_bad_input_is_one_line(tmp_path, capsys):
    code = cli.main(["experiments", "methods", "--out", str(tmp_path / "x"), "--seeds", "0"])
    assert code == 2
    assert "seeds must be in" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "mine.txt").write_text("keep")
    code = cli.main(["experiments", "methods", "--out", str(tmp_path / "full"), "--steps", "1"])
    assert code == 2 and "holds no experiment" in capsys.readouterr().err
    assert (tmp_path / "full" / "mine.txt").read_text() == "keep"


def test_missing_optional_package_is_a_one_line_error(monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ValueError, match=r"pip install 'warpnerf\[experiments\]'"):
        run_experiment("methods", tmp_path / "x", seeds=1, steps=1, scenes=["cube"])
    assert not (tmp_path / "x").exists()  # refused before anything was written


def test_capacity_report_names_the_knee_overall_and_per_scene(tmp_path):
    runs = []
    for scene, ious in (("cube", (0.60, 0.70, 0.80)), ("frog", (0.793, 0.795, 0.80))):
        for (value, params), iou in zip(((12, 1e5), (16, 1e6), (19, 1e7)), ious, strict=True):
            r = _fake(
                {
                    "backend": "ngp",
                    "knob": "log2_T",
                    "value": str(value),
                    "scene": scene,
                    "seed": 0,
                },
                iou,
            )
            r["parameters"] = params
            runs.append(r)
    knees = experiments.report("capacity", runs, tmp_path)["knee"]
    assert knees["ngp"]["value"] == "19"  # mean 0.80 at 2^19; 0.7475 at 2^16 is not within 1%
    assert knees["per_scene"]["cube/ngp"]["value"] == "19"
    assert knees["per_scene"]["frog/ngp"]["value"] == "12"  # 0.793 is within 1% of 0.80
    table = (tmp_path / "table.md").read_text()
    assert "- frog, ngp: log2_T = 12" in table
    assert "| backend | knob | value | cube | frog |" in table  # the IoU pivot
    assert "| ngp | log2_T | 19 | 0.800 | 0.800 |" in table
    assert (tmp_path / "capacity.png").exists()


def test_failed_runs_are_one_line_and_exit_4(tmp_path, capsys, monkeypatch):
    """A run that fails (or whose process is killed) is reported in one line with exit 4, and
    the runs that finished are kept; no run's error is called a bug."""

    def failing(spec, folder, *args):
        raise RuntimeError("killed")

    monkeypatch.setattr(experiments, "execute_run", failing)
    argv = ["experiments", "schedules", "--out", str(tmp_path / "x"), "--seeds", "1",
            "--steps", "1", "--scenes", "cube", "--executor", "inline", "--quiet"]  # fmt: skip
    assert cli.main(argv) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "5 of 5 runs failed" in err[0] and "bug" not in err[0], err
