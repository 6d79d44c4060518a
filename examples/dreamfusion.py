"""DreamFusion on the CPU: a prompt becomes a NeRF by score distillation through the VAE.

What it shows: the RGB (albedo) head of the field (TensoRF's vector-matrix factors, the default
backend) is rendered by Warp kernels,
shaded with albedo / Lambertian / textureless shading, encoded by the prior's VAE *with
gradient*, and pushed by the SDS gradient of the embedded latent diffusion prior. Compare
``latent_nerf.py``: the same loop, but the field renders the prior's latents directly and there
is no VAE in the loop.

    python examples/dreamfusion.py --prompt "a red cube" --out runs/df-cube

Writes the run folder (config.json, checkpoint.pt, metrics.jsonl, turntable.gif, mesh.ply,
summary.json) and prints the benchmark's scores when the prompt is in the catalogue.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from warpnerf.prior.interface import load_prior
from warpnerf.run import generate
from warpnerf.tensorf import TensoRFConfig
from warpnerf.trainer import GenerateConfig

TINY_TENSORF = TensoRFConfig(resolution=16, density_rank=2, appearance_rank=4, appearance_dim=8)


class Example:
    """One DreamFusion run: build the config, train, report."""

    def __init__(
        self, prompt: str, steps: int | None, out: Path, *, device: str, tiny: bool, seed: int
    ):
        if device != "cpu":
            raise ValueError("this example runs on the CPU device (device='cpu')")
        # the default backend (TensoRF's vector-matrix factors); tiny: a seconds-long smoke
        # configuration (the example's test)
        small = dict(batch=1, resolution=16, tensorf=TINY_TENSORF) if tiny else {}
        self.config = GenerateConfig(
            prompt=prompt, method="dreamfusion", steps=steps, seed=seed, **small
        )
        self.out = out
        self.prior = load_prior()

    def run(self, progress: bool = True) -> dict:
        return generate(self.config, self.out, overwrite=True, progress=progress, prior=self.prior)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prompt", default="a red cube")
    parser.add_argument("--steps", type=int, help="default: the method's (DEFAULT_STEPS)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("runs/example-dreamfusion"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--tiny", action="store_true", help="tiny field and images (tests)")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    example = Example(
        args.prompt, args.steps, args.out, device=args.device, tiny=args.tiny, seed=args.seed
    )
    summary = example.run(progress=not args.quiet)
    metrics = summary.get("metrics")
    if metrics:
        print(f"IoU {metrics['iou']:.3f}  PSNR {metrics['psnr']:.2f}  -> {args.out}")
    return summary


if __name__ == "__main__":
    main()
