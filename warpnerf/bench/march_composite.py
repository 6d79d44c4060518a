"""Benchmark of one rendering pass without a field: march + composite forward + backward.

4096 rays of a training camera through a 64^3 occupancy grid that is ~10% occupied (the
scene of ``warpnerf.bench.marching``), random densities and RGB per sample, and the gradient
of a random linear function of colour and opacity back to the samples. The Warp path is
``march_rays`` + ``composite`` (hand-written backward); the twin path is the torch twin of the
marcher + the padded-layout torch compositor differentiated by autograd.
"""

from __future__ import annotations

import torch

from warpnerf import packing
from warpnerf.bench.marching import STEP_SIZE, make_benchmark_rays
from warpnerf.bench.timing import median_ms
from warpnerf.ops.compositing import composite
from warpnerf.ops.marching import march_rays
from warpnerf.twins import march as twin_march
from warpnerf.twins.composite import composite_padded


def _values(n_samples: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    sigmas = torch.rand(n_samples, generator=generator) * 40.0
    rgb = torch.rand(n_samples, 3, generator=generator)
    return sigmas, rgb


def bench_march_composite(
    n_rays: int = 4096, resolution: int = 64, occupied: float = 0.1, reps: int = 7, seed: int = 0
) -> dict[str, float]:
    """Median ms of march + composite + backward, Warp vs twin, and the speed-up.

    Returns:
        {"warp_ms", "twin_ms", "speedup", "warp_march_ms", "warp_composite_fwd_bwd_ms",
        "samples", "occupied_fraction"}.
    """
    torch.set_num_threads(2)
    gen = torch.Generator().manual_seed(seed)
    scene = make_benchmark_rays(n_rays, resolution, occupied, gen)
    aabb = torch.tensor(scene.aabb)
    samples = march_rays(scene.origins, scene.directions, scene.occupancy, scene.aabb, STEP_SIZE)
    sigmas, rgb = _values(samples.t_starts.shape[0], gen)
    g_color = torch.randn(n_rays, 3, generator=gen)
    g_opacity = torch.randn(n_rays, generator=gen)
    white = torch.ones(3)

    def composite_warp(s) -> None:
        sig, col = sigmas.requires_grad_(), rgb.requires_grad_()
        out = composite(sig, col, s.t_starts, s.t_ends, s.ray_indices, s.packed_info, white)
        torch.autograd.backward([out.color, out.opacity], [g_color, g_opacity])
        sig.grad = col.grad = None

    def warp() -> None:
        s = march_rays(scene.origins, scene.directions, scene.occupancy, scene.aabb, STEP_SIZE)
        composite_warp(s)

    def twin() -> None:
        _, t0, t1, info = twin_march.march_rays(
            scene.origins, scene.directions, scene.occupancy, aabb, STEP_SIZE
        )
        sig, col = sigmas.requires_grad_(), rgb.requires_grad_()
        pad = [packing.packed_to_padded(v, info)[0] for v in (sig, col, t0, t1)]
        mask = packing.packed_to_padded(t0, info)[1]
        color, opacity, _, _ = composite_padded(*pad, mask, white)
        torch.autograd.backward([color, opacity], [g_color, g_opacity])
        sig.grad = col.grad = None

    def march_only() -> None:
        march_rays(scene.origins, scene.directions, scene.occupancy, scene.aabb, STEP_SIZE)

    times = median_ms(
        {
            "warp": warp,
            "twin": twin,
            "march": march_only,
            "composite": lambda: composite_warp(samples),
        },
        reps,
    )
    return {
        "warp_ms": times["warp"],
        "twin_ms": times["twin"],
        "speedup": times["twin"] / times["warp"],
        "warp_march_ms": times["march"],
        "warp_composite_fwd_bwd_ms": times["composite"],
        "samples": float(samples.t_starts.shape[0]),
        "occupied_fraction": float(scene.occupancy.float().mean()),
    }
