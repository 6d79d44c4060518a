"""Direct fit to ground truth: a tiny fit beats the initial blob by a margin on the benchmark,
its run folder holds what the run folder promises, a checkpoint restores the run exactly, the
training rays pair with their targets (checked against the scene's SDF), bad input fails first."""

import json
from dataclasses import replace

import pytest
import torch

from warpnerf import fit as fit_module
from warpnerf import outputs, run
from warpnerf.catalogue import load_catalogue
from warpnerf.field import FieldConfig
from warpnerf.fit import FitConfig, FitTrainer, fit, load_fit, read_config
from warpnerf.ops.hash_encoding import HashGridConfig
from warpnerf.ops.sdf_scene import scene_sdf

TINY_FIELD = FieldConfig(
    encoding=HashGridConfig(num_levels=4, log2_hashmap_size=12, max_resolution=64), hidden=32
)
TINY = FitConfig(
    "cube",
    steps=80,
    views=16,
    batch=4,
    rays_per_step=1024,
    resolution=32,
    lr=3e-2,
    lr_mlp=1e-2,
    grid_resolution=32,
    grid_every=8,
    checkpoint_every=20,
    log_every=10,
    backend="ngp",  # the tiny hash grid; test_fit_follows_every_backend runs the others
    field=TINY_FIELD,
)
FILES = {"config.json", "checkpoint.pt", "metrics.jsonl", "turntable.gif", "mesh.ply"}


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """(summary, folder) of the tiny fit, run once for the module on one torch thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    folder = tmp_path_factory.mktemp("fit") / "cube"
    try:
        yield fit(TINY, folder, progress=False), folder
    finally:
        torch.set_num_threads(threads)


def test_tiny_fit_beats_the_initial_blob(fitted, one_torch_thread):
    summary, _ = fitted
    before = outputs.evaluate_trainer(FitTrainer(TINY))["metrics"]
    after = summary["metrics"]
    assert summary["scene"] == "cube" and summary["method"] == "fit"
    # measured (seeds 0, 1): IoU 0.52 -> 0.955, 0.937; PSNR 10.4 -> 21.1, 19.5 dB
    assert after["iou"] > before["iou"] + 0.3 and after["iou"] > 0.85
    assert after["psnr"] > before["psnr"] + 5.0
    assert not after["failed"]


@pytest.mark.parametrize("backend", ["tensorf", "nerfacto"])
def test_fit_follows_every_backend(backend, one_torch_thread):
    """The upper bound is that of the field and sampler generation uses: a fit builds the
    backend's field (and nerfacto's proposal networks, trained by the interlevel loss) and a
    short fit already moves the blob toward the cube."""
    from warpnerf.proposal import ProposalConfig, ProposalSampler
    from warpnerf.tensorf import TensoRFConfig, TensoRFField

    extra = {"tensorf": TensoRFConfig(resolution=16, density_rank=4, appearance_rank=8)}
    if backend == "nerfacto":
        extra = {"field": TINY_FIELD, "proposal": ProposalConfig(num_proposal_samples=(16, 8))}
    cfg = replace(TINY, backend=backend, steps=40, **extra)
    assert FitConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    trainer = FitTrainer(cfg)
    kind = TensoRFField if backend == "tensorf" else ProposalSampler
    assert isinstance(trainer.field if backend == "tensorf" else trainer.grid, kind)
    if backend == "tensorf":
        assert trainer.config.tensorf.head == "albedo"
    before = outputs.evaluate_trainer(trainer)["metrics"]
    sampler = [p.detach().clone() for p in trainer.grid.parameters()]
    assert bool(sampler) == (backend == "nerfacto")
    rows = [trainer.train_step() for _ in range(cfg.steps)]
    after = outputs.evaluate_trainer(trainer)["metrics"]
    assert rows[-1]["loss_rgb"] < rows[0]["loss_rgb"]
    assert after["psnr"] > before["psnr"] + 2.0, (before["psnr"], after["psnr"])
    # the proposal networks learn (from the interlevel loss only: their histograms are detached)
    after_sampler = list(trainer.grid.parameters())
    assert all(not torch.equal(a, b) for a, b in zip(sampler, after_sampler, strict=True))


def test_old_fit_folders_read_as_hash_grid_fits():
    data = TINY.to_dict()
    for name in ("backend", "tensorf", "proposal", "lambda_interlevel"):
        data.pop(name)
    assert FitConfig.from_dict(data) == TINY


def test_fit_folder_holds_the_run(fitted, one_torch_thread):
    summary, folder = fitted
    assert {p.name for p in folder.iterdir()} == FILES | {"summary.json"}
    assert json.loads((folder / "summary.json").read_text()) == summary
    assert read_config(folder) == TINY
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == list(range(10, 81, 10))
    assert rows[-1]["loss_rgb"] < rows[0]["loss_rgb"]
    assert summary["steps"] == 80 and summary["parameters"] > 0
    for key in ("wall_time_s", "s_per_step_median", "peak_rss_mb"):
        assert summary[key] > 0
    restored = load_fit(folder)
    assert restored.step == 80 and restored.config == TINY
    again = outputs.evaluate_trainer(restored)["metrics"]
    assert again["iou"] == summary["metrics"]["iou"]
    assert again["psnr"] == pytest.approx(summary["metrics"]["psnr"], abs=1e-9)


def test_checkpoint_restores_the_run_exactly(tmp_path, one_torch_thread):
    cfg = replace(TINY, steps=6, views=4, batch=2, rays_per_step=256, resolution=16)
    first = FitTrainer(cfg)
    for _ in range(3):
        first.train_step()
    first.save(tmp_path / "state.pt")
    assert not (tmp_path / "state.pt.tmp").exists()
    expected = [first.train_step() for _ in range(3)]
    second = FitTrainer(cfg)
    second.load_state_dict(torch.load(tmp_path / "state.pt", weights_only=False))
    assert [second.train_step() for _ in range(3)] == expected
    for a, b in zip(first.field.parameters(), second.field.parameters(), strict=True):
        torch.testing.assert_close(a, b, atol=0, rtol=0)


def test_training_rays_pair_with_their_targets(one_torch_thread):
    """Rays of fully covered ground-truth pixels enter the scene's SDF, rays of empty pixels
    never do (an independent reference: the SDF, not the renderer). Samples dt apart along an
    entering ray come within dt / 2 of the surface (the SDF is 1-Lipschitz)."""
    cfg = replace(TINY, views=3, batch=3, rays_per_step=0, resolution=16)
    trainer = FitTrainer(cfg)
    views, image_index, pixel = trainer.sample_rays()
    assert sorted(views.tolist()) == [0, 1, 2] and pixel.shape == (3 * 16 * 16,)
    assert torch.equal(pixel, torch.arange(256).repeat(3))
    ray_views = views[image_index]
    origins, directions = trainer.origins[ray_views, pixel], trainer.directions[ray_views, pixel]
    opacity = trainer.target_opacity[ray_views, pixel]
    t = torch.linspace(1.0, 3.6, 521)  # the object lies within 0.85 of the origin
    dt = float(t[1] - t[0])
    points = origins[:, None, :] + directions[:, None, :] * t[None, :, None]
    nearest = scene_sdf(trainer.scene, points.contiguous())[0].amin(dim=1)
    assert int((opacity == 1).sum()) > 20 and int((opacity == 0).sum()) > 20
    assert bool((nearest[opacity == 1] < dt / 2).all())
    assert bool((nearest[opacity == 0] > 0).all())
    white = trainer.target_rgb[ray_views, pixel][opacity == 0]
    torch.testing.assert_close(white, torch.ones_like(white))


def test_fit_refuses_a_non_empty_folder_before_any_work(tmp_path, monkeypatch):
    (tmp_path / "keep.txt").write_text("mine")

    def no_work(config):
        raise AssertionError("the trainer was built before the folder was checked")

    monkeypatch.setattr(fit_module, "FitTrainer", no_work)
    with pytest.raises(run.RunError, match="not empty"):
        fit(TINY, tmp_path, progress=False)
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]
    with pytest.raises(TypeError, match="config"):
        fit(TINY.to_dict(), tmp_path / "new", progress=False)


def test_load_fit_names_what_is_missing(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_fit(tmp_path / "nothing")
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_fit(tmp_path)
    (tmp_path / "config.json").write_text(json.dumps(TINY.to_dict()))
    with pytest.raises(FileNotFoundError, match="checkpoint.pt"):
        load_fit(tmp_path)
    (tmp_path / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint"):
        load_fit(tmp_path)
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(run.RunError, match="malformed"):
        load_fit(tmp_path)


def test_unknown_scene_id_lists_the_known_ids():
    with pytest.raises(ValueError, match="scene_id") as err:
        FitConfig("a dragon")
    for scene_id in load_catalogue().ids:
        assert scene_id in str(err.value)


def test_config_round_trips_through_json():
    data = json.loads(json.dumps(TINY.to_dict()))
    assert FitConfig.from_dict(data) == TINY
    assert FitConfig.from_dict(FitConfig("frog").to_dict()) == FitConfig("frog")
    assert TINY.method == "dreamfusion" and TINY.prompt == "a red cube"
    assert "method" not in data and "prompt" not in data


@pytest.mark.parametrize(
    ("changes", "name"),
    [
        ({"rays_per_step": 4 * 32 * 32 + 1}, "rays_per_step"),
        ({"batch": 17}, "batch"),
        ({"steps": 0}, "steps"),
        ({"lr": 0.0}, "lr"),
        ({"lambda_opacity": -1.0}, "lambda_opacity"),
        ({"field": replace(TINY_FIELD, head="latent")}, "head"),
    ],
)
def test_bad_config_names_the_argument(changes, name):
    with pytest.raises(ValueError, match=name):
        replace(TINY, **changes)


def test_cli_commands_work_on_a_fit_folder(fitted, tmp_path, capsys, one_torch_thread):
    from warpnerf import cli

    _, folder = fitted
    cams = tmp_path / "c.json"
    cams.write_text(
        json.dumps([{"azimuth": 0, "elevation": 15, "distance": 2.3, "fovy": 45, "resolution": 16}])
    )
    assert (
        cli.main(["render", str(folder), "--cameras", str(cams), "--out", str(tmp_path / "r.npz")])
        == 0
    )
    assert cli.main(["export", str(folder), "--mesh", str(tmp_path / "m.obj")]) == 0
    assert (tmp_path / "m.obj").stat().st_size > 0
    assert cli.main(["fit", "dragon", "--out", str(tmp_path / "never")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dragon" in err[0] and not (tmp_path / "never").exists()
