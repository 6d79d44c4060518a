"""Latent-NeRF's size hold (``warpnerf.size_hold``): its measurements against known areas, when
it holds, and what a run does before and after (the unheld run exactly until then; a frozen
density and a training appearance after; exact across a checkpoint)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from tiny import TINY_HOLD, tiny_config

from warpnerf import size_hold
from warpnerf.cameras import TRAINING_RANGES, Cameras, sample_training_cameras
from warpnerf.catalogue import VIEW_WORDS, load_catalogue, prompt_with_view
from warpnerf.generation import GenerateConfig, Generation, generate
from warpnerf.loop import Loop
from warpnerf.methods import LatentNeRFConfig
from warpnerf.runfolder import RunFolder
from warpnerf.size_hold import SizeHold, SizeHoldConfig, SizeHoldHook

pytestmark = pytest.mark.usefixtures("one_torch_thread")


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
    assert early.armed and early.held_at is None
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
    near = SizeHold(SizeHoldConfig(ratio=0.96, warmup=200))
    near.target = 0.2
    near.update(0.1, 25)
    near.update(0.197, 175)
    assert near.held_at is None
    near.update(0.19, 200)  # 0.95: not yet
    assert near.held_at is None
    near.update(0.194, 225)  # 0.97
    assert near.held_at == 225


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
    want = sample_training_cameras(8, torch.Generator().manual_seed(size_hold.CHECK_SEED))
    assert len(a) == 8 and torch.equal(a.azimuth, b.azimuth)
    for name in ("azimuth", "elevation", "distance", "fovy"):
        assert torch.equal(getattr(a, name), getattr(want, name)), name
        lo, hi = getattr(TRAINING_RANGES, name)
        assert bool(((getattr(a, name) >= lo) & (getattr(a, name) <= hi)).all()), name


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


def held_config(on: bool = True, **hold) -> GenerateConfig:
    """A tiny Latent-NeRF TensoRF run of the torus with the hold on, checked every 2 steps."""
    overrides = {("method", "size_hold"): on, ("run", "seed"): 2,
                 ("method", "hold"): dataclasses.replace(TINY_HOLD, **hold)}  # fmt: skip
    return tiny_config("latent-nerf", "tensorf", overrides, prompt="a purple torus")


def held_run(prior, config=None) -> tuple[Generation, SizeHoldHook, Loop]:
    run = Generation(config or held_config(), prior)
    (hook,) = [h for h in run.step_hooks if isinstance(h, SizeHoldHook)]
    loop = Loop(run, lambda row: None, log_every=1, checkpoint_every=10**9, progress=False)
    return run, hook, loop


def test_the_target_samples_the_run_prompt_and_seed_at_the_configured_guidance(prior, monkeypatch):
    """The hook's target is ``prior_area`` of the run's prompt and seed at ``hold.guidance``
    (None, as run folders from before it ran, is the prior's recommended scale)."""
    from warpnerf.prior import sample

    seen = []

    def fake(prior, texts, seed=0, guidance=None, steps=50, batch_size=16):
        seen.append((sorted(set(texts)), len(texts), seed, guidance, steps))
        return torch.ones(len(texts), 8, 8, 3)

    monkeypatch.setattr(sample, "sample_prompts", fake)
    monkeypatch.setattr(prior, "memo", lambda key, compute: compute())  # keep no fake target
    for guidance in (1.0, None, 3.0):
        _, hook, _ = held_run(prior, held_config(samples_per_view=2, ddim_steps=3,
                                                 guidance=guidance))  # fmt: skip
        hook.sample_target()
        assert hook.hold.target == 0.0  # the fake samples are white: no area
    texts = sorted(prompt_with_view("a purple torus", v) for v in VIEW_WORDS)
    assert seen == [(texts, 8, 2, g, 3) for g in (1.0, None, 3.0)]


def test_a_run_below_the_priors_size_is_the_unheld_run(prior):
    free = Generation(held_config(on=False), prior)
    assert not any(isinstance(h, SizeHoldHook) for h in free.step_hooks)
    free_loop = Loop(free, lambda row: None, log_every=1, checkpoint_every=10**9, progress=False)
    held, hook, loop = held_run(prior)
    hook.hold.target = 1.0  # no render covers more than every pixel
    for _ in range(6):
        a, b = free_loop.step(), loop.step()
        assert a["loss"] == b["loss"]
    assert 0.0 < b["size_ratio"] < 1.0 and hook.hold.held_at is None
    for p, q in zip(free.representation.field.parameters(), held.representation.field.parameters(),
                    strict=True):  # fmt: skip
        assert torch.equal(p, q)


def test_at_the_priors_size_the_density_freezes_and_the_colours_train_on(prior):
    run, hook, loop = held_run(prior)
    hook.hold.target = 1e-4  # the starting blob is bigger ...
    hook.hold.armed = True  # ... and has been smaller (as a grown object has)
    first = [loop.step() for _ in range(2)]
    assert hook.hold.held_at == 2 and "size_ratio" in first[1] and "size_ratio" not in first[0]
    field = run.representation.field
    points = torch.rand(512, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.no_grad():
        density, colour = field(points)
    records = [loop.step() for _ in range(3)]
    assert all("size_ratio" not in r for r in records)  # no checks after the hold
    assert not any(p.requires_grad for p in run.representation.density_parameters())
    with torch.no_grad():
        assert torch.equal(field.density(points), density)
        assert not torch.allclose(field(points)[1], colour)


def test_no_hold_before_the_warmup_ends(prior):
    run, hook, loop = held_run(prior, held_config(warmup=4))
    hook.hold.target = 1e-4  # every check finds the render bigger ...
    hook.hold.armed = True  # ... after one that found it smaller
    records = [loop.step() for _ in range(4)]
    assert ["size_ratio" in r for r in records] == [False, True, False, True]
    assert hook.hold.held_at == 4  # not 2, where the warm-up had not ended
    assert not any(p.requires_grad for p in run.representation.density_parameters())


def test_a_blob_that_starts_bigger_than_the_prior_is_not_held_until_it_has_been_smaller(prior):
    run, hook, loop = held_run(prior)
    hook.hold.target = 1e-4  # every check finds the render bigger
    for _ in range(4):
        loop.step()
    assert hook.hold.ratio > 1.0 and hook.hold.held_at is None
    assert all(p.requires_grad for p in run.representation.density_parameters())


@pytest.mark.parametrize("hold_early", [False, True])
def test_a_resumed_run_is_exact_before_and_after_the_hold(prior, tmp_path, hold_early):
    def start():
        run, hook, loop = held_run(prior)
        if hold_early:
            hook.hold.target = 1e-4  # holds at the first check, step 2
            hook.hold.armed = True
        return run, hook, loop

    whole, whole_hook, whole_loop = start()
    records = [whole_loop.step() for _ in range(6)]
    assert whole_hook.hold.target is not None  # sampled at the first check
    assert [("size_ratio" in r) for r in records][:2] == [False, True]
    assert (whole_hook.hold.held_at == 2) == hold_early
    cut, cut_hook, cut_loop = start()
    for _ in range(3):
        cut_loop.step()
    torch.save(cut.state_dict(), tmp_path / "checkpoint.pt")
    resumed, resumed_hook, resumed_loop = held_run(prior)
    resumed.load_state_dict(torch.load(tmp_path / "checkpoint.pt", weights_only=False))
    assert resumed.hook_state("size_hold") == cut.hook_state("size_hold")
    frozen = [not p.requires_grad for p in resumed.representation.density_parameters()]
    assert frozen == [hold_early] * 2
    tail = [resumed_loop.step() for _ in range(3)]
    assert [r["loss"] for r in tail] == [r["loss"] for r in records[3:]]
    assert resumed.hook_state("size_hold") == whole.hook_state("size_hold")


def test_bad_size_hold_configs():
    with pytest.raises(ValueError, match="size_hold needs a representation"):
        GenerateConfig.defaults("a red cube", "latent-nerf", "ngp", {("method", "size_hold"): True})
    with pytest.raises(TypeError, match="size_hold must be a bool"):
        LatentNeRFConfig(size_hold=1)
    with pytest.raises(TypeError, match="hold must be a SizeHoldConfig"):
        LatentNeRFConfig(hold={"every": 5})


def test_a_run_folder_logs_every_check_and_summarises_the_hold(prior, tmp_path):
    config = tiny_config(
        "latent-nerf",
        "tensorf",
        {("method", "size_hold"): True, ("run", "log_every"): 4, ("run", "seed"): 2,
         ("method", "hold"): SizeHoldConfig(every=3, samples_per_view=1, ddim_steps=2,
                                            warmup=100)},
        prompt="a purple torus",
    )  # fmt: skip
    summary = generate(config, tmp_path / "run", progress=False, prior=prior, artifacts=False)
    lines, _ = RunFolder(tmp_path / "run").read_metrics()
    assert [r["step"] for r in lines] == [3, 4, 6]
    assert "size_ratio" in lines[0] and "size_ratio" not in lines[1] and "size_ratio" in lines[2]
    hold = summary["size_hold"]
    want = size_hold.prior_area(prior, "a purple torus", 1, 2, seed=2, guidance=1.0)
    assert hold["target"] == pytest.approx(want, rel=1e-6) and hold["held_at"] is None
    assert hold["ratio"] == pytest.approx(lines[-1]["size_ratio"])
