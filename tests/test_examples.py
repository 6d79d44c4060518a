"""The two examples run end to end at a tiny size and write their run folders."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    "name, method", [("dreamfusion", "dreamfusion"), ("latent_nerf", "latent-nerf")]
)
def test_example_runs(name, method, tmp_path, one_torch_thread):
    out = tmp_path / name
    summary = _load(name).main(["--tiny", "--steps", "3", "--quiet", "--out", str(out)])
    assert summary["method"] == method and summary["steps"] == 3
    assert (out / "turntable.gif").is_file() and (out / "mesh.ply").is_file()
    assert summary["metrics"]["iou"] >= 0.0


def test_example_rejects_other_devices(tmp_path):
    with pytest.raises(ValueError, match="device='cpu'"):
        _load("dreamfusion").main(["--tiny", "--device", "cuda:0", "--out", str(tmp_path / "x")])
