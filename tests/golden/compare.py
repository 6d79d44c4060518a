"""Golden outputs: ``v1`` (recorded by ``record_v1.py`` with the training layer before its
redesign) and ``v2`` (recorded by this file with today's code, after the prior's noise table
became the diffusers scheduler's).

``run_combo`` repeats a golden run with today's API (30 steps at seed 0, one torch thread, the
fields' bfloat16 MLPs emulated where the CPU has no units, as recorded) and
``measure`` gives the same numbers the recorder stored; ``differences`` compares them.
``tests/test_golden.py`` asserts on it; run this file to print the differences to a golden
set, or to record ``v2`` again (only where a change is meant to move the numbers):

    OMP_NUM_THREADS=1 python tests/golden/compare.py [--golden v1] [dreamfusion-tensorf ...]
    OMP_NUM_THREADS=1 python tests/golden/compare.py --record
"""

from __future__ import annotations

import json
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
V1, V2 = HERE / "v1", HERE / "v2"
STEPS = 30
COMBOS = [
    f"{m}-{b}" for m in ("dreamfusion", "latent-nerf") for b in ("ngp", "nerfacto", "tensorf")
]
#: The hash grid's field and entropy when DreamFusion's golden runs on it were recorded (its
#: defaults have changed since: ``dreamfusion._tune_hash_grid``); the runs keep them, so they
#: still pin the training layer.
_HASH_GRID_AS_RECORDED = {
    ("representation", "field", "encoding", "num_levels"): 12,
    ("representation", "field", "encoding", "max_resolution"): 512,
    ("representation", "field", "layers"): 2,
    ("representation", "field", "blob_outer_slope"): 1.0,
    ("regularisers", "lambda_entropy"): 1e-2,
}
RECORDED_WITH = {
    name: _HASH_GRID_AS_RECORDED for name in ("dreamfusion-ngp", "dreamfusion-nerfacto")
}


def cpu_signature() -> str:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{platform.machine()} {model} torch {torch.__version__}"


def same_host(golden: Path = V2) -> bool:
    """Whether this host matches the one that recorded the golden outputs."""
    return json.loads((golden / "host.json").read_text())["cpu"] == cpu_signature()


def _subsample(state: dict, prefix: str, out: dict) -> None:
    gen = torch.Generator().manual_seed(0)
    for name, value in state.items():
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            continue
        flat = value.detach().double().flatten()
        idx = torch.randint(0, flat.numel(), (min(256, flat.numel()),), generator=gen)
        out[f"param/{prefix}.{name}/values"] = flat[idx].numpy()
        out[f"param/{prefix}.{name}/sum"] = np.array(float(flat.sum()))
        out[f"param/{prefix}.{name}/sumsq"] = np.array(float((flat**2).sum()))


def measure(run, rows: list[dict]) -> dict:
    """The recorder's numbers of a loaded run and its metrics rows."""
    from warpnerf.cameras import evaluation_cameras

    out: dict = {}
    for key in ("loss", "loss_sds", "opacity", "occupied", "samples"):
        out[f"metric/{key}"] = np.array([float(r[key]) for r in rows if key in r])
    images = run.views().images(evaluation_cameras(resolution=32)[torch.tensor([0, 2, 4, 6])])
    out["render/rgb"] = images.rgb.numpy()
    out["render/opacity"] = images.opacity.numpy()
    if images.albedo is not None:
        out["render/albedo"] = images.albedo.numpy()
    state = run.representation.state_dict()
    _subsample(state["field"], "field", out)
    _subsample(state["grid"], "grid", out)
    return out


def run_combo(name: str, prior, folder: Path) -> dict:
    """A golden run ``<method>-<backend>`` (or ``fit-tensorf``) in ``folder``, measured."""
    from warpnerf.runs import load_run

    if name == "fit-tensorf":
        from warpnerf.fit import FitConfig, fit

        config = FitConfig.defaults("cube", overrides={("steps",): 20, ("log_every",): 1})
        fit(config, folder, overwrite=True, progress=False)
    else:
        from warpnerf.generation import GenerateConfig, generate

        method, backend = (
            name.split("-", 1)
            if name.startswith("dreamfusion")
            else ("latent-nerf", name[len("latent-nerf-") :])
        )
        config = GenerateConfig.defaults(
            "a red cube",
            method,
            backend,
            {("run", "steps"): STEPS, ("run", "log_every"): 1, **RECORDED_WITH.get(name, {})},
        )
        generate(config, folder, overwrite=True, progress=False, prior=prior, artifacts=False)
    rows = [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]
    run = load_run(folder, prior=prior)
    out = measure(run, rows)
    hold = run.hook_state("size_hold") if hasattr(run, "hook_state") else None
    if hold is not None:
        out["size_hold/target"] = np.array(hold["target"])
        out["size_hold/ratio"] = np.array(hold["ratio"])
    return out


def differences(name: str, measured: dict, golden_dir: Path = V2) -> dict[str, float]:
    """{key: max abs difference} against the golden file of ``name`` (inf: a missing key)."""
    golden = np.load(golden_dir / f"{name}.npz")
    diffs = {}
    for key in golden.files:
        if key not in measured:
            diffs[key] = float("inf")
            continue
        a, b = golden[key], measured[key]
        diffs[key] = float("inf") if a.shape != b.shape else float(np.max(np.abs(a - b), initial=0))
    return diffs


def record(names: list[str], prior) -> None:
    """Record the golden runs ``names`` into ``v2`` (and its host.json)."""
    V2.mkdir(exist_ok=True)
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            np.savez(V2 / f"{name}.npz", **run_combo(name, prior, Path(tmp) / "run"))
        print(f"recorded {name}")
    host = {"cpu": cpu_signature(), "steps": STEPS, "threads": torch.get_num_threads()}
    (V2 / "host.json").write_text(json.dumps(host, indent=2) + "\n")


def main(argv: list[str]) -> int:
    from warpnerf import precision

    torch.set_num_threads(1)
    precision.emulating().__enter__()  # the records' bfloat16 MLPs, on every CPU
    from warpnerf.prior.interface import load_prior

    prior = load_prior()
    golden = V1 if argv[:2] == ["--golden", "v1"] else V2
    names = [a for a in argv if not a.startswith("--") and a != "v1"] or [*COMBOS, "fit-tensorf"]
    if "--record" in argv:
        record(names, prior)
        return 0
    print(f"same host as the recording: {same_host(golden)}")
    for name in names:
        with tempfile.TemporaryDirectory() as tmp:
            diffs = differences(name, run_combo(name, prior, Path(tmp) / "run"), golden)
        worst = max(diffs, key=diffs.get)
        print(f"{name}: worst {worst} {diffs[worst]:.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
