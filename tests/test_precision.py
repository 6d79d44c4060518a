"""bfloat16 autocast only where the device computes it (``warpnerf.precision``)."""

from __future__ import annotations

import torch

from warpnerf import precision
from warpnerf.field import FieldConfig, NeRFField
from warpnerf.ops.hash_encoding import HashGridConfig
from warpnerf.tensorf import TensoRFField, TensoRFFieldConfig


def test_bf16_runs_needs_the_request_and_the_hardware(monkeypatch):
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)
    assert not precision.bf16_runs(True, "cpu")
    assert precision.bf16_runs(True, "cuda")  # every CUDA device this project targets has it
    assert not precision.bf16_runs(False, "cuda")
    with precision.emulating():
        assert precision.bf16_runs(True, "cpu") and not precision.bf16_runs(False, "cpu")
    assert not precision.bf16_runs(True, "cpu")  # the block ends, the check is back
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: True)
    assert precision.bf16_runs(True, "cpu") and not precision.bf16_runs(False, "cpu")


def test_autocast_bf16_casts_matmuls_only_where_it_runs(monkeypatch):
    a = torch.randn(8, 8)
    for units, dtype in ((True, torch.bfloat16), (False, torch.float32)):
        monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda units=units: units)
        with precision.autocast_bf16(True, torch.device("cpu")):
            assert (a @ a).dtype == dtype
    with precision.autocast_bf16(False, "cpu"):
        assert (a @ a).dtype == torch.float32


def _fields(bf16: bool):
    torch.manual_seed(0)  # the same weights for every call
    small = HashGridConfig(num_levels=4, log2_hashmap_size=10, base_resolution=4, max_resolution=32)
    nerf = NeRFField(FieldConfig(encoding=small, hidden=16, bf16=bf16))
    tensorf = TensoRFField(TensoRFFieldConfig(resolution=16, bf16=bf16))
    return nerf, tensorf


def test_fields_without_bf16_units_compute_exactly_as_float32(monkeypatch):
    """bf16=True on a CPU without units is the float32 field bit for bit; with (emulated)
    units it differs by bfloat16's rounding, so the switch is real."""
    points = torch.rand(500, 3) * 2 - 1
    exact = [f(points) for f in _fields(False)]
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)
    for (d, h), (d0, h0) in zip([f(points) for f in _fields(True)], exact, strict=True):
        assert torch.equal(d, d0) and torch.equal(h, h0)
    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: True)
    for (_, h), (_, h0) in zip([f(points) for f in _fields(True)], exact, strict=True):
        assert h.dtype == torch.float32 and not torch.equal(h, h0)
        torch.testing.assert_close(h, h0, rtol=0.05, atol=0.02)


def test_bench_step_emulate_bf16_runs_the_step_inside_the_emulation(monkeypatch, capsys):
    from warpnerf.bench import step
    from warpnerf.cli import main

    monkeypatch.setattr(precision, "cpu_has_bf16_units", lambda: False)
    seen = []
    monkeypatch.setattr(
        step, "bench_step", lambda **kw: seen.append(precision.bf16_runs(True, "cpu")) or {}
    )
    assert main(["bench", "step", "--json", "--emulate-bf16"]) == 0
    assert main(["bench", "step", "--json"]) == 0
    assert seen == [True, False]
