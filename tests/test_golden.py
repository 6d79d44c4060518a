"""The training layer against its golden outputs (``tests/golden/compare.py``).

Every method x representation repeats its 30-step golden run, and the fit its 20 steps; their
per-step losses, renders at four fixed cameras and a fixed subsample of every parameter must be
those of ``v2`` (today's code), and their losses and renders those of ``v1`` (the layer before
the redesign, recorded by ``tests/golden/record_v1.py`` at 3c09058) within ``V1_RTOL``. The two
run folders written in the old layout must still load (the schema-1 migration) and render as
they rendered then.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from golden import compare

from warpnerf import precision
from warpnerf.runs import load_run

#: On the recording host (``compare.same_host()``: the same CPU model and torch build) every
#: kernel and every oneDNN primitive is the same, so the runs are reproduced bit for bit
#: (measured: max abs difference 0 for every key). 1e-6 leaves room only for nothing.
SAME_HOST_ATOL = 1e-6
#: On another CPU oneDNN picks other kernels (other blockings, AVX-512 or AMX paths), whose float
#: sums round differently; 30 steps of SDS can amplify a 1e-7 difference. Cross-host drift has
#: NOT been measured (no second host was available): this bound, 1% of each key's magnitude, is
#: a guess that still catches a changed random stream or a changed step (those move the values
#: by their own size). Tighten it once it has been measured.
OTHER_HOST_RTOL = 1e-2
#: v1 -> v2: abar_t became the diffusers scheduler's table (<= 3.8e-7 relative change), which
#: moves every SDS step by ulps. Measured over the 30 steps on the recording host: losses
#: <= 8.2e-5 and renders <= 6.2e-4 of their scale; parameters drift further (a subsample
#: moved by up to 10% on nerfacto, whose near-zero-gradient hash entries Adam moves by a
#: whole step when a gradient's sign flips) without moving the renders, so they are compared
#: to v2 only. 2e-3 is ~3x the largest measured drift.
V1_RTOL = 2e-3
V1_KEYS = ("metric/", "render/", "size_hold/")


def assert_matches(name: str, measured: dict, golden_dir=compare.V2) -> None:
    golden = np.load(golden_dir / f"{name}.npz")
    diffs = compare.differences(name, measured, golden_dir)
    assert set(diffs) == set(golden.files)
    if compare.same_host(golden_dir):
        bad = {k: v for k, v in diffs.items() if not v <= SAME_HOST_ATOL}
    else:
        scale = {k: max(1.0, float(np.max(np.abs(golden[k]), initial=0.0))) for k in golden.files}
        bad = {k: v for k, v in diffs.items() if not v <= OTHER_HOST_RTOL * scale[k]}
    assert not bad, f"{name}: {len(bad)} of {len(diffs)} keys differ: {dict(list(bad.items())[:8])}"


def assert_close_to_v1(name: str, measured: dict) -> None:
    golden = np.load(compare.V1 / f"{name}.npz")
    diffs = compare.differences(name, measured, compare.V1)
    bad = {}
    for key in (k for k in golden.files if k.startswith(V1_KEYS)):
        scale = max(1.0, float(np.max(np.abs(golden[key]), initial=0.0)))
        if not diffs[key] <= V1_RTOL * scale:
            bad[key] = diffs[key]
    assert not bad, f"{name}: moved from v1 by {bad}"


@pytest.fixture
def single_thread():
    """One torch thread and bfloat16 MLPs on every CPU, as the golden runs were recorded (on
    a CPU without bfloat16 units, so emulated: ``precision.emulating``)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with precision.emulating():
        yield
    torch.set_num_threads(threads)


#: The hash-grid runs take minutes each: they run with ``-m long``; TensoRF's and the fit in
#: the default suite.
LONG = pytest.mark.long


@pytest.mark.slow
@pytest.mark.parametrize(
    "name",
    [
        pytest.param(n, marks=LONG) if n.endswith(("ngp", "nerfacto")) else n
        for n in [*compare.COMBOS, "fit-tensorf"]
    ],
)
def test_golden_run_is_reproduced(name, prior, tmp_path, single_thread):
    measured = compare.run_combo(name, prior, tmp_path / "run")
    assert_matches(name, measured)
    assert_close_to_v1(name, measured)


@pytest.mark.parametrize("name", ["dreamfusion-tensorf", "latent-nerf-ngp"])
def test_old_layout_run_folder_loads_and_renders_as_recorded(name, prior, single_thread):
    folder = compare.V1 / "runs" / name
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    run = load_run(folder, prior=prior)
    assert run.step == 6 and run.config.representation.kind == name.split("-")[-1]
    assert_matches(f"runs-{name}", compare.measure(run, []), compare.V1)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before  # loading wrote nothing


def test_assert_matches_can_fail():
    """The comparison itself: a render moved by 2e-2 is caught on any host."""
    golden = np.load(compare.V1 / "runs-latent-nerf-ngp.npz")
    measured = {k: golden[k].copy() for k in golden.files}
    assert_matches("runs-latent-nerf-ngp", measured, compare.V1)
    measured["render/rgb"] = measured["render/rgb"] + 2e-2
    with pytest.raises(AssertionError, match="render/rgb"):
        assert_matches("runs-latent-nerf-ngp", measured, compare.V1)
    del measured["render/opacity"]
    with pytest.raises(AssertionError, match="render/opacity"):
        assert_matches("runs-latent-nerf-ngp", measured, compare.V1)


def test_assert_close_to_v1_can_fail():
    golden = np.load(compare.V1 / "fit-tensorf.npz")
    measured = {k: golden[k].copy() for k in golden.files}
    assert_close_to_v1("fit-tensorf", measured)
    measured["metric/loss"] = measured["metric/loss"] + 5 * V1_RTOL  # scale max(1, ...)
    with pytest.raises(AssertionError, match="metric/loss"):
        assert_close_to_v1("fit-tensorf", measured)
