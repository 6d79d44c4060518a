"""Benchmark scene and timing for ray marching: Warp ``march_rays`` vs its torch twin.

``make_benchmark_rays`` draws one camera from the benchmark's training distribution
(``warpnerf.cameras.sample_training_cameras``) and takes the first ``n_rays`` pixel rays of a
square image, and an occupancy mask of
the requested fraction: the cells nearest the origin (a ball, the shape of a typical object).
``time_march`` times both implementations side by side (median of repeats after warm-up) and
``benchmark_march`` runs the default case: 4096 rays through a 10%-occupied 64^3 grid.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from warpnerf.bench.timing import median_ms
from warpnerf.cameras import generate_rays, sample_training_cameras
from warpnerf.ops import marching
from warpnerf.twins import march as twin

#: Instant-NGP's step: 1024 steps across the diagonal of the [-1, 1]^3 box.
STEP_SIZE = 2 * math.sqrt(3) / 1024


class MarchScene(NamedTuple):
    """Rays and a grid to march them through."""

    origins: torch.Tensor  #: [R, 3] float32
    directions: torch.Tensor  #: [R, 3] float32 unit
    occupancy: torch.Tensor  #: [res, res, res] uint8
    aabb: tuple[float, ...]  #: the box, (-1, -1, -1, 1, 1, 1)


def make_benchmark_rays(
    n_rays: int = 4096,
    resolution: int = 64,
    occupied_fraction: float = 0.1,
    generator: torch.Generator | None = None,
) -> MarchScene:
    """One random training camera's rays and a ball-shaped mask with ``occupied_fraction``."""
    side = math.ceil(math.sqrt(n_rays))
    camera = sample_training_cameras(1, generator, resolution=side)
    origins, directions = (r.reshape(-1, 3)[:n_rays].contiguous() for r in generate_rays(camera))
    centres = (torch.arange(resolution, dtype=torch.float32) + 0.5) / resolution * 2 - 1
    x, y, z = torch.meshgrid(centres, centres, centres, indexing="ij")
    radius = (x * x + y * y + z * z).sqrt()
    cut = torch.quantile(radius.reshape(-1)[::7], occupied_fraction)
    occ = (radius <= cut).to(torch.uint8)
    return MarchScene(origins, directions, occ, marching.DEFAULT_AABB)


def time_march(
    scene: MarchScene,
    step_size: float = STEP_SIZE,
    *,
    cone_angle: float = 0.0,
    max_samples: int = 1024,
    repeats: int = 7,
    warmup: int = 2,
) -> tuple[marching.PackedSamples, dict[str, float]]:
    """Time Warp march (two threads and one) and the twin on a scene; median ms of ``repeats``.

    Returns:
        The Warp samples and {"warp_ms", "warp_1thread_ms", "twin_ms", "samples",
        "occupied_fraction"}; raises AssertionError if Warp and the twin disagree.
    """
    args = (scene.origins, scene.directions, scene.occupancy, scene.aabb, step_size)
    kw = {"cone_angle": cone_angle, "max_samples": max_samples}
    samples = marching.march_rays(*args, **kw)
    reference = twin.march_rays(*args[:3], torch.tensor(scene.aabb), step_size, **kw)
    if not all(torch.equal(a, b) for a, b in zip(samples, reference, strict=True)):
        raise AssertionError("Warp march and the torch twin disagree")
    split, box = marching.SPLIT_MIN_RAYS, torch.tensor(scene.aabb)

    def one_thread() -> None:
        try:
            marching.SPLIT_MIN_RAYS = 0
            marching.march_rays(*args, **kw)
        finally:
            marching.SPLIT_MIN_RAYS = split

    ms = median_ms(
        {
            "warp_ms": lambda: marching.march_rays(*args, **kw),
            "warp_1thread_ms": one_thread,
            "twin_ms": lambda: twin.march_rays(*args[:3], box, step_size, **kw),
        },
        repeats,
        warmup,
    )
    timings = dict(ms)
    timings["samples"] = float(samples.t_starts.shape[0])
    timings["occupied_fraction"] = float(scene.occupancy.float().mean())
    return samples, timings


def benchmark_march(
    n_rays: int = 4096, resolution: int = 64, occupied_fraction: float = 0.1, seed: int = 0
) -> tuple[marching.PackedSamples, dict[str, float]]:
    """The default case: ``n_rays`` rays through a ``resolution``^3 grid ~10% occupied."""
    generator = torch.Generator().manual_seed(seed)
    scene = make_benchmark_rays(n_rays, resolution, occupied_fraction, generator)
    return time_march(scene)


if __name__ == "__main__":
    _, result = benchmark_march()
    print({k: round(v, 3) for k, v in result.items()})
