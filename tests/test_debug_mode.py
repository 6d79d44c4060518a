"""Every kernel family once under Warp's debug mode (bounds-checked array access), in a subprocess.

Debug-mode bounds checks abort the whole process on an out-of-bounds access, so the kernels run
in a child Python with ``wp.config.mode = "debug"`` and its own kernel cache; the test passes
only if the child gets through every op (forward and backward) and exits cleanly.
"""

import os
import subprocess
import sys
import textwrap

import pytest

SCRIPT = textwrap.dedent(
    """
    import warp as wp
    wp.config.mode = "debug"
    import torch
    from warpnerf.cameras import evaluation_cameras
    from warpnerf.catalogue import load_catalogue
    from warpnerf.occupancy_grid import OccupancyGrid
    from warpnerf.ops.compositing import composite
    from warpnerf.ops.hash_encoding import HashEncoding, HashGridConfig
    from warpnerf.ops.sdf_scene import render_scene
    from warpnerf.ops.shading import lambertian_shade, textureless_shade

    gen = torch.Generator().manual_seed(0)
    # two dense and two hashed levels, points on and beyond the cube's faces
    enc = HashEncoding(HashGridConfig(4, 2, 10, 4, 64), gen)
    points = torch.rand(2000, 3, generator=gen) * 1.2 - 0.1
    points.requires_grad_(True)
    enc(points).square().sum().backward()

    grid = OccupancyGrid(16, warmup_steps=4, evaluate_every=1)
    ball = lambda x: 50.0 * (x.norm(dim=-1) < 0.5).float()
    for step in range(6):  # warm-up (all cells) and then random subsets
        grid.update(step, ball, 0.02, generator=gen)
    origins = torch.tensor([[3.0, 0.1, 0.2]]).repeat(300, 1)
    directions = torch.nn.functional.normalize(
        -origins + 0.6 * torch.randn(300, 3, generator=gen), dim=1
    )
    samples = grid.march(origins, directions, 0.02, max_samples=64)
    n = samples.t_starts.shape[0]
    assert n > 0
    sigmas = torch.rand(n, generator=gen).mul(30).requires_grad_(True)
    rgb = torch.rand(n, 3, generator=gen).requires_grad_(True)
    out = composite(sigmas, rgb, samples.t_starts, samples.t_ends, samples.ray_indices,
                    samples.packed_info, torch.ones(3))
    (out.color.sum() + out.opacity.sum() + out.depth.sum() + out.weights.sum()).backward()

    normals = torch.randn(n, 3, generator=gen).requires_grad_(True)
    light = torch.nn.functional.normalize(torch.randn(2, 3, generator=gen), dim=1)
    batch = (samples.ray_indices % 2).int()
    lambertian_shade(rgb, normals, light, batch).sum().backward()
    textureless_shade(normals, light, batch).sum().backward()

    scene = load_catalogue().scene("frog")
    render_scene(scene, evaluation_cameras()[:2], 8)
    print("DEBUG-MODE-OK")
    """
)


@pytest.mark.slow
def test_kernels_run_clean_under_debug_mode(tmp_path):
    env = {"WARP_CACHE_PATH": str(tmp_path / "cache")}
    run = subprocess.run(
        [sys.executable, "-c", SCRIPT],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        timeout=900,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "DEBUG-MODE-OK" in run.stdout
