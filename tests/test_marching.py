"""Ray marching and ray-box intersection: Warp vs the torch twin, properties, bad input.

Samples are compared with ``torch.equal`` (zero tolerance): the kernels are compiled without
floating-point contraction and do the twin's operations in the twin's order, so every t and every
cell decision is bit-identical; empty-space skipping in the kernels must not change a single one.
"""

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from warpnerf import packing
from warpnerf.bench import marching as bench
from warpnerf.ops import marching as ops
from warpnerf.twins import march as twin

pytestmark = pytest.mark.usefixtures("one_torch_thread")


AABB = (-1.0, -0.8, -1.2, 1.1, 0.9, 1.0)
PROPS = settings(max_examples=30, deadline=None)


def _rays(n, seed, dtype=torch.float32, device="cpu"):
    """Random rays: from outside and inside the box, some parallel to axes or on face planes."""
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g, dtype=torch.float64) * 1.8
    o[: n // 4] = torch.rand(n // 4, 3, generator=g, dtype=torch.float64) * 1.6 - 0.8
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    d[n // 2 : n // 2 + n // 8, torch.randint(3, (1,), generator=g)] = 0.0
    d[n // 2 + n // 8 : n // 2 + n // 6, :2] = 0.0
    o[-4:] = torch.tensor([[-3.0, 0.9, 0.0], [0.0, -3.0, 1.0], [1.1, 0.25, -3], [-3, -0.8, -1.2]])
    d[-4:] = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 0, 0]])
    d = d / torch.linalg.vector_norm(d, dim=1, keepdim=True)
    return o.to(dtype=dtype, device=device), d.to(dtype=dtype, device=device)


def _mask(shape, fraction, seed, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(shape, generator=g) < fraction).to(torch.uint8).to(device)


def _twin(o, d, occ, step, **kw):
    return twin.march_rays(
        o, d, occ, torch.tensor(AABB, dtype=o.dtype, device=o.device), step, **kw
    )


def _assert_same(got, want):
    for name, a, b in zip(ops.PackedSamples._fields, got, want, strict=True):
        assert a.dtype == b.dtype, name
        assert torch.equal(a, b), name


def _assert_layout(samples, n_rays, max_samples):
    ray_indices, t_starts, t_ends, info = samples
    assert ray_indices.dtype == torch.int32 and info.dtype == torch.int32
    assert info.shape == (n_rays, 2)
    count = info[:, 1].long()
    assert bool((count >= 0).all()) and bool((count <= max_samples).all())
    assert torch.equal(info[:, 0].long(), torch.cumsum(count, 0) - count)
    rays = torch.arange(n_rays, device=count.device)
    assert torch.equal(ray_indices.long(), torch.repeat_interleave(rays, count))
    assert bool((t_starts < t_ends).all())
    assert not any(t.requires_grad for t in samples)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("cone", [0.0, 0.04])
@pytest.mark.parametrize("max_samples", [1000, 7])
def test_march_matches_twin(device, dtype, cone, max_samples):
    o, d = _rays(400, 1, dtype, device)
    for fraction, seed in ((0.08, 2), (0.5, 3)):
        occ = _mask((13, 9, 16), fraction, seed, device)
        kw = {"cone_angle": cone, "max_samples": max_samples, "max_step_size": 0.06}
        got = ops.march_rays(o, d, occ, AABB, 0.011, **kw)
        _assert_same(got, _twin(o, d, occ, 0.011, **kw))
        _assert_layout(got, o.shape[0], max_samples)
        assert got.t_starts.shape[0] > 0


def test_march_near_far_and_bool_mask(device):
    o, d = _rays(200, 4, device=device)
    occ = _mask((8, 8, 8), 0.3, 5, device)
    got = ops.march_rays(o, d, occ.bool(), AABB, 0.02, near=0.5, far=2.5)
    _assert_same(got, _twin(o, d, occ, 0.02, near=0.5, far=2.5))
    assert float(got.t_starts.min()) >= 0.5 and float(got.t_ends.max()) <= 2.5


def test_two_threads_equal_one(device, monkeypatch):
    o, d = _rays(601, 6, device=device)
    occ = _mask((16, 16, 16), 0.2, 7, device)
    monkeypatch.setattr(ops, "SPLIT_MIN_RAYS", 1)
    split = ops.march_rays(o, d, occ, AABB, 0.01)
    monkeypatch.setattr(ops, "SPLIT_MIN_RAYS", 0)
    _assert_same(split, ops.march_rays(o, d, occ, AABB, 0.01))


def test_grazing_rays_on_cell_planes(device):
    """Rays along cell faces and edges of a checkerboard: skipping must not change samples."""
    res = 8
    planes = torch.linspace(-1, 1, res + 1, dtype=torch.float64)
    g = torch.Generator().manual_seed(8)
    o = planes[torch.randint(res + 1, (300, 3), generator=g)]
    axis = torch.randint(3, (300,), generator=g)
    o[torch.arange(300), axis] = -1.5
    d = torch.zeros(300, 3, dtype=torch.float64)
    d[torch.arange(300), axis] = 1.0
    i, j, k = torch.meshgrid(*[torch.arange(res)] * 3, indexing="ij")
    occ = ((i + j + k) % 2).to(torch.uint8).to(device)
    occ[2:6, 2:6, 2:6] = 0
    box = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    for dtype in (torch.float32, torch.float64):
        oo, dd = o.to(dtype=dtype, device=device), d.to(dtype=dtype, device=device)
        got = ops.march_rays(oo, dd, occ, box, 0.013)
        want = twin.march_rays(oo, dd, occ, torch.tensor(box, dtype=dtype, device=device), 0.013)
        _assert_same(got, want)


def test_rays_through_lattice_points(device):
    """Rays through cell corners (half nudged by 1e-6, half parallel to an axis), 50% masks.

    With no safety margin in the kernels' skipping (SKIP_MARGIN = 0), one of these 30 batches
    (seed 21) mismatches from rounding at a cell face; with the margin all must match exactly.
    """
    res, box = 8, (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    box_t = torch.tensor(box, device=device)
    for seed in range(30):
        g = torch.Generator().manual_seed(seed)
        n = 2000
        o = torch.linspace(-1, 1, res + 1)[torch.randint(res + 1, (n, 3), generator=g)]
        nudge = (torch.rand(n, 3, generator=g) < 0.5) * torch.randn(n, 3, generator=g)
        o = o + nudge * 1e-6
        d = torch.randn(n, 3, generator=g)
        d[torch.rand(n, generator=g) < 0.5, torch.randint(3, (1,), generator=g)] = 0.0
        d = d / d.norm(dim=1, keepdim=True)
        o, d = (o - 3 * d).to(device), d.to(device)
        occ = (torch.rand(res, res, res, generator=g) < 0.5).to(torch.uint8).to(device)
        got = ops.march_rays(o, d, occ, box, 0.0625 / 3)
        _assert_same(got, twin.march_rays(o, d, occ, box_t, 0.0625 / 3))


def test_full_grid_counts_lattice_steps(device):
    o, d = _rays(300, 9, torch.float64, device)
    occ = torch.ones(5, 6, 7, dtype=torch.uint8, device=device)
    step = 0.037
    got = ops.march_rays(o, d, occ, AABB, step, max_samples=40)
    t_near, t_far, hit = ops.ray_aabb_intersect(o, d, AABB)
    steps = torch.ceil((t_far - t_near) / step).long()
    count = got.packed_info[:, 1].long()
    assert torch.equal(count, torch.where(hit, steps.clamp(max=40), torch.zeros_like(steps)))
    ray = got.ray_indices.long()
    k = torch.arange(got.t_starts.shape[0], device=device) - got.packed_info[ray, 0].long()
    assert torch.equal(got.t_starts, t_near[ray] + k.double() * step)
    assert torch.equal(got.t_ends, torch.minimum(t_near[ray] + (k + 1).double() * step, t_far[ray]))


def test_cone_steps(device):
    o, d = _rays(200, 10, device=device)
    occ = torch.ones(4, 4, 4, dtype=torch.uint8, device=device)
    o = o * 3
    got = ops.march_rays(o, d, occ, AABB, 0.01, cone_angle=0.02, max_step_size=0.07)
    dt = got.t_ends - got.t_starts
    last = got.packed_info[:, 0] + got.packed_info[:, 1] - 1
    inner = torch.ones_like(dt, dtype=torch.bool)
    inner[last[got.packed_info[:, 1] > 0].long()] = False
    want = torch.clamp(got.t_starts * 0.02, 0.01, 0.07)
    torch.testing.assert_close(dt[inner], want[inner], rtol=1e-5, atol=1e-6)  # t1 - t0 rounding
    assert bool((dt[inner] > 0.0101).any()) and bool((dt[inner] > 0.0699).any())


def test_empty_grid_and_misses_give_no_samples(device):
    o, d = _rays(100, 11, device=device)
    got = ops.march_rays(o, d, torch.zeros(6, 6, 6, dtype=torch.uint8, device=device), AABB, 0.01)
    assert got.t_starts.shape == (0,) and bool((got.packed_info == 0).all())
    away = torch.tensor([[3.0, 0, 0], [0, 2.0, 2.0], [0, 0, -5.0]], device=device)
    dirs = torch.tensor([[1.0, 0, 0], [0, 1.0, 0], [1.0, 0, 0]], device=device)
    full = torch.ones(6, 6, 6, dtype=torch.uint8, device=device)
    miss = ops.march_rays(away, dirs, full, AABB, 0.01)
    assert miss.t_starts.shape == (0,) and torch.equal(
        miss.packed_info[:, 1].cpu(), torch.zeros(3, dtype=torch.int32)
    )
    none = ops.march_rays(away[:0], dirs[:0], full, AABB, 0.01)
    assert none.packed_info.shape == (0, 2) and none.t_starts.shape == (0,)
    _assert_same(none, _twin(away[:0], dirs[:0], full, 0.01))


def test_ray_aabb_intersect(device):
    o, d = _rays(500, 12, torch.float64, device)
    t_near, t_far, hit = ops.ray_aabb_intersect(o, d, AABB)
    want = twin.ray_aabb_intersect(o, d, torch.tensor(AABB, dtype=torch.float64, device=device))
    for a, b in zip((t_near, t_far, hit), want, strict=True):
        assert torch.equal(a, b)
    inside = (
        (o > torch.tensor(AABB[:3], device=device)) & (o < torch.tensor(AABB[3:], device=device))
    ).all(1)
    assert bool(hit[inside].all()) and bool((t_near[inside] == 0).all())
    mid = o + d * ((t_near + t_far) / 2)[:, None]
    lo, hi = torch.tensor(AABB[:3], device=device), torch.tensor(AABB[3:], device=device)
    assert bool(((mid >= lo - 1e-9) & (mid <= hi + 1e-9)).all(1)[hit].all())
    face = torch.tensor([[-3.0, 0.9, 0.0], [-3.0, 0.95, 0.0]], device=device)
    x = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], device=device)
    t_near, t_far, hit = ops.ray_aabb_intersect(face, x, AABB)
    assert hit.tolist() == [True, False] and t_near.tolist() == [2.0, 0.0]
    assert math.isclose(float(t_far[0]), 4.1, rel_tol=1e-6)


ray = st.tuples(
    st.tuples(*[st.floats(-2.5, 2.5, width=32)] * 3),
    st.tuples(*[st.sampled_from([0.0, 1.0, -1.0, 0.3, -0.7, 1e-3])] * 3),
)


@PROPS
@given(
    rays=st.lists(ray, min_size=1, max_size=12),
    fraction=st.sampled_from([0.0, 0.15, 0.6, 1.0]),
    seed=st.integers(0, 1000),
    step=st.sampled_from([0.009, 0.05, 0.3]),
    cone=st.sampled_from([0.0, 0.1]),
    max_samples=st.integers(1, 50),
)
def test_march_properties(rays, fraction, seed, step, cone, max_samples):
    o = torch.tensor([r[0] for r in rays], dtype=torch.float32)
    d = torch.tensor([r[1] for r in rays], dtype=torch.float32)
    d[(d == 0).all(1)] = torch.tensor([0.0, 0.0, 1.0])
    d = d / torch.linalg.vector_norm(d, dim=1, keepdim=True)
    occ = _mask((7, 5, 6), fraction, seed)
    got = ops.march_rays(o, d, occ, AABB, step, cone_angle=cone, max_samples=max_samples)
    _assert_same(got, _twin(o, d, occ, step, cone_angle=cone, max_samples=max_samples))
    _assert_layout(got, len(rays), max_samples)
    t_near, t_far, hit = ops.ray_aabb_intersect(o, d, AABB)
    r = got.ray_indices.long()
    assert bool((got.t_starts >= t_near[r]).all()) and bool((got.t_ends <= t_far[r]).all())
    count = got.packed_info[:, 1]
    assert bool((count[~hit] == 0).all())
    if fraction == 0.0:
        assert got.t_starts.shape == (0,)
    if fraction == 1.0 and cone == 0.0:
        steps = torch.ceil((t_far.double() - t_near.double()) / step).clamp(max=max_samples)
        assert bool(((count[hit] - steps[hit]).abs() <= 1).all())


@PROPS
@given(counts=st.lists(st.integers(0, 6), min_size=0, max_size=10), width=st.integers(0, 3))
def test_packed_padded_round_trip(counts, width):
    count = torch.tensor(counts, dtype=torch.int32)
    info = torch.stack([torch.cumsum(count, 0) - count, count], 1).to(torch.int32)
    shape = (int(count.sum()),) if width == 0 else (int(count.sum()), width)
    values = torch.randn(shape, dtype=torch.float64, requires_grad=True)
    padded, mask = packing.packed_to_padded(values, info, fill=-7.0)
    assert padded.shape[:2] == (len(counts), max(counts, default=0))
    assert torch.equal(mask.sum(1).to(torch.int32), count)
    assert bool((padded[~mask] == -7.0).all())
    back, info2 = packing.padded_to_packed(padded, mask)
    assert torch.equal(back, values) and torch.equal(info2, info)
    if values.numel():
        back.sum().backward()
        assert torch.equal(values.grad, torch.ones_like(values))


def test_packed_to_padded_from_march(device):
    o, d = _rays(50, 13, device=device)
    got = ops.march_rays(o, d, _mask((8, 8, 8), 0.4, 14, device), AABB, 0.05)
    padded, mask = packing.packed_to_padded(got.t_starts, got.packed_info, max_len=200)
    assert padded.shape == (50, 200)
    assert bool((padded[:, 1:][mask[:, 1:]] > padded[:, :-1][mask[:, 1:]]).all())
    assert got.t_starts.numel() > 0
    with pytest.raises(ValueError, match="max_len"):
        packing.packed_to_padded(got.t_starts, got.packed_info, max_len=1)


def test_bad_input(device):
    o, d = _rays(10, 15, device=device)
    occ = _mask((4, 4, 4), 0.5, 16, device)
    cases = [
        (TypeError, "origins", {"origins": o.numpy() if device == "cpu" else o.cpu()}),
        (ValueError, "origins", {"origins": o[:, :2]}),
        (TypeError, "origins", {"origins": o.to(torch.int32)}),
        (TypeError, "directions", {"directions": d.double()}),
        (ValueError, "directions", {"directions": d[:5]}),
        (ValueError, "origins", {"origins": torch.where(o > 0.5, float("nan"), o)}),
        (ValueError, "directions", {"directions": d * 2}),
        (ValueError, "directions", {"directions": torch.zeros_like(d)}),
        (TypeError, "occupancy", {"occupancy": occ.float()}),
        (ValueError, "occupancy", {"occupancy": occ[0]}),
        (ValueError, "occupancy", {"occupancy": occ.to("meta")}),
        (ValueError, "step_size", {"step_size": 0.0}),
        (ValueError, "step_size", {"step_size": -0.1}),
        (ValueError, "step_size", {"step_size": 1e-9}),
        (ValueError, "max_samples", {"max_samples": 0}),
        (TypeError, "max_samples", {"max_samples": 2.0}),
        (ValueError, "cone_angle", {"cone_angle": -0.1}),
        (ValueError, "max_step_size", {"max_step_size": 0.001}),
        (ValueError, "aabb", {"aabb": (1, 1, 1, -1, -1, -1)}),
        (ValueError, "aabb", {"aabb": (0, 0, 1)}),
        (ValueError, "near", {"near": -1.0}),
        (ValueError, "far", {"far": 0.0}),
    ]
    base = {"origins": o, "directions": d, "occupancy": occ, "aabb": AABB, "step_size": 0.01}
    for err, name, change in cases:
        with pytest.raises(err, match=name):
            ops.march_rays(**{**base, **change})
    with pytest.raises(ValueError, match="directions"):
        ops.ray_aabb_intersect(o, d.to("meta"))


def test_benchmark_scene_and_timing():
    scene = bench.make_benchmark_rays(64, 16, 0.1, torch.Generator().manual_seed(0))
    assert scene.origins.shape == (64, 3) and scene.occupancy.shape == (16, 16, 16)
    assert abs(float(scene.occupancy.float().mean()) - 0.1) < 0.02
    norms = torch.linalg.vector_norm(scene.directions, dim=1)
    torch.testing.assert_close(norms, torch.ones(64), rtol=0, atol=1e-6)  # float32 normalise
    samples, timings = bench.time_march(scene, 0.02, repeats=1, warmup=0)
    assert samples.t_starts.shape[0] == timings["samples"] > 0
    assert {"warp_ms", "warp_1thread_ms", "twin_ms"} <= timings.keys()
