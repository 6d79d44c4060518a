"""The experiment ``distillation``: its plan (every variant x both methods, one change from each
method's defaults, the fit ceiling, seed-major) and its report on synthetic results whose
differences are known (paired verdicts, saturation, the seeds line, the chart)."""

from __future__ import annotations

import json
from collections import Counter

import pytest

from warpnerf import cli, distillation, distillation_experiment
from warpnerf.catalogue import load_catalogue
from warpnerf.experiments import EVALUATION_SEEDS, TUNING_SEEDS, plan_runs
from warpnerf.fit import FitConfig
from warpnerf.generation import GenerateConfig

VARIANTS = ("sds", "vsd", "csd", "nfsd", "ism")
METHODS = ("dreamfusion", "latent-nerf")
SCENES = ("cube", "frog", "castle")


def test_the_plan_holds_every_variant_of_both_methods_once():
    specs = plan_runs("distillation")
    generation = [s for s in specs if s.labels["method"] != "fit"]
    assert len(generation) == 5 * 2 * 10 * 3 and len(specs) == 300 + 10
    assert len({s.key for s in specs}) == len(specs)
    assert len({json.dumps(s.config, sort_keys=True) for s in specs}) == len(specs)
    cells = Counter((s.labels["method"], s.labels["distillation"]) for s in generation)
    assert set(cells) == {(m, v) for m in METHODS for v in VARIANTS}
    assert set(cells.values()) == {30}
    assert {s.labels["seed"] for s in specs} == set(EVALUATION_SEEDS[:3])
    assert {s.labels["representation"] for s in specs} == {"tensorf"}


def test_each_run_is_its_methods_defaults_with_one_variant():
    for spec in plan_runs("distillation", seeds=1, scenes=["frog"]):
        labels = spec.labels
        if labels["method"] == "fit":
            continue
        config = GenerateConfig.from_dict(json.loads(json.dumps(spec.config)))
        assert config.to_dict() == spec.config  # a task rebuilds exactly this run
        assert type(config.distillation).kind == labels["distillation"]
        prompt = load_catalogue().scene("frog").prompt
        seed = {("run", "seed"): labels["seed"]}
        plain = GenerateConfig.defaults(prompt, labels["method"], "tensorf", seed).to_dict()
        assert labels["defaults"] == (labels["distillation"] == "sds")
        assert spec.config == {**plain, "distillation": spec.config["distillation"]}
        fresh = distillation.CONFIGS[labels["distillation"]]()
        assert config.distillation == fresh  # the variant at its own options' defaults


def test_the_fits_are_the_default_representations_on_the_first_seed_and_seed_major():
    specs = plan_runs("distillation", seeds=2, steps=5, scenes=["cube", "frog"], split="tuning")
    fits = [s for s in specs if s.labels["method"] == "fit"]
    assert [s.labels["scene"] for s in fits] == ["cube", "frog"]
    for spec in fits:
        want = FitConfig.defaults(spec.labels["scene"], "tensorf", {("seed",): 0, ("steps",): 5})
        assert spec.config == want.to_dict() and spec.labels["distillation"] is None
    seeds = [s.labels["seed"] for s in specs if s not in fits]
    assert seeds == sorted(seeds) and set(seeds) == set(TUNING_SEEDS[:2])
    assert specs.index(fits[-1]) == 2 * 2 * 5 + 1  # right after the first seed's runs


#: Known IoU shifts from sds per variant (csd alternates +-0.01 by pair: no difference).
IOU_SHIFT = {"sds": 0.0, "vsd": 0.05, "nfsd": -0.04, "ism": 0.0}


def _synthetic(spec, index: int) -> dict:
    labels = spec.labels
    pair = SCENES.index(labels["scene"]) * 3 + labels["seed"] % 1000
    variant = labels["distillation"]
    if labels["method"] == "fit":
        iou, saturation = 0.97, 1.0
    else:
        shift = IOU_SHIFT.get(variant, 0.01 if pair % 2 else -0.01)
        iou, saturation = 0.6 + 0.02 * pair + shift, 1.4 if variant == "sds" else 1.1
    return {
        "key": spec.key,
        "labels": labels,
        "metrics": {
            "iou": iou,
            "psnr": 20 * iou,
            "janus": None if labels["scene"] == "cube" else 0.0,
            "floater": 0.01,
            "saturation": saturation,
        },
        "failed": iou < 0.5,
        "wall_time_s": 100.0 + 50 * VARIANTS.index(variant or "sds") + index % 3,
        "s_per_step": 0.1,
        "parameters": 807_919,
        "curve": [],
    }


def _results(split: str = "evaluation") -> list[dict]:
    specs = plan_runs("distillation", seeds=3, scenes=list(SCENES), split=split)
    return [_synthetic(s, i) for i, s in enumerate(specs)]


def _row(text: str, start: str) -> str:
    return next(x for x in text.splitlines() if x.startswith(start))


def test_the_report_pairs_every_variant_with_the_default(tmp_path):
    results = _results()
    charts = distillation_experiment.report(results, tmp_path)["charts"]
    text = (tmp_path / "distillation.md").read_text()
    assert json.loads((tmp_path / "results.json").read_text()) == results
    for method in METHODS:
        assert f"## {method} on tensorf" in text
    assert _row(text, "| vsd | IoU | 9 |").endswith("| 9 / 0 / 0 | 0.00391 | vsd higher |")
    assert _row(text, "| nfsd | IoU | 9 |").endswith("| sds higher |")
    assert _row(text, "| csd | IoU | 9 |").endswith("| cannot tell csd and sds apart |")
    assert "| 1.40 (1.40–1.40) |" in _row(text, "| sds | 9 |")  # the saturation ratio
    assert "| 1.10 (1.10–1.10) |" in _row(text, "| vsd | 9 |")
    assert "## The fit ceiling" in text and "| tensorf | 3 | 0.970 (0.970–0.970) |" in text
    assert text.count("Computed on evaluation seeds [1000, 1001, 1002]") == 1 + 2 * 2
    assert "TUNING" not in text
    if charts:  # matplotlib is there
        assert charts == ["distillation_quality_vs_time.png"]
        assert (tmp_path / charts[0]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_report_flags_tuning_seeds():
    text = distillation_experiment.markdown(_results("tuning"))
    assert text.count("**TUNING SEEDS [0, 1, 2]") == 1 + 2 * 2
    assert "evaluation seeds" not in text


def test_distillation_cli_bad_scene_is_one_line(tmp_path, capsys):
    out = tmp_path / "x"
    code = cli.main(["experiments", "distillation", "--out", str(out), "--scenes", "dragon"])
    assert code == 2 and not out.exists()
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "scenes must be catalogue ids" in err


@pytest.mark.parametrize("method", METHODS)
def test_each_methods_default_variant_is_sds(method):
    assert distillation_experiment.default_variant(method) == "sds"
