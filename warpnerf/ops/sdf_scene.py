"""Ground-truth renders and SDF queries of catalogue scenes (Warp kernels, not differentiable).

``render_scene`` is what the benchmark calls a ground-truth image: every pixel is sampled by
s x s subsample rays (s = 2 by default; layout in ``warpnerf.cameras``) and

- ``opacity`` = fraction of the pixel's subsamples that hit the object (soft foreground mask);
- ``rgb`` = mean of the s*s subsample colours, a miss counting as the white background, i.e.
  the shaded colour composited on white;
- ``albedo`` = mean albedo over the subsamples that hit (not premultiplied by opacity); where
  no subsample hits it is 0. ``albedo * opacity + (1 - opacity)`` composites it on white.

Work is split into contiguous blocks of rays (or points), one Python thread per block: Warp's
CPU launches release the GIL and each block writes its own outputs. All outputs are float32
and do not require grad.
"""

from __future__ import annotations

import torch
import warp as wp

from warpnerf import _wp
from warpnerf._checks import check_int, check_tensor
from warpnerf.cameras import Cameras, generate_rays
from warpnerf.catalogue import Scene
from warpnerf.kernels import sdf_scene as kernels

#: Margin added to the scene's bounding radius for the tracing sphere (world units).
BOUND_MARGIN = 1.0e-2
BACKGROUND = (1.0, 1.0, 1.0)
_MIN_ITEMS_PER_THREAD = 4096


def pack_scene(scene: Scene, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """The flat per-part tensors the kernels read (layout in ``warpnerf.kernels.sdf_scene``).

    Returns:
        codes [P] int32; v0, v1, colors, centers [P, 3]; scalars [P, 2];
        patterns [P, 3] = (amplitude, n, frequency), amplitude 0 for none. float32.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a warpnerf.catalogue.Scene, got {type(scene).__name__}")
    rows = {k: [] for k in ("codes", "v0", "v1", "scalars", "colors", "patterns", "centers")}
    for part in scene.parts:
        code, v0, v1, scalars = part.packed()
        pattern = part.pattern
        rows["codes"].append(code)
        rows["v0"].append(v0)
        rows["v1"].append(v1)
        rows["scalars"].append(scalars)
        rows["colors"].append(part.color)
        rows["patterns"].append(
            (0.0, 0.0, 0.0)
            if pattern is None
            else (pattern.amplitude, pattern.n, pattern.frequency)
        )
        rows["centers"].append(part.center)
    out = {k: torch.tensor(v, dtype=torch.float32, device=device) for k, v in rows.items()}
    out["codes"] = out["codes"].to(torch.int32)
    return out


def _parts_struct(scene: Scene, tensors: dict[str, torch.Tensor]) -> kernels.SdfParts:
    parts = kernels.SdfParts()
    parts.codes = _wp.to_wp(tensors["codes"])
    for name in ("v0", "v1", "colors", "patterns", "centers"):
        setattr(parts, name, _wp.to_wp(tensors[name], dtype=wp.vec3))
    parts.scalars = _wp.to_wp(tensors["scalars"], dtype=wp.vec2)
    parts.bound = float(scene.bounding_radius + BOUND_MARGIN)
    return parts


def _launch_blocks(launch, total: int, threads: int) -> None:
    """Call ``launch(offset, count)`` on ``threads`` contiguous blocks covering [0, total)."""
    threads = max(1, min(threads, total // _MIN_ITEMS_PER_THREAD))
    bounds = [total * k // threads for k in range(threads + 1)]
    blocks = [(lo, hi - lo) for lo, hi in zip(bounds[:-1], bounds[1:], strict=True) if hi > lo]
    if len(blocks) == 1:
        launch(*blocks[0])
        return
    _wp.run_parallel([lambda lo=lo, n=n: launch(lo, n) for lo, n in blocks])


def trace_scene_rays(
    scene: Scene,
    origins: torch.Tensor,
    directions: torch.Tensor,
    lights: torch.Tensor,
    *,
    num_threads: int = 2,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Sphere trace and shade arbitrary rays, grouped in images that share one light.

    Args:
        scene: the catalogue scene.
        origins, directions: [N, ..., 3] float32 (directions unit length), N images.
        lights: [N, 3] float32 unit vectors towards the light of each image.
        num_threads: Python threads (contiguous blocks of rays).

    Returns:
        rgb [N, ..., 3] (background where missed), hit [N, ...] in {0, 1},
        albedo [N, ..., 3] (0 where missed). Not differentiable.
    """
    check_tensor("origins", origins, dtypes=(torch.float32,), finite=True)
    if origins.dim() < 2 or origins.shape[-1] != 3:
        raise ValueError(f"origins must have shape [N, ..., 3], got {list(origins.shape)}")
    check_tensor(
        "directions",
        directions,
        shape=tuple(origins.shape),
        dtypes=(torch.float32,),
        device=origins.device,
        finite=True,
    )
    check_tensor(
        "lights",
        lights,
        shape=(origins.shape[0], 3),
        dtypes=(torch.float32,),
        device=origins.device,
        finite=True,
    )
    check_int("num_threads", num_threads, low=1, high=64)
    device = origins.device
    tensors = pack_scene(scene, device)
    parts = _parts_struct(scene, tensors)
    shape = tuple(origins.shape[:-1])
    total = origins[..., 0].numel()
    rgb = torch.empty(*shape, 3, dtype=torch.float32, device=device)
    hit = torch.empty(*shape, dtype=torch.float32, device=device)
    albedo = torch.empty(*shape, 3, dtype=torch.float32, device=device)
    if total == 0:
        return rgb, hit, albedo
    per_image = total // shape[0]
    args = [_wp.to_wp(t.reshape(-1, 3), dtype=wp.vec3) for t in (origins, directions, lights)]
    outs = [
        _wp.to_wp(rgb.view(-1, 3), dtype=wp.vec3),
        _wp.to_wp(hit.view(-1)),
        _wp.to_wp(albedo.view(-1, 3), dtype=wp.vec3),
    ]
    wp_device = _wp.wp_device(device)
    _wp.load_module(kernels, wp_device)

    def launch(offset: int, count: int) -> None:
        wp.launch(
            kernels.trace_rays,
            dim=count,
            device=wp_device,
            record_tape=False,
            inputs=[parts, *args, per_image, offset, wp.vec3(*BACKGROUND)],
            outputs=outs,
        )

    _launch_blocks(launch, total, num_threads if device.type == "cpu" else 1)
    return rgb, hit, albedo


def render_scene(
    scene: Scene,
    cameras: Cameras,
    resolution: int | None = None,
    *,
    supersample: int = 2,
    num_threads: int = 2,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Ground-truth images of a catalogue scene (module docstring: what each output holds).

    Args:
        scene: the catalogue scene.
        cameras: N cameras (their device is where the kernels run).
        resolution: image side in pixels; default ``cameras.resolution``.
        supersample: subsamples per pixel side (the benchmark uses 2).
        num_threads: Python threads on the CPU (contiguous blocks of rays).

    Returns:
        rgb [N, H, W, 3], opacity [N, H, W], albedo [N, H, W, 3]: float32 in [0, 1], H = W =
        resolution. Not differentiable.
    """
    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras must be warpnerf.cameras.Cameras, got {type(cameras).__name__}")
    res = cameras.resolution if resolution is None else check_int("resolution", resolution, low=1)
    s = check_int("supersample", supersample, low=1, high=16)
    origins, directions = generate_rays(cameras, res, s)
    lights = cameras.light_directions.float()
    rgb, hit, albedo = trace_scene_rays(
        scene, origins.float(), directions.float(), lights, num_threads=num_threads
    )
    return downsample(rgb, hit, albedo, s)


def downsample(
    rgb: torch.Tensor, hit: torch.Tensor, albedo: torch.Tensor, s: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Average s x s subsample blocks: [N, sH, sW, ...] -> pixels (module docstring rules)."""
    n, hs, ws = hit.shape
    h, w = hs // s, ws // s
    rgb = rgb.view(n, h, s, w, s, 3).mean(dim=(2, 4))
    count = hit.view(n, h, s, w, s).sum(dim=(2, 4))
    albedo = albedo.view(n, h, s, w, s, 3).sum(dim=(2, 4)) / count.clamp_min(1.0)[..., None]
    return rgb.clamp(0.0, 1.0), count / (s * s), albedo.clamp(0.0, 1.0)


def scene_sdf(
    scene: Scene, points: torch.Tensor, *, num_threads: int = 2
) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance of the scene (min over parts) and the nearest part's albedo.

    Args:
        scene: the catalogue scene.
        points: [..., 3] float32 world positions.
        num_threads: Python threads on the CPU (contiguous blocks of points).

    Returns:
        distance [...] (negative inside; the ellipsoid's is the usual bound, the other
        primitives are exact), albedo [..., 3] (pattern applied). float32, not differentiable.
    """
    check_tensor("points", points, dtypes=(torch.float32,), finite=True)
    if points.dim() < 1 or points.shape[-1] != 3:
        raise ValueError(f"points must have shape [..., 3], got {list(points.shape)}")
    check_int("num_threads", num_threads, low=1, high=64)
    device = points.device
    tensors = pack_scene(scene, device)  # kept alive for the launches
    parts = _parts_struct(scene, tensors)
    distance = torch.empty(points.shape[:-1], dtype=torch.float32, device=device)
    albedo = torch.empty(points.shape, dtype=torch.float32, device=device)
    total = distance.numel()
    if total == 0:
        return distance, albedo
    pts = _wp.to_wp(points.reshape(-1, 3), dtype=wp.vec3)
    outs = [_wp.to_wp(distance.view(-1)), _wp.to_wp(albedo.view(-1, 3), dtype=wp.vec3)]
    wp_device = _wp.wp_device(device)
    _wp.load_module(kernels, wp_device)

    def launch(offset: int, count: int) -> None:
        wp.launch(
            kernels.query_points,
            dim=count,
            device=wp_device,
            record_tape=False,
            inputs=[parts, pts, offset],
            outputs=outs,
        )

    _launch_blocks(launch, total, num_threads if device.type == "cpu" else 1)
    return distance, albedo
