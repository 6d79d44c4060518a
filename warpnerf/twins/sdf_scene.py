"""Plain-PyTorch twin of warpnerf.kernels.sdf_scene: the same SDFs, tracing and shading.

Written from the catalogue's named part parameters (not from the kernels' packed arrays), so
it also checks the packing. Same constants as the kernels: MAX_STEPS steps, hit when the
distance is below HIT_EPS, central-difference normals with step NORMAL_STEP, tracing clipped
to the sphere of radius ``scene.bounding_radius + BOUND_MARGIN``. Vectorised over rays; the
march updates only the rays still active. The test reference and the benchmark baseline.
"""

from __future__ import annotations

import torch

from warpnerf.cameras import Cameras, generate_rays
from warpnerf.catalogue import Part, Scene

MAX_STEPS = 256
HIT_EPS = 1.0e-4
NORMAL_STEP = 2.0e-4
AMBIENT, DIFFUSE = 0.35, 0.65
BOUND_MARGIN = 1.0e-2
BACKGROUND = (1.0, 1.0, 1.0)


def _vec(part: Part, name: str, like: torch.Tensor) -> torch.Tensor:
    return torch.tensor(part.params[name], dtype=like.dtype, device=like.device)


def _axial_radial(p: torch.Tensor, a: torch.Tensor, b: torch.Tensor):
    length = (b - a).norm()
    u = (b - a) / length
    pa = p - a
    x = pa @ u
    return x, (pa - x[..., None] * u).norm(dim=-1), length


def part_sdf(part: Part, p: torch.Tensor) -> torch.Tensor:
    """Signed distance [...] of points p [..., 3] to one primitive."""
    kind, prm = part.type, part.params
    if kind in ("sphere", "ellipsoid", "box", "torus"):
        q = p - _vec(part, "center", p)
    if kind == "sphere":
        return q.norm(dim=-1) - prm["radius"]
    if kind == "ellipsoid":
        r = _vec(part, "radii", p)
        k1 = (q / (r * r)).norm(dim=-1)
        k0 = (q / r).norm(dim=-1)
        inside = torch.full_like(k0, -min(prm["radii"]))
        return torch.where(k1 == 0, inside, k0 * (k0 - 1) / k1.where(k1 != 0, 1.0))
    if kind == "box":
        rnd = prm["rounding"]
        w = q.abs() - (_vec(part, "half", p) - rnd)
        return w.clamp_min(0).norm(dim=-1) + w.amax(dim=-1).clamp_max(0) - rnd
    if kind == "torus":
        ring = q[..., :2].norm(dim=-1) - prm["major"]
        return torch.stack([ring, q[..., 2]], -1).norm(dim=-1) - prm["minor"]
    a, b = _vec(part, "a", p), _vec(part, "b", p)
    if kind == "capsule":
        ba = b - a
        h = (((p - a) @ ba) / (ba @ ba)).clamp(0, 1)
        return (p - a - h[..., None] * ba).norm(dim=-1) - prm["radius"]
    x, y, length = _axial_radial(p, a, b)
    if kind == "cylinder":
        dx = (x - 0.5 * length).abs() - 0.5 * length
        dy = y - prm["radius"]
        outside = torch.stack([dx, dy], -1).clamp_min(0).norm(dim=-1)
        return outside + torch.maximum(dx, dy).clamp_max(0)
    ra, rb = prm["ra"], prm["rb"]
    sin_t = (ra - rb) / length
    cos_t = (1 - sin_t * sin_t).clamp_min(0).sqrt()
    s = x * cos_t - y * sin_t
    near_a = (x * x + y * y).sqrt() - ra
    near_b = ((x - length) ** 2 + y * y).sqrt() - rb
    side = x * sin_t + y * cos_t - ra
    return torch.where(s < 0, near_a, torch.where(s > length * cos_t, near_b, side))


def nearest(scene: Scene, p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Union distance [...] and index of the nearest part [...] (ties: the first part)."""
    d = torch.stack([part_sdf(part, p) for part in scene.parts], -1)
    return d.min(dim=-1)  # torch.min returns the first index among equal minima


def part_albedo(part: Part, p: torch.Tensor) -> torch.Tensor:
    """Albedo [..., 3] of one part at p [..., 3] (crosshatch applied)."""
    color = torch.tensor(part.color, dtype=p.dtype, device=p.device).expand(p.shape)
    pat = part.pattern
    if pat is None or pat.amplitude <= 0:
        return color
    d = p - torch.tensor(part.center, dtype=p.dtype, device=p.device)
    phi = torch.atan2(d[..., 1], d[..., 0])
    s = 0.25 * (1 + torch.sin(pat.n * phi + pat.frequency * d[..., 2]))
    s = s * (1 + torch.sin(pat.n * phi - pat.frequency * d[..., 2]))
    return color * (1 - pat.amplitude * s)[..., None]


def scene_sdf(scene: Scene, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Union distance [...] and nearest part's albedo [..., 3] at points [..., 3]."""
    dist, index = nearest(scene, points)
    albedo = torch.zeros(points.shape, dtype=points.dtype, device=points.device)
    for k, part in enumerate(scene.parts):
        mask = index == k
        albedo[mask] = part_albedo(part, points[mask])
    return dist, albedo


def normals(scene: Scene, p: torch.Tensor) -> torch.Tensor:
    """Unit outward normals [M, 3]: central differences of the union SDF."""
    eye = torch.eye(3, dtype=p.dtype, device=p.device) * NORMAL_STEP
    plus = nearest(scene, p[:, None, :] + eye)[0]
    minus = nearest(scene, p[:, None, :] - eye)[0]
    g = plus - minus
    return g / g.norm(dim=-1, keepdim=True)


def trace(scene: Scene, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Sphere trace rays o, d [M, 3]; returns (hit [M] bool, t [M])."""
    bound = scene.bounding_radius + BOUND_MARGIN
    b = (o * d).sum(-1)
    disc = b * b - ((o * o).sum(-1) - bound * bound)
    root = disc.clamp_min(0).sqrt()
    t = (-b - root).clamp_min(0)
    t_far = -b + root
    hit = torch.zeros_like(b, dtype=torch.bool)
    active = torch.nonzero(disc > 0).squeeze(-1)
    for _ in range(MAX_STEPS):
        active = active[t[active] <= t_far[active]]
        if active.numel() == 0:
            break
        dist = nearest(scene, o[active] + d[active] * t[active, None])[0]
        done = dist < HIT_EPS
        hit[active[done]] = True
        active = active[~done]
        t[active] = t[active] + dist[~done]
    return hit, t


def trace_scene_rays(
    scene: Scene, origins: torch.Tensor, directions: torch.Tensor, lights: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Twin of ``warpnerf.ops.sdf_scene.trace_scene_rays`` (rays [N, ..., 3], lights [N, 3])."""
    shape = origins.shape[:-1]
    o, d = origins.reshape(-1, 3), directions.reshape(-1, 3)
    light = lights[:, None, :].expand(shape[0], o.shape[0] // shape[0], 3).reshape(-1, 3)
    hit, t = trace(scene, o, d)
    p = o[hit] + d[hit] * t[hit, None]
    _, albedo_hit = scene_sdf(scene, p)
    n = normals(scene, p)
    shade = AMBIENT + DIFFUSE * (n * light[hit]).sum(-1).clamp_min(0)
    rgb = torch.tensor(BACKGROUND, dtype=o.dtype, device=o.device).repeat(o.shape[0], 1)
    rgb[hit] = albedo_hit * shade[:, None]
    albedo = torch.zeros_like(o)
    albedo[hit] = albedo_hit
    return rgb.view(*shape, 3), hit.to(o.dtype).view(shape), albedo.view(*shape, 3)


def render_scene(
    scene: Scene, cameras: Cameras, resolution: int | None = None, *, supersample: int = 2
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Twin of ``warpnerf.ops.sdf_scene.render_scene``: rgb, opacity, albedo [N, H, W, ...]."""
    s = supersample
    origins, directions = generate_rays(cameras, resolution, s)
    rgb, hit, albedo = trace_scene_rays(
        scene, origins.float(), directions.float(), cameras.light_directions.float()
    )
    n, hs, ws = hit.shape
    h, w = hs // s, ws // s
    count = hit.view(n, h, s, w, s).sum(dim=(2, 4))
    rgb = rgb.view(n, h, s, w, s, 3).mean(dim=(2, 4))
    albedo = albedo.view(n, h, s, w, s, 3).sum(dim=(2, 4)) / count.clamp_min(1)[..., None]
    return rgb.clamp(0, 1), count / (s * s), albedo.clamp(0, 1)
