"""Benchmark scene and timing for ray marching: Warp ``march_rays`` vs its torch twin.

``make_benchmark_rays`` builds one training-like camera (the benchmark's distribution: azimuth
in [-180, 180), elevation in [-10, 80], distance in [2.0, 2.6], fovy in [40, 50]; pixel centres
of a square image, the first ``n_rays`` of them) looking at the origin, and an occupancy mask of
the requested fraction: the cells nearest the origin (a ball, the shape of a typical object).
``time_march`` times both implementations side by side (median of repeats after warm-up) and
``benchmark_march`` runs the default case: 4096 rays through a 10%-occupied 64^3 grid.
"""

from __future__ import annotations

import math
import statistics
import time
from collections.abc import Callable
from typing import NamedTuple

import torch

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


def _uniform(generator: torch.Generator, low: float, high: float) -> float:
    return low + (high - low) * float(torch.rand((), generator=generator))


def make_benchmark_rays(
    n_rays: int = 4096,
    resolution: int = 64,
    occupied_fraction: float = 0.1,
    generator: torch.Generator | None = None,
) -> MarchScene:
    """One random training camera's rays and a ball-shaped mask with ``occupied_fraction``."""
    az = math.radians(_uniform(generator, -180.0, 180.0))
    el = math.radians(_uniform(generator, -10.0, 80.0))
    dist = _uniform(generator, 2.0, 2.6)
    fovy = math.radians(_uniform(generator, 40.0, 50.0))
    eye = (
        torch.tensor([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        * dist
    )
    forward = -eye / eye.norm()
    right = torch.linalg.cross(forward, torch.tensor([0.0, 0.0, 1.0]))
    right = right / right.norm()
    up = torch.linalg.cross(right, forward)
    side = math.ceil(math.sqrt(n_rays))
    pix = (torch.arange(side, dtype=torch.float32) + 0.5) / side * 2 - 1
    half = math.tan(fovy / 2)
    v, u = torch.meshgrid(-pix * half, pix * half, indexing="ij")
    dirs = forward + u.reshape(-1, 1) * right + v.reshape(-1, 1) * up
    dirs = (dirs / dirs.norm(dim=1, keepdim=True))[:n_rays].contiguous()
    centres = (torch.arange(resolution, dtype=torch.float32) + 0.5) / resolution * 2 - 1
    x, y, z = torch.meshgrid(centres, centres, centres, indexing="ij")
    radius = (x * x + y * y + z * z).sqrt()
    cut = torch.quantile(radius.reshape(-1)[::7], occupied_fraction)
    occ = (radius <= cut).to(torch.uint8)
    origins = eye.expand(n_rays, 3).contiguous()
    return MarchScene(origins, dirs, occ, marching.DEFAULT_AABB)


def _median_ms(fn: Callable[[], object], repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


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
    timings = {"warp_ms": _median_ms(lambda: marching.march_rays(*args, **kw), repeats, warmup)}
    split = marching.SPLIT_MIN_RAYS
    try:
        marching.SPLIT_MIN_RAYS = 0
        timings["warp_1thread_ms"] = _median_ms(
            lambda: marching.march_rays(*args, **kw), repeats, warmup
        )
    finally:
        marching.SPLIT_MIN_RAYS = split
    timings["twin_ms"] = _median_ms(
        lambda: twin.march_rays(*args[:3], torch.tensor(scene.aabb), step_size, **kw),
        max(repeats // 2, 1),
        1,
    )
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
