"""docs/scripts/side_by_side.py: finished runs are tabulated, not run again; bad input is
refused."""

import importlib.util
import json
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "scripts" / "side_by_side.py"


def _module():
    spec = importlib.util.spec_from_file_location("side_by_side", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _finished(folder: Path, wall: float, steps: int, iou: float) -> None:
    folder.mkdir(parents=True)
    (folder / "wall.json").write_text(json.dumps({"wall_s": wall}))
    (folder / "summary.json").write_text(json.dumps({"steps": steps, "metrics": {"iou": iou}}))


def test_finished_runs_are_tabulated_with_their_ratio(tmp_path, capsys):
    sbs = _module()
    old = tmp_path / "old"
    (old / "warpnerf").mkdir(parents=True)
    (old / "warpnerf" / "__init__.py").write_text("")
    out = tmp_path / "runs"
    walls = {"dreamfusion": (300.0, 90.0), "latent-nerf": (140.0, 70.0)}
    for method, (w_old, w_new) in walls.items():
        _finished(sbs.run_dir(out, "old", method, "a red cube", 7), w_old, 1200, 0.93)
        _finished(sbs.run_dir(out, "new", method, "a red cube", 7), w_new, 600, 0.92)
    assert sbs.main(["--old", str(old), "--out", str(out), "--seed", "7", "a red cube"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2] == (
        "| a red cube | DreamFusion | 300 s, 1200, 0.930 | 90 s, 600, 0.920 | 0.30x |"
    )
    assert lines[3].endswith("| 0.50x |")


def test_an_old_folder_without_the_package_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        _module().main(["--old", str(tmp_path), "--out", str(tmp_path / "runs")])
    assert err.value.code == 2
    assert "--old" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_an_unfinished_run_is_not_overwritten(tmp_path):
    sbs = _module()
    folder = sbs.run_dir(tmp_path, "old", "dreamfusion", "a red cube", 1000)
    folder.mkdir(parents=True)
    (folder / "checkpoint.pt").write_text("work")
    with pytest.raises(SystemExit, match="unfinished"):
        sbs.run_once(tmp_path, folder, "a red cube", "dreamfusion", 1000)
    assert (folder / "checkpoint.pt").read_text() == "work"
