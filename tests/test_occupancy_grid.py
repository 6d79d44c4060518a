"""OccupancyGrid and its kernels: update == twin, warm-up, EMA, threshold, fallback, state."""

import io

import pytest
import torch

from warpnerf.occupancy_grid import OccupancyGrid
from warpnerf.ops import marching as ops
from warpnerf.twins import occupancy as twin

pytestmark = pytest.mark.usefixtures("one_torch_thread")


STEP = 0.01


def ball(radius=0.5, sigma=10.0):
    """A ball of constant density at the origin, as sigma_fn."""
    return lambda p: torch.where(p.norm(dim=1) < radius, sigma, 0.0)


def zeros(p):
    return torch.zeros(p.shape[0], device=p.device)


def _cell_distances(res):
    """[R, R, R] nearest and farthest distance from the origin of each cell of [-1, 1]^3."""
    edges = torch.linspace(-1, 1, res + 1, dtype=torch.float64)
    lo, hi = edges[:-1], edges[1:]
    near = torch.where(lo > 0, lo, torch.where(hi < 0, -hi, torch.zeros_like(lo)))
    far = torch.maximum(lo.abs(), hi.abs())
    grids = [torch.meshgrid(v, v, v, indexing="ij") for v in (near, far)]
    return [(x * x + y * y + z * z).sqrt() for x, y, z in grids]


def test_update_matches_twin(device):
    grid = OccupancyGrid(12, (-1.0, -1.2, -0.9, 1.1, 1.0, 1.3), warmup_steps=2, evaluate_every=1)
    grid = grid.to(device)
    g = torch.Generator(device=device).manual_seed(0)
    field = ball(0.6, 3.0)
    for step in range(6):
        cells = grid.choose_cells(step, g)
        jitter = torch.rand(cells.shape[0], 3, generator=g, device=device)
        density, mask, fallback = twin.update(
            grid.density, cells, jitter, field, grid.aabb, 12, STEP
        )
        grid.update_cells(cells, jitter, field, STEP)
        # exact: same float32 operations in the same order (no FMA in the kernels)
        assert torch.equal(grid.density, density) and torch.equal(grid.mask, mask)
        assert not fallback
    assert int(grid.n_updates) == 6 and int(grid.n_fallbacks) == 0
    points = ops.occupancy_cell_points(cells, jitter, grid.aabb, 12)
    assert torch.equal(points, twin.cell_points(cells, jitter, grid.aabb, 12))


def test_update_is_reproducible_and_draws_cells_then_jitter(device):
    a, b = (
        OccupancyGrid(10, warmup_steps=1).to(device),
        OccupancyGrid(10, warmup_steps=1).to(device),
    )
    ga = torch.Generator(device=device).manual_seed(3)
    gb = torch.Generator(device=device).manual_seed(3)
    for step in (0, 16, 32):
        assert a.update(step, ball(), STEP, generator=ga)
        cells = b.choose_cells(step, gb)
        b.update_cells(
            cells, torch.rand(cells.shape[0], 3, generator=gb, device=device), ball(), STEP
        )
        assert torch.equal(a.density, b.density) and torch.equal(a.mask, b.mask)


def test_warmup_covers_all_cells_then_subsets(device):
    grid = OccupancyGrid(16, warmup_steps=32).to(device)
    g = torch.Generator(device=device).manual_seed(1)
    n = 16**3
    for step in (0, 31):
        assert torch.equal(grid.choose_cells(step, g).cpu(), torch.arange(n, dtype=torch.int32))
    grid.update(0, ball(0.2), STEP, generator=g)
    occupied = torch.nonzero(grid.mask.view(-1)).view(-1).to(torch.int32)
    assert 0 < occupied.numel() < n // 50
    cells = grid.choose_cells(32, g)
    assert cells.dtype == torch.int32 and bool((cells[1:] > cells[:-1]).all())
    assert n // 5 < cells.numel() <= n // 2  # 1/4 uniform (with repeats) + the occupied draws
    assert bool(torch.isin(occupied, cells).all())  # n/4 draws from a few occupied cells hit all


def test_ball_mask_after_warmup(device):
    """One all-cell update of a ball field: the mask is the ball's cells up to the boundary."""
    res = 16
    grid = OccupancyGrid(res, warmup_steps=1).to(device)
    grid.update(0, ball(0.5), STEP, generator=torch.Generator(device=device).manual_seed(2))
    near, far = _cell_distances(res)
    inside, outside = (far < 0.5 - 1e-6).to(device), (near > 0.5 + 1e-6).to(device)
    mask = grid.mask.bool()
    assert bool(mask[inside].all()) and not bool(mask[outside].any())
    assert int(inside.sum()) > 0 and bool((~inside & ~outside).any())
    ball_fraction = 4 / 3 * torch.pi * 0.5**3 / 8
    assert 0.6 < grid.occupied_fraction / ball_fraction < 1.4


def test_ema_decays_only_chosen_cells(device):
    grid = OccupancyGrid(8, warmup_steps=100, evaluate_every=1).to(device)
    g = torch.Generator(device=device).manual_seed(4)
    grid.update(0, ball(0.5, 10.0), STEP, generator=g)
    before = grid.density.clone()
    for step in range(1, 4):
        grid.update(step, zeros, STEP, generator=g)
    expected = before
    for _ in range(3):
        expected = expected * 0.95  # max(d * decay, 0), in float32 like the kernel
    assert torch.equal(grid.density, expected)
    assert torch.equal(grid.mask, (before > 0).to(torch.uint8).view(8, 8, 8))  # still > mean
    cells = torch.tensor([0, 5, 9], dtype=torch.int32, device=device)
    density = grid.density.clone()
    ops.occupancy_ema_update_(density, cells, torch.tensor([1.0, 0.0, 2.0], device=device), 0.5)
    keep = torch.ones_like(density, dtype=torch.bool)
    keep[cells.long()] = False
    assert torch.equal(density[keep], grid.density[keep])
    want = torch.maximum(
        grid.density[cells.long()] * 0.5, torch.tensor([1.0, 0.0, 2.0], device=device)
    )
    assert torch.equal(density[cells.long()], want)


def test_threshold_is_min_of_mean_and_opacity(device):
    def field(p):  # sigma * STEP = 3, 0.05, 0.005 against occ_threshold 0.01; mean 76.5
        x = p[:, 0]
        return torch.where(x < -0.5, 300.0, torch.where(x < 0.0, 5.0, 0.5))

    grid = OccupancyGrid(8, warmup_steps=1).to(device)
    grid.update(0, field, STEP, generator=torch.Generator(device=device).manual_seed(5))
    assert torch.equal(grid.mask[:4].cpu(), torch.ones(4, 8, 8, dtype=torch.uint8))
    assert not bool(grid.mask[4:].any())  # 0.5 < 0.01 / STEP = 1 < 5 < mean: the min decides
    low = OccupancyGrid(8, warmup_steps=1).to(device)  # all faint-ish: the mean decides
    low.update(0, lambda p: torch.where(p[:, 0] < -0.5, 0.8, 0.4), STEP)
    assert torch.equal(low.mask[:2].cpu(), torch.ones(2, 8, 8, dtype=torch.uint8))
    assert not bool(low.mask[2:].any())
    assert twin.threshold(low.density, 0.01, STEP) == pytest.approx(0.5, rel=1e-6)


def test_empty_field_falls_back_to_all_occupied(device):
    grid = OccupancyGrid(8, warmup_steps=1, evaluate_every=1).to(device)
    g = torch.Generator(device=device).manual_seed(6)
    grid.update(0, zeros, STEP, generator=g)
    assert grid.occupied_fraction == 1.0 and int(grid.n_fallbacks) == 1
    origins = torch.tensor([[-3.0, 0.0, 0.0]], device=device)
    dirs = torch.tensor([[1.0, 0.0, 0.0]], device=device)
    assert int(grid.march(origins, dirs, 0.1).packed_info[0, 1]) == 20  # samples everywhere
    grid.update(1, zeros, STEP, generator=g)
    assert int(grid.n_fallbacks) == 2
    grid.update(2, ball(0.5), STEP, generator=g)  # the field regrows: the mask shrinks
    assert grid.occupied_fraction < 0.5 and int(grid.n_fallbacks) == 2
    cells, jitter = grid.choose_cells(0), torch.zeros(512, 3, device=device)
    _, mask, fallback = twin.update(grid.density * 0, cells, jitter, zeros, grid.aabb, 8, STEP)
    assert fallback and bool(mask.all())


def test_evaluate_every_and_state_dict(device):
    grid = OccupancyGrid(8, warmup_steps=16, evaluate_every=4).to(device)
    g = torch.Generator(device=device).manual_seed(7)
    assert not grid.update(3, ball(), STEP, generator=g)
    assert int(grid.n_updates) == 0 and bool(grid.mask.all())
    assert grid.update(4, ball(), STEP, generator=g) and int(grid.n_updates) == 1
    buffer = io.BytesIO()
    torch.save(grid.state_dict(), buffer)
    buffer.seek(0)
    copy = OccupancyGrid(8).to(device)
    copy.load_state_dict(torch.load(buffer))
    for name, value in grid.state_dict().items():
        assert torch.equal(copy.state_dict()[name], value), name
    assert set(grid.state_dict()) == {"aabb", "density", "mask", "n_updates", "n_fallbacks"}
    origins = torch.tensor([[-3.0, 0.1, 0.0], [0.0, -3.0, 0.2]], device=device)
    dirs = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], device=device)
    for a, b in zip(grid.march(origins, dirs, 0.02), copy.march(origins, dirs, 0.02), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(RuntimeError):
        OccupancyGrid(4).load_state_dict(grid.state_dict())


def test_bad_input(device):
    for res in (0, -3, 2000):
        with pytest.raises(ValueError, match="resolution"):
            OccupancyGrid(res)
    with pytest.raises(TypeError, match="resolution"):
        OccupancyGrid(8.0)
    with pytest.raises(ValueError, match="decay"):
        OccupancyGrid(8, decay=1.5)
    with pytest.raises(ValueError, match="evaluate_every"):
        OccupancyGrid(8, evaluate_every=0)
    with pytest.raises(ValueError, match="aabb"):
        OccupancyGrid(8, aabb=(0, 0, 0, 0, 1, 1))
    grid = OccupancyGrid(8).to(device)
    with pytest.raises(ValueError, match="step_size"):
        grid.update(0, ball(), 0.0)
    with pytest.raises(ValueError, match="step"):
        grid.update(-1, ball(), STEP)
    with pytest.raises(TypeError, match="sigma_fn"):
        grid.update(0, "ball", STEP)
    with pytest.raises(ValueError, match="sigma_fn"):
        grid.update(0, lambda p: torch.zeros(p.shape[0] + 1), STEP)
    with pytest.raises(ValueError, match="sigma_fn"):
        grid.update(0, lambda p: torch.full((p.shape[0],), float("nan")), STEP)
    density = torch.zeros(512, device=device)
    sigma = torch.ones(2, device=device)
    i32 = {"dtype": torch.int32, "device": device}
    for err, match, cells in (
        (ValueError, "strictly increasing", torch.tensor([3, 3], **i32)),
        (ValueError, "cells", torch.tensor([3, 512], **i32)),
        (TypeError, "cells", torch.tensor([3, 4], device=device)),
    ):
        with pytest.raises(err, match=match):
            ops.occupancy_ema_update_(density, cells, sigma, 0.9)
    with pytest.raises(ValueError, match="decay"):
        ops.occupancy_ema_update_(density, torch.tensor([3, 4], **i32), sigma, 2.0)
    jitter = torch.zeros(1, 3, dtype=torch.float64, device=device)
    with pytest.raises(TypeError, match="jitter"):
        ops.occupancy_cell_points(torch.tensor([1], **i32), jitter, grid.aabb, 8)
    with pytest.raises(TypeError, match="density"):
        ops.occupancy_binarize(density.double(), 0.5)
    assert int(grid.n_updates) == 0 and bool(grid.mask.all())


def test_field_fraction_follows_the_field_where_the_mask_trails(device):
    """A ball that shrinks to half its radius: the max-EMA mask keeps the old ball for many
    updates, the field's fraction (fresh densities, per stratum of the mask) drops at once to
    the new ball's share; before any update it is the mask's."""
    res = 32
    grid = OccupancyGrid(res, warmup_steps=1, evaluate_every=1).to(device)
    assert grid.field_fraction == grid.occupied_fraction == 1.0
    g = torch.Generator(device=device).manual_seed(5)
    grid.update(0, ball(0.6), STEP, generator=g)
    # the warm-up update evaluates every cell: the fraction is exact, and the mask's
    assert grid.field_fraction == grid.occupied_fraction
    small, readings = ball(0.3), []
    for step in range(1, 9):
        grid.update(step, small, STEP, generator=g)
        readings.append(grid.field_fraction)
    truth = 4 / 3 * torch.pi * 0.3**3 / 8  # of the box [-1, 1]^3
    assert all(0.85 < r / truth < 1.15 for r in readings)
    assert max(readings) / min(readings) < 1.05  # the occupied stratum is sampled densely
    assert grid.occupied_fraction > 4 * grid.field_fraction  # the mask still holds the big ball
