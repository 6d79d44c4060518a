"""Ground-truth SDF scenes: primitives against analytic values, Warp against the torch twin,
analytic renders of a sphere, opacity at the evaluation cameras, the catalogue picture."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from warpnerf.cameras import Cameras, evaluation_cameras, generate_rays
from warpnerf.catalogue import PART_TYPES, load_catalogue, parse_scene
from warpnerf.catalogue_png import catalogue_image, write_catalogue_png
from warpnerf.kernels import sdf_scene as kernels
from warpnerf.ops.sdf_scene import render_scene, scene_sdf, trace_scene_rays
from warpnerf.twins import sdf_scene as twin

CATALOGUE = load_catalogue()
SHARED_PICTURE = (
    Path(__file__).resolve().parents[1] / ".." / "shared" / "benchmark" / "catalogue.png"
)


def _scene(*parts: dict):
    raw = {"id": "t", "prompt": "t", "group": "test", "symmetric": True, "parts": list(parts)}
    for p in raw["parts"]:
        p.setdefault("color", [0.5, 0.5, 0.5])
    return parse_scene(raw)


def _sdf(scene, points, device):
    return scene_sdf(scene, torch.as_tensor(points, dtype=torch.float32, device=device))


def test_type_codes_mirror_the_kernels():
    codes = [kernels.SPHERE, kernels.ELLIPSOID, kernels.BOX, kernels.CAPSULE,
             kernels.ROUNDCONE, kernels.CYLINDER, kernels.TORUS]  # fmt: skip
    assert [PART_TYPES.index(n) for n in PART_TYPES] == [int(c) for c in codes]
    assert PART_TYPES[int(kernels.ROUNDCONE)] == "roundcone"


def test_sphere_and_ellipsoid_distances(device):
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(200, 3, generator=gen) * 2 - 1
    sphere = _scene({"type": "sphere", "center": [0.1, -0.2, 0.3], "radius": 0.4})
    want = (pts - torch.tensor([0.1, -0.2, 0.3])).norm(dim=-1) - 0.4
    torch.testing.assert_close(_sdf(sphere, pts, device)[0].cpu(), want, atol=1e-6, rtol=0)
    ell = _scene({"type": "ellipsoid", "center": [0.0, 0.0, 0.1], "radii": [0.5, 0.3, 0.2]})
    # the bound k0 (k0 - 1) / k1 is exact along the axes and 0 on the surface
    axes = [[0.7, 0, 0.1], [0, -0.4, 0.1], [0, 0, 0.4], [0.25, 0, 0.1], [0, 0, 0.1]]
    d = _sdf(ell, axes, device)[0].cpu()
    torch.testing.assert_close(d, torch.tensor([0.2, 0.1, 0.1, -0.25, -0.2]), atol=1e-6, rtol=0)
    u = torch.nn.functional.normalize(pts, dim=-1)
    surface = u * torch.tensor([0.5, 0.3, 0.2]) + torch.tensor([0.0, 0.0, 0.1])
    assert float(_sdf(ell, surface, device)[0].abs().max()) < 1e-6


def test_rounded_box_distances(device):
    box = _scene({"type": "box", "center": [0, 0, 0], "half": [0.4, 0.3, 0.2], "rounding": 0.05})
    pts = [[0.5, 0, 0], [0, -0.5, 0], [0, 0, 0.25], [0.3, 0.1, 0.0], [0.0, 0.0, 0.0],
           [0.6, 0.5, 0.4]]  # fmt: skip
    corner = math.dist((0.6, 0.5, 0.4), (0.35, 0.25, 0.15)) - 0.05  # to the rounded corner
    want = torch.tensor([0.1, 0.2, 0.05, -0.1, -0.2, corner])
    torch.testing.assert_close(_sdf(box, pts, device)[0].cpu(), want, atol=1e-6, rtol=0)
    # outer half extents: the face centres are on the surface
    faces = [[0.4, 0, 0], [0, 0.3, 0], [0, 0, -0.2]]
    assert float(_sdf(box, faces, device)[0].abs().max()) < 1e-6


def test_capsule_cylinder_torus_distances(device):
    cap = _scene({"type": "capsule", "a": [0, 0, -0.3], "b": [0, 0, 0.3], "radius": 0.1})
    d = _sdf(cap, [[0.5, 0, 0.1], [0, 0, 0.6], [0, 0.3, -0.7], [0, 0, 0]], device)[0].cpu()
    want = torch.tensor([0.4, 0.2, 0.4, -0.1])
    torch.testing.assert_close(d, want, atol=1e-6, rtol=0)
    # a cylinder along an oblique axis: local (radial, axial) offsets map to known distances
    a, axis = torch.tensor([0.1, 0.0, -0.2]), torch.nn.functional.normalize(torch.ones(3), dim=0)
    side = torch.nn.functional.normalize(torch.tensor([1.0, -1.0, 0.0]), dim=0)
    cyl = _scene({"type": "cylinder", "a": a.tolist(), "b": (a + 0.6 * axis).tolist(),
                  "radius": 0.2})  # fmt: skip
    local = [
        (0.5, 0.3, 0.3),
        (0.0, 0.9, 0.3),
        (0.5, 0.9, math.hypot(0.3, 0.3)),
        (0.1, 0.3, -0.1),
        (0.0, 0.05, -0.05),
        (0.25, -0.2, math.hypot(0.05, 0.2)),
    ]
    pts = torch.stack([a + r * side + z * axis for r, z, _ in local])
    want = torch.tensor([w for _, _, w in local])
    torch.testing.assert_close(_sdf(cyl, pts, device)[0].cpu(), want, atol=2e-6, rtol=0)
    tor = _scene({"type": "torus", "center": [0, 0, 0.1], "major": 0.4, "minor": 0.1})
    ring = [[0.4, 0, 0.1], [0, -0.4, 0.1], [0.28284271, 0.28284271, 0.1]]
    torch.testing.assert_close(_sdf(tor, ring, device)[0].cpu(), torch.full((3,), -0.1))
    d = _sdf(tor, [[0, 0, 0.1], [0.4, 0, 0.3], [0.7, 0, 0.1]], device)[0].cpu()
    torch.testing.assert_close(d, torch.tensor([0.3, 0.1, 0.2]), atol=1e-6, rtol=0)


def test_roundcone_is_the_hull_of_its_spheres(device):
    a, b, ra, rb = torch.tensor([0.1, -0.2, -0.3]), torch.tensor([-0.2, 0.3, 0.4]), 0.3, 0.08
    cone = _scene({"type": "roundcone", "a": a.tolist(), "b": b.tolist(), "ra": ra, "rb": rb})
    pts = torch.rand(400, 3, generator=torch.Generator().manual_seed(1)) * 2 - 1
    # outside the hull, the distance is the min over the swept spheres c(t), r(t), t in [0, 1]
    t = torch.linspace(0, 1, 20001)
    centres, radii = a + t[:, None] * (b - a), ra + t * (rb - ra)
    brute = ((pts[:, None] - centres).norm(dim=-1) - radii).amin(dim=1)
    d = _sdf(cone, pts, device)[0].cpu()
    out = brute > 0
    assert int(out.sum()) > 200
    torch.testing.assert_close(d[out], brute[out], atol=1e-5, rtol=0)
    assert bool((d[~out] <= 1e-6).all())
    equal = _scene({"type": "roundcone", "a": a.tolist(), "b": b.tolist(), "ra": 0.1, "rb": 0.1})
    capsule = _scene({"type": "capsule", "a": a.tolist(), "b": b.tolist(), "radius": 0.1})
    torch.testing.assert_close(_sdf(equal, pts, device)[0], _sdf(capsule, pts, device)[0],
                               atol=1e-6, rtol=0)  # fmt: skip


def test_crosshatch_pattern_and_nearest_part_colour(device):
    pine = CATALOGUE.scene("pineapple")
    body, pat = pine.parts[0], pine.parts[0].pattern
    gen = torch.Generator().manual_seed(2)
    u = torch.nn.functional.normalize(torch.randn(300, 3, generator=gen), dim=-1)
    u = u[u[:, 2] < 0.3]  # below the leaves
    pts = u * torch.tensor(body.params["radii"]) + torch.tensor(body.center)
    _, albedo = _sdf(pine, pts, device)
    d = pts - torch.tensor(body.center)
    phi, dz = torch.atan2(d[:, 1], d[:, 0]), d[:, 2]
    s = 0.25 * (1 + torch.sin(pat.n * phi + pat.frequency * dz))
    s = s * (1 + torch.sin(pat.n * phi - pat.frequency * dz))
    want = torch.tensor(body.color) * (1 - pat.amplitude * s)[:, None]
    # float32 sin/atan2 of arguments up to ~30 rad: ~1e-5 differences between libraries
    torch.testing.assert_close(albedo.cpu(), want, atol=5e-5, rtol=0)
    twins = _scene(
        {"type": "sphere", "center": [0, 0, 0], "radius": 0.3, "color": [1, 0, 0]},
        {"type": "sphere", "center": [0, 0, 0], "radius": 0.3, "color": [0, 0, 1]},
    )
    assert _sdf(twins, [[0.3, 0, 0]], device)[1].cpu().tolist() == [[1.0, 0.0, 0.0]]  # ties: first
    frog = CATALOGUE.scene("frog")
    pupil = [[0.44, 0.22, 0.1]]  # front of the pupil: nearer the pupil than the white eye
    assert _sdf(frog, pupil, device)[1].cpu().tolist() == [[pytest.approx(0.05)] * 3]


def test_scene_sdf_matches_twin_and_scenes_stay_in_the_cube(device):
    gen = torch.Generator().manual_seed(4)
    pts = torch.rand(2000, 3, generator=gen) * 2 - 1
    face = torch.rand(6000, 3, generator=gen) * 2 - 1
    axis = torch.arange(6000) % 3
    face[torch.arange(6000), axis] = torch.where(torch.arange(6000) % 2 == 0, 1.0, -1.0)
    for scene in CATALOGUE:
        d, albedo = _sdf(scene, pts, device)
        d_twin, a_twin = twin.scene_sdf(scene, pts)
        # same float32 formulas, different operation order: ~1 ulp of values ~1
        torch.testing.assert_close(d.cpu(), d_twin, atol=2e-6, rtol=0)
        torch.testing.assert_close(albedo.cpu(), a_twin, atol=2e-6, rtol=0)
        assert float(_sdf(scene, face, device)[0].min()) > 0.0, scene.id  # inside [-1, 1]^3
        u = torch.nn.functional.normalize(pts, dim=-1) * scene.bounding_radius
        assert float(_sdf(scene, u, device)[0].min()) >= -1e-6, scene.id


@pytest.mark.parametrize("scene_id", ["cube", "cone", "torus", "frog", "castle", "bluejay"])
def test_render_matches_twin(device, scene_id):
    scene = CATALOGUE.scene(scene_id)
    cams = Cameras(torch.tensor([0.0, 135.0, -100.0], device=device), [15.0, 40.0, -5.0],
                   [2.3, 2.0, 2.6], [45.0, 40.0, 50.0], resolution=16)  # fmt: skip
    got = render_scene(scene, cams)
    want = twin.render_scene(scene, cams.to("cpu"))
    # Hits are the same rays (a flip needs a distance within float32 rounding of HIT_EPS;
    # none in 131k subsamples x 10 scenes measured), so opacity and albedo agree to rounding.
    # Shading differs by the float32 noise of the central-difference normal (SDF rounding
    # ~1e-7 over a 4e-4 stencil, measured max 9e-5 on the whole catalogue at 64x64).
    torch.testing.assert_close(got[1].cpu(), want[1], atol=0, rtol=0)
    torch.testing.assert_close(got[2].cpu(), want[2], atol=1e-5, rtol=0)
    torch.testing.assert_close(got[0].cpu(), want[0], atol=5e-4, rtol=0)
    for t in got:
        assert t.dtype == torch.float32 and not t.requires_grad
        assert t.device == torch.device(device) and float(t.min()) >= 0 and float(t.max()) <= 1


def test_sphere_silhouette_and_shading(device):
    scene = CATALOGUE.scene("sphere")
    radius, dist, res, fovy = 0.55, 2.3, 64, 45.0
    cams = Cameras(torch.zeros(1, device=device), 0.0, dist, fovy, resolution=res)
    _, opacity, albedo = render_scene(scene, cams)
    focal = (res / 2) / math.tan(math.radians(fovy / 2))
    disc_r = focal * math.tan(math.asin(radius / dist))  # silhouette radius in pixels
    c = torch.arange(res, device=device) + 0.5 - res / 2
    disc = (c[None, :] ** 2 + c[:, None] ** 2) <= disc_r**2
    mask = opacity[0] > 0.5
    iou = float((mask & disc).sum()) / float((mask | disc).sum())
    assert iou > 0.97
    assert abs(float(opacity.sum()) - math.pi * disc_r**2) < 0.01 * math.pi * disc_r**2
    torch.testing.assert_close(albedo[0][mask], torch.tensor([0.15, 0.3, 0.85], device=device)
                               .expand(int(mask.sum()), 3))  # fmt: skip
    assert float(albedo[0][opacity[0] == 0].abs().max()) == 0.0
    # the centre pixel of an odd image looks at the origin: normal = camera direction
    cams = Cameras(torch.tensor([0.0, 90.0, 200.0], device=device), [0.0, 15.0, -10.0], dist,
                   fovy, resolution=9)  # fmt: skip
    rgb, opacity, _ = render_scene(scene, cams, supersample=1)
    n = cams.positions / cams.positions.norm(dim=-1, keepdim=True)
    lam = (n * cams.light_directions).sum(-1).clamp_min(0)
    want = torch.tensor([0.15, 0.3, 0.85], device=device) * (0.35 + 0.65 * lam)[:, None]
    # the normal is a central difference on a sphere: error ~1e-4 from float32 rounding
    torch.testing.assert_close(rgb[:, 4, 4], want, atol=3e-4, rtol=0)
    assert float(opacity[:, 4, 4].min()) == 1.0 and float(rgb[:, 0, 0].min()) == 1.0


def test_every_scene_is_framed_by_the_evaluation_cameras(device):
    cams = evaluation_cameras(device)
    for scene in CATALOGUE:
        rgb, opacity, _ = render_scene(scene, cams)
        corners = opacity[:, [0, 0, -1, -1], [0, -1, 0, -1]]
        assert float(corners.abs().max()) == 0.0, scene.id
        assert float(opacity[:, 31:33, 31:33].min()) == 1.0, scene.id
        assert float(rgb[:, [0, 0, -1, -1], [0, -1, 0, -1]].min()) == 1.0, scene.id


def test_threads_agree_and_bad_input(device):
    scene = CATALOGUE.scene("castle")
    cams = evaluation_cameras(device, resolution=24)
    one, two = render_scene(scene, cams, num_threads=1), render_scene(scene, cams, num_threads=2)
    for a, b in zip(one, two, strict=True):
        assert torch.equal(a, b)
    with pytest.raises(TypeError, match="cameras"):
        render_scene(scene, "front")
    with pytest.raises(ValueError, match="resolution"):
        render_scene(scene, cams, 0)
    with pytest.raises(TypeError, match="scene"):
        render_scene("castle", cams)
    with pytest.raises(ValueError, match="points"):
        scene_sdf(scene, torch.zeros(4, 2, device=device))
    with pytest.raises(ValueError, match="points"):
        scene_sdf(scene, torch.full((2, 3), math.nan, device=device))
    with pytest.raises(TypeError, match="points"):
        scene_sdf(scene, torch.zeros(4, 3, dtype=torch.float64, device=device))
    d, a = scene_sdf(scene, torch.zeros(0, 3, device=device))
    assert d.shape == (0,) and a.shape == (0, 3)
    o, dirs = generate_rays(cams, 4)
    with pytest.raises(ValueError, match="lights"):
        trace_scene_rays(scene, o, dirs, torch.zeros(3, 3, device=device))


def test_write_catalogue_png(tmp_path):
    path = write_catalogue_png(tmp_path / "sub" / "catalogue.png", resolution=16, labels=False)
    image = Image.open(path)
    assert image.size == (9 * 16, 10 * 16) and image.mode == "RGB"
    pixels = image.load()
    assert pixels[0, 0] == (255, 255, 255)
    assert pixels[8, 8][0] > 100 and pixels[8, 8][2] < 80  # the red cube at azimuth 0
    labelled = Image.open(write_catalogue_png(tmp_path / "labelled.png", resolution=16))
    assert labelled.width > 9 * 16 and labelled.height > 10 * 16
    assert not list(tmp_path.glob("**/.catalogue-*"))
    with pytest.raises(ValueError, match=".png"):
        write_catalogue_png(tmp_path / "catalogue.jpg", resolution=16)


def test_catalogue_matches_the_shared_reference_picture():
    if not SHARED_PICTURE.exists():
        pytest.skip("no shared/benchmark/catalogue.png next to the repository")
    ref = np.asarray(Image.open(SHARED_PICTURE).convert("RGB"), dtype=np.int16)
    ours = np.asarray(catalogue_image(labels=False), dtype=np.int16)
    assert ours.shape == ref.shape
    off = np.abs(ours - ref).max(axis=-1)
    # Same objects, colours, poses and shading up to 8-bit rounding; the only larger
    # differences are single-subsample hit flips on grazing rays and creases (31 of 368640
    # pixels measured), where the reference's tracer settles differently from ours.
    assert np.abs(ours - ref).mean() < 0.1
    assert int((off > 3).sum()) < 100
