"""Cost of one ``gradient`` call of each distillation variant on the embedded prior.

``python -m warpnerf.bench.distillation [--reps N] [--json]``: batch 2 latents 4x16x16, the text
"a frog, <front|back> view", two cameras, fixed noise and t; medians of alternated repeats
(``bench.timing.median_ms``) and the U-Net passes each call makes (calls, rows), counted on the
prior's U-Net and on VSD's phi. ``vsd update`` is phi's training step. ISM's passes depend on t
(its inversion strides), so it is timed at two pairs of t.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable

import torch

from warpnerf.bench.timing import median_ms


def _count(module: torch.nn.Module, tally: dict) -> None:
    """Count calls and batch rows of ``module``'s forward in ``tally``."""

    def hook(_module, args, kwargs):
        tally["calls"] += 1
        tally["rows"] += (args[0] if args else kwargs["sample"]).shape[0]

    module.register_forward_pre_hook(hook, with_kwargs=True)


def _count_predictions(prior, tally: dict) -> None:
    """Count the prior's ``predict_noise`` calls and rows in ``tally`` (an instance wrapper:
    ``predict_noise_cfg`` and the variants all go through it)."""
    predict = prior.predict_noise

    def counted(noisy_latents, t, text_embeddings):
        tally["calls"] += 1
        tally["rows"] += noisy_latents.shape[0]
        return predict(noisy_latents, t, text_embeddings)

    prior.predict_noise = counted


def cases(reps: int) -> list[dict]:
    """One row per case: name, t, U-Net calls and rows per call, median ms."""
    from warpnerf.cameras import Cameras
    from warpnerf.distillation import make_distillation
    from warpnerf.prior.interface import load_prior

    prior = load_prior()
    g = torch.Generator().manual_seed(0)
    z, eps = torch.randn(2, 4, 16, 16, generator=g), torch.randn(2, 4, 16, 16, generator=g)
    text = prior.encode_text(["a frog, front view", "a frog, back view"])
    cameras = Cameras([0.0, 180.0], 15.0, 2.3, 45.0)
    variants = {name: make_distillation(name, prior) for name in ("sds", "csd", "nfsd", "vsd")}
    tally = {"calls": 0, "rows": 0}
    _count(variants["vsd"].phi, tally)
    _count_predictions(prior, tally)  # the prior's UNet runs as a trace, so no module hook
    runs: dict[str, tuple[list[int], Callable[[], object]]] = {}
    t = torch.tensor([300, 700])
    for name, d in variants.items():
        runs[name] = ([300, 700], _call(d, z, text, t, eps, cameras))
    vsd = variants["vsd"]
    runs["vsd update"] = ([300, 700], lambda: vsd.update(z, text, t, cameras=cameras))
    ism = make_distillation("ism", prior)
    for pair in ([250, 450], [700, 900]):
        runs[f"ism t={pair}"] = (pair, _call(ism, z, text, torch.tensor(pair), eps, cameras))
    rows = []
    for name, (pair, fn) in runs.items():
        tally.update(calls=0, rows=0)
        fn()
        rows.append({"name": name, "t": pair, "calls": tally["calls"], "rows": tally["rows"]})
    times = median_ms({name: fn for name, (_, fn) in runs.items()}, reps=reps, warmup=2)
    for row in rows:
        row["ms"] = round(times[row["name"]], 2)
    return rows


def _call(d, z, text, t, eps, cameras) -> Callable[[], object]:
    return lambda: d.gradient(z, text, t, noise=eps, cameras=cameras)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=15, help="alternated timed repeats")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    rows = cases(args.reps)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'variant':<18} {'t':<11} {'U-Net calls':>11} {'rows':>5} {'median ms':>10}")
    for r in rows:
        print(f"{r['name']:<18} {str(r['t']):<11} {r['calls']:>11} {r['rows']:>5} {r['ms']:>10}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
