"""The proposal sampler: kernels vs twins (bit for bit), losses vs direct formulas, the
sampler's packed layout and state, and a small training run on an analytic shell."""

import dataclasses
import json
import math

import pytest
import torch

from warpnerf import configs, packing
from warpnerf.ops import marching
from warpnerf.ops import proposal as ops
from warpnerf.ops.hash_encoding import HashGridConfig
from warpnerf.proposal import ProposalConfig, ProposalSampler, interval_weights
from warpnerf.twins import proposal as twin

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SMALL = ProposalConfig(
    num_proposal_samples=(24, 12),
    num_field_samples=10,
    encodings=(
        HashGridConfig(num_levels=4, log2_hashmap_size=12, base_resolution=8, max_resolution=64),
        HashGridConfig(num_levels=4, log2_hashmap_size=12, base_resolution=8, max_resolution=96),
    ),
    anneal_steps=0,
)


def _bins(n_rays, seed):
    """Random packed bins: empty rays, zero-weight rays, zero-width bins, gaps between bins."""
    g = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, 12, (n_rays,), generator=g).to(torch.int32)
    counts[:3] = torch.tensor([0, 1, 5], dtype=torch.int32)
    info = torch.stack([torch.cumsum(counts, 0) - counts, counts], 1).to(torch.int32)
    s = int(counts.sum())
    ray = torch.repeat_interleave(torch.arange(n_rays), counts.long())
    weights = torch.rand(s, generator=g)
    weights[weights < 0.3] = 0.0
    weights[ray % 5 == 0] = 0.0  # no mass at all on these rays
    weights[ray % 13 == 0] *= -1.0  # negative weights count as 0
    widths = torch.rand(s, generator=g) + 0.01
    widths[torch.rand(s, generator=g) < 0.1] = 0.0
    gaps = torch.rand(s, generator=g) * (torch.rand(s, generator=g) < 0.2)
    t_starts, t_ends = torch.empty(s), torch.empty(s)
    for r in range(n_rays):
        a, n = info[r].tolist()
        if n:
            step = torch.stack([gaps[a : a + n], widths[a : a + n]], 1).reshape(-1)
            t = torch.cumsum(torch.cat([torch.rand(1, generator=g), step]), 0)
            t_starts[a : a + n], t_ends[a : a + n] = t[1::2], t[2::2]
    return t_starts, t_ends, weights, info


@pytest.mark.parametrize("padding", [0.0, 0.01])
@pytest.mark.parametrize("jittered", [False, True])
def test_resample_matches_twin(padding, jittered):
    t_starts, t_ends, weights, info = _bins(300, 0)
    k = 9
    n_edges = int((info[:, 1] > 0).sum()) * k
    jitter = torch.rand(n_edges, generator=torch.Generator().manual_seed(1)) if jittered else None
    edges, edge_info = ops.resample_intervals(
        t_starts, t_ends, weights, info, k, padding=padding, jitter=jitter
    )
    want, want_info = twin.resample(t_starts, t_ends, weights, info, k, padding, jitter)
    assert torch.equal(edge_info, want_info)
    assert torch.equal(edges, want)
    for r in range(info.shape[0]):
        a, n = info[r].tolist()
        b, m = edge_info[r].tolist()
        assert m == (k if n else 0)
        e = edges[b : b + m]
        if n:
            assert bool((e[1:] >= e[:-1]).all())
            assert float(e[0]) >= float(t_starts[a]) and float(e[-1]) <= float(t_ends[a + n - 1])


def test_resample_zero_weights_fall_back_to_uniform_and_mass_is_followed():
    n, k = 8, 16
    t = torch.linspace(0.0, 2.0, n + 1)
    t_starts = torch.cat([t[:-1], t[:-1]])
    t_ends = torch.cat([t[1:], t[1:]])
    weights = torch.zeros(2 * n)
    weights[n + 5] = 1.0  # ray 1: all mass in bin 5 = [1.25, 1.5]
    info = torch.tensor([[0, n], [n, n]], dtype=torch.int32)
    edges, _ = ops.resample_intervals(t_starts, t_ends, weights, info, k)
    uniform = (torch.arange(k) + 0.5) / k * 2.0
    torch.testing.assert_close(edges[:k], uniform, rtol=0, atol=1e-6)
    torch.testing.assert_close(edges[k:], 1.25 + (torch.arange(k) + 0.5) / k * 0.25)


def test_resample_bad_input():
    t_starts, t_ends, weights, info = _bins(10, 2)
    with pytest.raises(ValueError, match="num_edges"):
        ops.resample_intervals(t_starts, t_ends, weights, info, 0)
    with pytest.raises(ValueError, match="jitter"):
        ops.resample_intervals(t_starts, t_ends, weights, info, 4, jitter=torch.rand(3))
    n_edges = int((info[:, 1] > 0).sum()) * 4
    with pytest.raises(ValueError, match="jitter must lie"):
        ops.resample_intervals(t_starts, t_ends, weights, info, 4, jitter=torch.ones(n_edges))
    bad = info.clone()
    bad[1, 1] += 1
    with pytest.raises(ValueError, match="sum"):
        ops.resample_intervals(t_starts, t_ends, weights, bad, 4)
    with pytest.raises(TypeError, match="weights"):
        ops.resample_intervals(t_starts, t_ends, weights.double(), info, 4)
    with pytest.raises(ValueError, match="padding"):
        ops.resample_intervals(t_starts, t_ends, weights, info, 4, padding=-1.0)


def _sorted_edges(r, n, g, lattice=None):
    e = torch.sort(torch.rand(r, n, generator=g), 1).values
    if lattice is not None:  # shared values: ties between the two edge sets
        e = torch.sort(torch.round(e * lattice) / lattice, 1).values
    return e


def test_envelope_indices_match_twin():
    g = torch.Generator().manual_seed(3)
    for lattice in (None, 8):
        t_edges = _sorted_edges(200, 13, g, lattice)
        env_edges = _sorted_edges(200, 21, g, lattice)
        lo, hi = ops.envelope_indices(t_edges, env_edges)
        want_lo, want_hi = twin.envelope_indices(t_edges, env_edges)
        assert torch.equal(lo, want_lo) and torch.equal(hi, want_hi)


def test_interlevel_loss_matches_direct_and_is_zero_on_the_target():
    g = torch.Generator().manual_seed(4)
    t_edges = _sorted_edges(64, 17, g)
    env_edges = _sorted_edges(64, 33, g)
    w = torch.rand(64, 16, generator=g) / 8
    env_w = (torch.rand(64, 32, generator=g) / 40).requires_grad_()
    loss = ops.interlevel_loss(t_edges, w, env_edges, env_w)
    (grad,) = torch.autograd.grad(loss, env_w)
    env_w2 = env_w.detach().clone().requires_grad_()
    want = twin.interlevel_loss_direct(t_edges, w, env_edges, env_w2, eps=ops.INTERLEVEL_EPS)
    (want_grad,) = torch.autograd.grad(want, env_w2)
    assert float(loss.detach()) > 0.01
    torch.testing.assert_close(loss, want)
    torch.testing.assert_close(grad, want_grad)
    same = ops.interlevel_loss(t_edges, w, t_edges, w.clone())
    assert float(same) < 1e-9  # 0 up to the rounding of differences of a cumulative sum
    smaller = ops.interlevel_loss(t_edges, w, t_edges, 0.5 * w)
    assert float(smaller) > 0.0


def test_distortion_loss_matches_double_sum():
    g = torch.Generator().manual_seed(5)
    edges = _sorted_edges(8, 11, g)
    w = torch.rand(8, 10, generator=g)
    mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
    pair = (w[:, :, None] * w[:, None, :] * (mid[:, :, None] - mid[:, None, :]).abs()).sum((1, 2))
    want = (pair + (w**2 * (edges[:, 1:] - edges[:, :-1])).sum(1) / 3).mean()
    torch.testing.assert_close(ops.distortion_loss(edges, w), want)


def _rays(n, seed):
    """Rays from a sphere of radius 2.5 at points in [-0.6, 0.6]^3, plus rays that miss."""
    g = torch.Generator().manual_seed(seed)
    u = torch.randn(n, 3, generator=g)
    o = 2.5 * u / u.norm(dim=-1, keepdim=True)
    d = (torch.rand(n, 3, generator=g) * 1.2 - 0.6) - o
    d[:4] = o[:4]  # pointing away from the box: no samples
    o[4:8] = torch.rand(4, 3, generator=g) - 0.5  # starting inside the box
    return o, d / d.norm(dim=-1, keepdim=True)


def test_config_round_trip_and_validation():
    for cfg in (ProposalConfig(), SMALL, ProposalConfig(far=3.0, hidden=0, bf16=True)):
        data = json.loads(json.dumps(configs.to_dict(cfg)))
        assert configs.from_dict(ProposalConfig, data) == cfg
    with pytest.raises(ValueError, match="num_proposal_samples"):
        ProposalConfig(num_proposal_samples=())
    with pytest.raises(ValueError, match="encodings"):
        ProposalConfig(num_proposal_samples=(32,))
    with pytest.raises(ValueError, match="far"):
        ProposalConfig(near=1.0, far=0.5)
    with pytest.raises(ValueError, match="aabb"):
        ProposalConfig(aabb=(1.0, 0.0, 0.0, 0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="anneal_slope"):
        ProposalConfig(anneal_slope=0.5)
    sampler = ProposalSampler(SMALL)
    with pytest.raises(ValueError, match="directions must be nonzero"):
        sampler.march(torch.zeros(2, 3), torch.zeros(2, 3), 0.01)
    with pytest.raises(TypeError, match="origins"):
        sampler.march(torch.zeros(2, 3, dtype=torch.float64), torch.ones(2, 3), 0.01)
    with pytest.raises(ValueError, match="max_samples"):
        sampler.march(torch.zeros(2, 3), torch.ones(2, 3), 0.01, max_samples=0)


def test_march_layout_sorted_inside_the_box_and_reproducible():
    sampler = ProposalSampler(SMALL, torch.Generator().manual_seed(0))
    o, d = _rays(200, 6)
    with torch.no_grad():
        samples = sampler.march(o, d, 0.01)
        capped = sampler.march(o, d, None, max_samples=4)
    ray_indices, t_starts, t_ends, info = samples
    packing.check_packed(ray_indices, info, t_starts.shape[0])
    _, _, hit = marching.ray_aabb_intersect(o, d, SMALL.aabb)
    assert not bool(hit[:4].any()) and int(hit.sum()) > 150
    assert torch.equal(info[:, 1], hit.to(torch.int32) * SMALL.num_field_samples)
    assert torch.equal(capped.packed_info[:, 1], hit.to(torch.int32) * 4)
    k = SMALL.num_field_samples
    ts, te = t_starts.view(-1, k), t_ends.view(-1, k)
    assert bool((te >= ts).all()) and torch.equal(ts[:, 1:], te[:, :-1])  # contiguous, sorted
    rays = ray_indices.long()
    points = o[rays, None] + d[rays, None] * torch.stack([t_starts, t_ends], 1)[..., None]
    assert float(points.abs().max()) <= 1.0 + 1e-5
    sampler.eval()
    with torch.no_grad():
        a, b = sampler.march(o, d, 0.01), sampler.march(o, d, 0.02)
    assert torch.equal(a.t_starts, b.t_starts)  # eval: midpoints, step_size ignored
    sampler.train()
    c = sampler.march(o, d, 0.01, generator=torch.Generator().manual_seed(7))
    e = sampler.march(o, d, 0.01, generator=torch.Generator().manual_seed(7))
    assert torch.equal(c.t_starts, e.t_starts) and not torch.equal(c.t_starts, a.t_starts)
    # a render (no grad) in train mode: the midpoints, and the generator is not touched
    gen = torch.Generator().manual_seed(7)
    with torch.no_grad():
        f = sampler.march(o, d, 0.01, generator=gen)
    assert torch.equal(f.t_starts, a.t_starts)
    assert torch.equal(gen.get_state(), torch.Generator().manual_seed(7).get_state())


def test_losses_refer_to_the_last_grad_march():
    sampler = ProposalSampler(SMALL, torch.Generator().manual_seed(0))
    o, d = _rays(64, 7)
    with pytest.raises(RuntimeError, match="march"):
        sampler.interlevel_loss(torch.zeros(3))
    samples = sampler.march(o, d, 0.01)
    with torch.no_grad():
        sampler.march(o[:10], d[:10], 0.01)  # no grad: the stored march stays
    n = samples.t_starts.shape[0]
    with pytest.raises(ValueError, match="weights"):
        sampler.interlevel_loss(torch.zeros(n + 1))
    weights = torch.rand(n, generator=torch.Generator().manual_seed(8), requires_grad=True)
    loss = sampler.interlevel_loss(weights)
    loss.backward()
    assert weights.grad is None  # the target is detached
    for net in sampler.networks:
        assert float(net.encoding.table.grad.abs().sum()) > 0
    dist = sampler.distortion_loss(weights)
    dist.backward()
    assert weights.grad is not None and float(dist.detach()) > 0
    none = sampler.march(o[:4], d[:4], 0.01)  # no ray hits the box
    assert none.t_starts.numel() == 0 and float(sampler.interlevel_loss(none.t_starts)) == 0


def test_update_state_dict_and_param_groups():
    sampler = ProposalSampler(ProposalConfig(), torch.Generator().manual_seed(0))
    assert sampler.occupied_fraction == 1.0 and sampler.anneal_exponent == 0.0
    net = sampler.networks[0]
    centre, outside = net(torch.tensor([[0.0, 0.0, 0.0], [0.9, 0.0, 0.0]])).detach()
    assert 9.0 < float(centre) < 11.0 and float(outside) < 0.01  # the blob: softplus(10), ~0

    def ball(p):
        return torch.where(p.norm(dim=-1) < 0.5, 10.0, 0.0)

    assert sampler.update(32, ball, 0.01)
    centres = sampler.cell_centres()
    assert (
        abs(sampler.occupied_fraction - float((centres.norm(dim=-1) < 0.5).float().mean())) < 1e-6
    )
    assert abs(sampler.occupied_fraction - 4 / 3 * math.pi * 0.125 / 8) < 0.005
    assert not sampler.update(33, lambda p: torch.zeros(p.shape[0]), 0.01)
    assert sampler.occupied_fraction > 0.05 and 0.0 < sampler.anneal_exponent < 1.0
    sampler.update(500, ball, 0.01)
    assert sampler.anneal_exponent == 1.0
    twin_sampler = ProposalSampler(ProposalConfig(), torch.Generator().manual_seed(0))
    for name, p in twin_sampler.named_parameters():  # reproducible from the generator alone
        assert torch.equal(p, dict(sampler.named_parameters())[name]), name
    other = ProposalSampler(ProposalConfig(), torch.Generator().manual_seed(1))
    other.load_state_dict(sampler.state_dict())
    for (name, a), b in zip(sampler.state_dict().items(), other.state_dict().values(), strict=True):
        assert torch.equal(a, b), name
    assert other.occupied_fraction == sampler.occupied_fraction
    groups = sampler.param_groups(1e-2)
    ids = [id(p) for group in groups for p in group["params"]]
    assert sorted(ids) == sorted(id(p) for p in sampler.parameters()) and len(set(ids)) == len(ids)
    assert sampler.num_parameters() == sum(p.numel() for p in sampler.parameters())


def test_training_on_a_shell_concentrates_the_samples():
    """Proposals trained with the interlevel loss against an analytic shell's weights."""
    radius, half_width, k = 0.6, 0.03, 12
    cfg = ProposalConfig(
        num_proposal_samples=(32, 16), num_field_samples=k, blob_density=0.0, anneal_steps=0
    )
    gen = torch.Generator().manual_seed(0)
    sampler = ProposalSampler(cfg, gen)
    opt = torch.optim.Adam(sampler.param_groups(1e-2), betas=(0.9, 0.99), eps=1e-15)
    probe_o, probe_d = _rays(400, 9)

    def near_fraction():
        sampler.eval()
        with torch.no_grad():
            s = sampler.march(probe_o, probe_d, 0.01)
        sampler.train()
        rays = s.ray_indices.long()
        p = probe_o[rays] + probe_d[rays] * (0.5 * (s.t_starts + s.t_ends))[:, None]
        return float(((p.norm(dim=-1) - radius).abs() < 0.1).float().mean())

    before = near_fraction()
    losses = []
    for step in range(200):
        o, d = _rays(192, 100 + step)
        s = sampler.march(o, d, 0.01)
        rays = s.ray_indices.long()
        p = o[rays] + d[rays] * (0.5 * (s.t_starts + s.t_ends))[:, None]
        sigma = torch.where((p.norm(dim=-1) - radius).abs() < half_width, 200.0, 0.0)
        edges = torch.cat([s.t_starts.view(-1, k), s.t_ends.view(-1, k)[:, -1:]], 1)
        weights = interval_weights(sigma.view(-1, k), edges).reshape(-1)
        loss = sampler.interlevel_loss(weights)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    after = near_fraction()
    assert last < first / 5, (first, last)
    assert before < 0.35 and after > 0.7, (before, after)


def test_empty_rays_are_culled_on_training_marches_only():
    """``empty_opacity``: a training march gives field samples only to rays whose last proposal
    level reaches that opacity, except every ``full_every``-th step; the losses see the culled
    rays as transparent (the same losses as a full march with their weights zeroed)."""
    cfg = dataclasses.replace(SMALL, empty_opacity=0.5, full_every=4)
    o, d = _rays(200, 6)
    sampler = ProposalSampler(cfg, torch.Generator().manual_seed(0))
    sampler.step.fill_(1)
    culled = sampler.march(o, d, 0.01, generator=torch.Generator().manual_seed(1))
    culled_last = sampler._last
    sampler.step.fill_(4)  # a full step: every ray, exactly the march without culling
    full = sampler.march(o, d, 0.01, generator=torch.Generator().manual_seed(1))
    plain = ProposalSampler(SMALL, torch.Generator().manual_seed(0))
    plain.step.fill_(4)
    want = plain.march(o, d, 0.01, generator=torch.Generator().manual_seed(1))
    assert torch.equal(full.t_starts, want.t_starts)
    k, counts = cfg.num_field_samples, culled.packed_info[:, 1]
    kept = counts > 0
    assert 0 < int(kept.sum()) < int((full.packed_info[:, 1] > 0).sum())  # some, not all
    opacity = culled_last["levels"][-1][1].detach().sum(1)  # the last level's, rays hitting
    assert int((opacity >= 0.5).sum()) == int(kept.sum())
    assert torch.equal(culled.t_starts.view(-1, k), culled_last["edges"][culled_last["keep"], :-1])
    # the losses: culled rays count with zero weight
    w = torch.rand(culled.t_starts.shape[0], generator=torch.Generator().manual_seed(2))
    sampler._last = culled_last
    got = sampler.interlevel_loss(w), sampler.distortion_loss(w)
    padded = torch.zeros(culled_last["edges"].shape[0], k)
    padded[culled_last["keep"]] = w.view(-1, k)
    sampler._last = {**culled_last, "keep": None}
    want = sampler.interlevel_loss(padded.view(-1)), sampler.distortion_loss(padded.view(-1))
    assert torch.allclose(got[0], want[0]) and torch.allclose(got[1], want[1])
    with torch.no_grad():  # renders sample every ray
        assert torch.equal(sampler.march(o, d, 0.01).packed_info, full.packed_info)
    with pytest.raises(ValueError, match="empty_opacity"):
        ProposalConfig(empty_opacity=-0.1)
