"""Latent-NeRF's size hold (``warpnerf.size_hold``): its measurements against known areas, when
it holds, and what a run does before and after (the unheld run exactly until then; a frozen
density and a training appearance after; exact across a checkpoint)."""

from __future__ import annotations

import json

import pytest
import torch

from warpnerf import size_hold
from warpnerf.cameras import Cameras
from warpnerf.catalogue import VIEW_WORDS, load_catalogue, prompt_with_view
from warpnerf.prior.interface import load_prior
from warpnerf.size_hold import SizeHold, SizeHoldConfig
from warpnerf.trainer import GenerateConfig, Trainer


@pytest.fixture(scope="module")
def prior():
    return load_prior()


def test_the_hold_happens_at_the_first_check_that_reaches_the_target_and_stays():
    hold = SizeHold(SizeHoldConfig(ratio=1.0, warmup=0))
    with pytest.raises(RuntimeError, match="target"):
        hold.update(0.1, 25)
    hold.target = 0.2
    assert hold.update(0.3, 25) == pytest.approx(1.5) and hold.held_at is None  # not grown to it
    assert hold.update(0.1, 25) == pytest.approx(0.5) and hold.held_at is None
    assert hold.update(0.2, 50) == pytest.approx(1.0) and hold.held_at == 50
    hold.update(0.1, 75)  # a smaller area later does not undo it
    assert hold.held_at == 50 and hold.ratio == pytest.approx(0.5)
    again = SizeHold(SizeHoldConfig(ratio=1.0, warmup=0))
    again.load_state_dict(hold.state_dict())
    assert again.state_dict() == hold.state_dict()
    early = SizeHold(SizeHoldConfig(ratio=0.5, warmup=0))
    early.target = 0.2
    early.update(0.09, 25)
    assert early.armed
    assert early.held_at is None
    early.update(0.1, 50)  # half the prior's area is enough at ratio 0.5
    assert early.held_at == 50
    late = SizeHold(SizeHoldConfig(ratio=1.0, warmup=100))
    late.target = 0.2
    late.update(0.1, 25)  # a check in the warm-up still arms the hold ...
    assert late.armed
    late.update(0.3, 75)  # ... but does not hold
    assert late.held_at is None and late.ratio == pytest.approx(1.5)
    late.update(0.25, 100)  # the first check at the warm-up's end does
    assert late.held_at == 100
    default = SizeHold(SizeHoldConfig())  # 0.96 of the prior's area, from step 200
    default.target = 0.2
    default.update(0.1, 25)
    default.update(0.197, 175)
    assert default.held_at is None
    default.update(0.19, 200)  # 0.95: not yet
    assert default.held_at is None
    default.update(0.194, 225)  # 0.97
    assert default.held_at == 225


@pytest.mark.parametrize(
    "field, value",
    [
        ("every", 0),
        ("samples_per_view", 0),
        ("ddim_steps", 0),
        ("samples_per_view", 300),
        ("ratio", 0.0),
        ("warmup", -1),
        ("guidance", -1.0),
        ("guidance", 1000.0),
    ],
)
def test_bad_hold_options_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        SizeHoldConfig(**{field: value})


def test_the_check_cameras_are_one_fixed_draw_from_the_training_box():
    a, b = size_hold.check_cameras(), size_hold.check_cameras()
    assert len(a) == 8 and torch.equal(a.azimuth, b.azimuth)
    assert bool(((a.distance >= 2.0) & (a.distance <= 2.6)).all())


def test_image_areas_count_the_pixels_that_are_not_white():
    rgb = torch.ones(2, 8, 8, 3)
    rgb[0, :2, :4] = torch.tensor([0.2, 0.9, 0.9])  # 8 of 64 pixels, one channel far from white
    rgb[1] = 0.9  # within the threshold everywhere: background
    assert size_hold.image_areas(rgb).tolist() == [8 / 64, 0.0]


def test_the_target_is_the_area_of_what_the_prior_draws():
    """An oracle prior whose "<prompt>, <view> view" is one ground-truth render per view word:
    every DDIM sample is that render, so the target is exactly the renders' mean area."""
    from warpnerf.ops.sdf_scene import render_scene
    from warpnerf.prior.oracle import OraclePrior

    scene = load_catalogue().by_prompt("a red cube")
    cams = Cameras([0.0, 90.0, 180.0, 30.0], [15.0, 15.0, 15.0, 70.0], 2.3, 45.0, resolution=32)
    assert cams.view_words() == list(VIEW_WORDS)
    rgb = render_scene(scene, cams, num_threads=1)[0].float().clamp(0, 1)
    groups = {prompt_with_view("a red cube", v): [i] for i, v in enumerate(VIEW_WORDS)}
    oracle = OraclePrior(rgb.permute(0, 3, 1, 2) * 2 - 1, groups)
    target = size_hold.prior_area(oracle, "a red cube", 2, 20, seed=0)
    areas = size_hold.image_areas(rgb)
    assert target == pytest.approx(float(areas.mean()), abs=1e-6)
    assert float(areas.min()) > 0.05 and float(areas.std()) > 0.0  # a cube in every view


def test_the_target_samples_at_the_configured_guidance(prior, monkeypatch):
    """The trainer's target is ``prior_area`` at ``hold.guidance`` (1 by default; None, as run
    folders from before it ran, is the prior's recommended scale)."""
    from warpnerf.prior import sample

    seen = []

    def fake(prior, texts, seed=0, guidance=None, steps=50, batch_size=16):
        seen.append((len(texts), seed, guidance, steps))
        return torch.ones(len(texts), 8, 8, 3)

    monkeypatch.setattr(sample, "sample_prompts", fake)
    for guidance in (1.0, None, 3.0):
        hold = SizeHoldConfig(samples_per_view=2, ddim_steps=3, guidance=guidance)
        Trainer(_config(hold=hold), prior).sample_size_target()
    assert seen == [(8, 2, 1.0, 3), (8, 2, None, 3), (8, 2, 3.0, 3)]
    assert SizeHoldConfig().guidance == 1.0


def test_the_unguided_target_is_the_ground_truths_size_and_guidance_inflates_it(prior):
    """Measured on the embedded prior (docs/results.md, section 12): the cube's samples at
    guidance 1 have the area of the ground truth's renders from the training box; at the
    prior's recommended 7.5 they are a quarter bigger (1.26x)."""
    from warpnerf.prior.classifier import ground_truth_area

    scene = load_catalogue().by_prompt("a red cube")
    truth = sum(ground_truth_area(scene, v) for v in VIEW_WORDS) / len(VIEW_WORDS)
    plain = size_hold.prior_area(prior, "a red cube", 8, 30, seed=0, guidance=1.0)
    guided = size_hold.prior_area(prior, "a red cube", 4, 30, seed=0)
    assert abs(plain / truth - 1.0) < 0.1
    assert guided / truth > 1.15


def _config(**overrides):
    base = dict(prompt="a purple torus", method="latent-nerf", steps=6, seed=2)
    hold = SizeHoldConfig(every=2, samples_per_view=1, ddim_steps=2, warmup=0)
    return GenerateConfig(**{**base, "hold": hold, **overrides})


def test_a_run_below_the_priors_size_is_the_unheld_run(prior):
    free = Trainer(_config(size_hold=False), prior)
    held = Trainer(_config(), prior)
    held.size_hold.target = 1.0  # no render covers more than every pixel
    for _ in range(6):
        a, b = free.train_step(), held.train_step()
        assert a["loss"] == b["loss"]
    assert 0.0 < b["size_ratio"] < 1.0 and held.size_hold.held_at is None
    for p, q in zip(free.field.parameters(), held.field.parameters(), strict=True):
        assert torch.equal(p, q)


def test_at_the_priors_size_the_density_freezes_and_the_colours_train_on(prior):
    held = Trainer(_config(), prior)
    held.size_hold.target = 1e-4  # the starting blob is bigger ...
    held.size_hold.armed = True  # ... and has been smaller (as a grown object has)
    first = [held.train_step() for _ in range(2)]
    assert held.size_hold.held_at == 2 and "size_ratio" in first[1]
    points = torch.rand(512, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.no_grad():
        density = held.field.density(points)
        _, colour = held.field(points)
    records = [held.train_step() for _ in range(3)]
    assert all("size_ratio" not in r for r in records)  # no checks after the hold
    assert not any(p.requires_grad for p in held.field.density_parameters())
    with torch.no_grad():
        assert torch.equal(held.field.density(points), density)
        assert not torch.allclose(held.field(points)[1], colour)


def test_no_hold_before_the_warmup_ends(prior):
    held = Trainer(
        _config(hold=SizeHoldConfig(every=2, samples_per_view=1, ddim_steps=2, warmup=4)), prior
    )
    held.size_hold.target = 1e-4  # every check finds the render bigger ...
    held.size_hold.armed = True  # ... after one that found it smaller
    records = [held.train_step() for _ in range(4)]
    assert ["size_ratio" in r for r in records] == [False, True, False, True]
    assert held.size_hold.held_at == 4  # not 2, where the warm-up had not ended
    assert not any(p.requires_grad for p in held.field.density_parameters())


def test_a_blob_that_starts_bigger_than_the_prior_is_not_held_until_it_has_been_smaller(prior):
    trainer = Trainer(_config(), prior)
    trainer.size_hold.target = 1e-4  # every check finds the render bigger
    for _ in range(4):
        trainer.train_step()
    assert trainer.size_hold.ratio > 1.0 and trainer.size_hold.held_at is None
    assert all(p.requires_grad for p in trainer.field.density_parameters())


@pytest.mark.parametrize("hold_early", [False, True])
def test_a_resumed_run_is_exact_before_and_after_the_hold(prior, tmp_path, hold_early):
    def trainer():
        t = Trainer(_config(), prior)
        if hold_early:
            t.size_hold.target = 1e-4  # holds at the first check, step 2
            t.size_hold.armed = True
        return t

    whole = trainer()
    records = [whole.train_step() for _ in range(6)]
    assert whole.size_hold.target is not None  # sampled at the first check
    assert [("size_ratio" in r) for r in records][:2] == [False, True]
    assert (whole.size_hold.held_at == 2) == hold_early
    cut = trainer()
    for _ in range(3):
        cut.train_step()
    cut.save(tmp_path / "checkpoint.pt")
    resumed = Trainer(_config(), prior)
    resumed.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=False))
    assert resumed.size_hold.state_dict() == cut.size_hold.state_dict()
    frozen = [not p.requires_grad for p in resumed.field.density_parameters()]
    assert frozen == [hold_early] * 2
    tail = [resumed.train_step() for _ in range(3)]
    assert [r["loss"] for r in tail] == [r["loss"] for r in records[3:]]
    assert resumed.size_hold.state_dict() == whole.size_hold.state_dict()


def test_defaults_per_backend_and_method_old_run_folders_and_bad_values():
    ln = GenerateConfig(prompt="a red cube", method="latent-nerf")
    assert ln.size_hold is True and ln.hold == SizeHoldConfig() and ln.guidance_scale == 5.0
    df = GenerateConfig(prompt="a red cube")
    assert df.size_hold is False and df.guidance_scale == 10.0
    ngp = GenerateConfig(prompt="a red cube", method="latent-nerf", backend="ngp")
    assert ngp.size_hold is False
    data = ln.to_dict()
    assert data["hold"] == SizeHoldConfig().to_dict()
    data.pop("size_hold")
    data.pop("hold")
    assert GenerateConfig.from_dict(data).size_hold is False  # runs from before the hold
    data = ln.to_dict()
    data["hold"].pop("warmup")
    assert GenerateConfig.from_dict(data).hold.warmup == 0  # session 9's holds had none
    data = ln.to_dict()
    data["hold"].pop("guidance")
    old = GenerateConfig.from_dict(data).hold  # sessions 9 and 10: the prior's own guidance
    assert old.guidance is None and old.warmup == 200
    assert ln.steps == 1200
    with pytest.raises(ValueError, match="size_hold needs method 'latent-nerf' on backend"):
        GenerateConfig(prompt="a red cube", method="latent-nerf", backend="ngp", size_hold=True)
    with pytest.raises(ValueError, match="size_hold needs"):
        GenerateConfig(prompt="a red cube", size_hold=True)
    with pytest.raises(TypeError, match="size_hold must be a bool"):
        GenerateConfig(prompt="a red cube", method="latent-nerf", size_hold=1)
    with pytest.raises(TypeError, match="hold must be a SizeHoldConfig"):
        GenerateConfig(prompt="a red cube", method="latent-nerf", hold={"every": 5})


def test_the_command_line_turns_the_hold_off(tmp_path):
    from warpnerf import cli

    out = tmp_path / "run"
    argv = ["generate", "a red cube", "--method", "latent-nerf", "--no-size-hold"]
    assert cli.main([*argv, "--steps", "1", "--quiet", "--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    assert config["size_hold"] is False and config["guidance_scale"] == 5.0


def test_a_run_folder_logs_every_check_and_summarises_the_hold(prior, tmp_path):
    from warpnerf import run

    config = _config(log_every=4, hold=SizeHoldConfig(every=3, samples_per_view=1, ddim_steps=2))
    summary = run.generate(config, tmp_path / "run", progress=False, prior=prior, artifacts=False)
    lines = [json.loads(x) for x in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    steps = [r["step"] for r in lines if "step" in r]
    assert steps == [3, 4, 6] and "size_ratio" in lines[0] and "size_ratio" not in lines[1]
    hold = summary["size_hold"]
    assert hold["target"] > 0.0 and hold["ratio"] == pytest.approx(lines[-1]["size_ratio"])
