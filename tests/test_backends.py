"""The three NeRF representations behind one trainer: config round trips and checks, both
methods on every backend, the nerfacto losses in the step, and an exact resume."""

from __future__ import annotations

import json

import pytest
import torch

from warpnerf.occupancy_grid import OccupancyGrid
from warpnerf.prior.interface import load_prior
from warpnerf.proposal import ProposalConfig, ProposalSampler
from warpnerf.run import generate, load_run
from warpnerf.tensorf import TensoRFConfig, TensoRFField
from warpnerf.trainer import BACKENDS, GenerateConfig, Trainer

TINY_TENSORF = TensoRFConfig(resolution=16, density_rank=4, appearance_rank=8, appearance_dim=8)
TINY_PROPOSAL = ProposalConfig(num_proposal_samples=(16, 8), num_field_samples=8)


@pytest.fixture(scope="module")
def prior():
    return load_prior()


def config(backend, method="dreamfusion", **kw):
    extra = {"tensorf": TINY_TENSORF} if backend == "tensorf" else {}
    if backend == "nerfacto":
        extra = {"proposal": TINY_PROPOSAL}
    base = dict(prompt="a red cube", method=method, steps=4, batch=1, resolution=16)
    return GenerateConfig(backend=backend, **{**base, **extra, **kw})


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("method", ["dreamfusion", "latent-nerf"])
def test_config_round_trips_through_json(backend, method):
    cfg = config(backend, method)
    back = GenerateConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg
    if backend == "tensorf":  # the head follows the method, as the hash-grid field's does
        assert back.tensorf.head == ("albedo" if method == "dreamfusion" else "latent")
    defaults = GenerateConfig(prompt="a red cube", backend=backend)
    assert (defaults.tensorf is not None) == (backend == "tensorf")
    assert (defaults.proposal is not None) == (backend == "nerfacto")


def test_old_run_folders_read_as_hash_grid_runs():
    """config.json files written before backends existed hold no "backend": they were ngp runs,
    whatever the default is now."""
    data = config("ngp").to_dict()
    for name in ("backend", "tensorf", "proposal"):
        data.pop(name)
    assert GenerateConfig.from_dict(data) == config("ngp")
    assert GenerateConfig(prompt="a red cube").backend == "tensorf"  # the default


def test_old_run_folders_keep_the_linear_blend_and_blob():
    """config.json files from before session 5 hold no latent_opacity_gain and no
    blob_outer_slope: their runs blended linearly under the linear blob, and they reload so."""
    data = GenerateConfig(prompt="a red cube", method="latent-nerf").to_dict()
    data.pop("latent_opacity_gain")
    data.pop("latent_background")
    data.pop("entropy_ramp")
    data["tensorf"].pop("blob_outer_slope")
    old = GenerateConfig.from_dict(data)
    assert old.latent_opacity_gain == 1.0 and old.tensorf.blob_outer_slope == 1.0
    assert old.latent_background == "white" and old.entropy_ramp == 0.0  # session 6's options
    data = GenerateConfig(prompt="a red cube").to_dict()
    data["tensorf"].pop("blob_outer_slope")
    assert GenerateConfig.from_dict(data).tensorf.blob_outer_slope == 1.0


def test_each_method_gets_its_own_tensorf_blob_and_gain():
    df = GenerateConfig(prompt="a red cube")
    ln = GenerateConfig(prompt="a red cube", method="latent-nerf")
    assert df.tensorf.blob_outer_slope == 0.4 and ln.tensorf.blob_outer_slope == 1.0
    assert ln.latent_opacity_gain == 2.0 and ln.latent_background == "white"
    mine = TensoRFConfig(blob_outer_slope=0.7)  # a config that names its tensorf keeps it
    assert GenerateConfig(prompt="a red cube", tensorf=mine).tensorf.blob_outer_slope == 0.7


def test_optimisation_defaults_per_backend_and_method():
    """DreamFusion on TensoRF trains at lr 0.02 with entropy 100; every other pair keeps 0.01 and
    0.01; a value given is kept, and a stored config (explicit values) loads as it was."""
    df = GenerateConfig(prompt="a banana")
    assert (df.lr, df.lambda_entropy) == (0.02, 100.0)
    for method, backend in (("latent-nerf", "tensorf"), ("dreamfusion", "ngp")):
        other = GenerateConfig(prompt="a banana", method=method, backend=backend)
        assert (other.lr, other.lambda_entropy) == (0.01, 0.01), (method, backend)
    mine = GenerateConfig(prompt="a banana", lr=0.05, lambda_entropy=0.0)
    assert (mine.lr, mine.lambda_entropy) == (0.05, 0.0)
    old = df.to_dict() | {"lr": 0.01, "lambda_entropy": 0.01}
    assert GenerateConfig.from_dict(old).lambda_entropy == 0.01


def test_backend_config_errors():
    with pytest.raises(ValueError, match="backend must be one of"):
        GenerateConfig(prompt="a red cube", backend="mipnerf")
    with pytest.raises(ValueError, match="tensorf options need backend 'tensorf'"):
        GenerateConfig(prompt="a red cube", backend="ngp", tensorf=TINY_TENSORF)
    with pytest.raises(ValueError, match="proposal options need backend 'nerfacto'"):
        GenerateConfig(prompt="a red cube", backend="tensorf", proposal=TINY_PROPOSAL)
    with pytest.raises(TypeError, match="tensorf must be a TensoRFConfig"):
        GenerateConfig(prompt="a red cube", backend="tensorf", tensorf={"resolution": 8})
    with pytest.raises(ValueError, match="lambda_interlevel must be"):
        GenerateConfig(prompt="a red cube", lambda_interlevel=-1.0)


@pytest.mark.parametrize(
    ("backend", "field_type", "sampler_type"),
    [
        ("ngp", "NeRFField", OccupancyGrid),
        ("nerfacto", "NeRFField", ProposalSampler),
        ("tensorf", "TensoRFField", OccupancyGrid),
    ],
)
@pytest.mark.parametrize("method", ["dreamfusion", "latent-nerf"])
def test_every_backend_trains_both_methods(
    prior, backend, field_type, sampler_type, method, one_torch_thread
):
    trainer = Trainer(config(backend, method), prior)
    assert type(trainer.field).__name__ == field_type
    assert isinstance(trainer.grid, sampler_type)
    groups = trainer.optimizer.param_groups
    optimised = {id(p) for g in groups for p in g["params"]}
    own = list(trainer.field.parameters()) + list(trainer.grid.parameters())
    assert optimised == {id(p) for p in own}  # every parameter once, the sampler's included
    before = [p.detach().clone() for p in own]
    for _ in range(3):
        record = trainer.train_step()
        assert torch.isfinite(torch.tensor(record["loss"]))
        assert record["samples"] > 0
    moved = [not torch.equal(a, p.detach()) for a, p in zip(before, own, strict=True)]
    assert any(moved)
    if backend == "nerfacto":  # the proposal networks learn from the interlevel loss
        tables = [p for p in trainer.grid.parameters() if p.dim() == 2]
        assert tables and all(
            not torch.equal(a, p.detach())
            for a, p in zip(
                before[-len(list(trainer.grid.parameters())) :],
                trainer.grid.parameters(),
                strict=True,
            )
            if p.dim() == 2
        )
    assert trainer.num_parameters() == sum(p.numel() for p in own)
    if backend == "tensorf":
        assert isinstance(trainer.field, TensoRFField)


def test_interlevel_loss_reaches_the_step(prior, one_torch_thread):
    """With lambda_interlevel = 0 the proposal tables get no gradient; with 1 they do."""
    grads = {}
    for weight in (0.0, 1.0):
        trainer = Trainer(config("nerfacto", "latent-nerf", lambda_interlevel=weight), prior)
        tables = [p for p in trainer.grid.parameters() if p.dim() == 2]
        trainer.train_step()
        grads[weight] = [p.grad for p in tables]
    assert all(g is None or not g.any() for g in grads[0.0])
    assert any(g is not None and g.abs().sum() > 0 for g in grads[1.0])


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["nerfacto", "tensorf"])
def test_resume_continues_exactly(prior, tmp_path, backend, one_torch_thread):
    cfg = config(backend, "latent-nerf", steps=6, checkpoint_every=3, log_every=1)
    reference = tmp_path / "reference"
    generate(cfg, reference, progress=False, prior=prior, artifacts=False)
    split = tmp_path / "split"
    generate(cfg, split, progress=False, prior=prior, artifacts=False, stop_after=4)
    generate(None, split, resume=True, progress=False, prior=prior, artifacts=False)
    a, b = load_run(reference, prior), load_run(split, prior)
    for mod_a, mod_b in ((a.field, b.field), (a.grid, b.grid)):
        for (name, x), (_, y) in zip(
            mod_a.state_dict().items(), mod_b.state_dict().items(), strict=True
        ):
            torch.testing.assert_close(x, y, rtol=0, atol=1e-6, msg=name)


@pytest.mark.slow
def test_generate_command_takes_the_backend(tmp_path, capsys, one_torch_thread):
    from warpnerf import cli

    out = tmp_path / "run"
    argv = [
        "generate",
        "a red cube",
        "--method",
        "latent-nerf",
        "--backend",
        "tensorf",
        "--steps",
        "2",
        "--batch",
        "1",
        "--out",
        str(out),
        "--quiet",
    ]
    assert cli.main(argv) == 0
    stored = json.loads((out / "config.json").read_text())
    assert stored["backend"] == "tensorf" and stored["tensorf"]["head"] == "latent"
    assert isinstance(load_run(out).field, TensoRFField)
    code = cli.main(["generate", "a red cube", "--backend", "mipnerf"])
    assert code == 2 and "invalid choice: 'mipnerf'" in capsys.readouterr().err


@pytest.mark.parametrize("backend", ["nerfacto", "tensorf"])
@pytest.mark.parametrize("method", ["dreamfusion", "latent-nerf"])
def test_viewer_renders_every_mode_of_every_backend(prior, backend, method, one_torch_thread):
    from warpnerf import viewer_render
    from warpnerf.cameras import Cameras

    trainer = Trainer(config(backend, method), prior)
    trainer.train_step()
    state = trainer.generator.get_state()
    pose = viewer_render.ViewPose.from_camera(
        Cameras(torch.tensor([30.0]), 15.0, 2.3, 45.0, resolution=32), 32, 32
    )
    for mode in viewer_render.view_modes(trainer):
        image = viewer_render.render_view(trainer, pose, mode)
        assert image.shape[:2] == (32, 32), mode
    assert torch.equal(state, trainer.generator.get_state())  # renders draw nothing from the run


def test_entropy_ramp_factor():
    from warpnerf.trainer import entropy_ramp_factor

    assert [entropy_ramp_factor(s, 100, 0.5) for s in (0, 25, 50, 99)] == [0.0, 0.5, 1.0, 1.0]
    assert entropy_ramp_factor(0, 100, 0.0) == 1.0
    with pytest.raises(ValueError, match="entropy_ramp"):
        GenerateConfig(prompt="a red cube", entropy_ramp=1.5)
