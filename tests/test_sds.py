"""Score distillation: timesteps, schedules, weightings, the SDS gradient and loss, convergence."""

from __future__ import annotations

import json
import math

import pytest
import torch

from warpnerf.prior.oracle import OraclePrior
from warpnerf.sds import (
    WEIGHTINGS,
    AdaptiveMaxT,
    ConstantMaxT,
    LinearMaxT,
    PerpNeg,
    clip_gradient_norm,
    parse_t_schedule,
    perp_neg_noise,
    sample_timesteps,
    schedule_from_config,
    sds_gradient,
    sds_loss,
    timestep_bounds,
    weight_one_minus_alpha,
    weight_sqrt_alpha_one_minus,
    weight_uniform,
)

U64 = torch.finfo(torch.float64).eps / 2  # unit roundoff of float64


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _two_group_oracle(device="cpu", dtype=torch.float32) -> OraclePrior:
    """Two 8x8 RGB candidates in [-1, 1]; prompt "a" is candidate 0, "b" candidate 1."""
    candidates = torch.rand(2, 3, 8, 8, generator=_gen(5), dtype=dtype) * 2 - 1
    return OraclePrior(candidates.to(device), {"a": [0], "b": [1]})


# ---------------------------------------------------------------------------------- timesteps


def test_timestep_bounds_round_the_fractions_of_t_minus_one():
    assert timestep_bounds(0.02, 0.98, 1000) == (20, 979)
    assert timestep_bounds(0.0, 1.0, 1000) == (0, 999)
    assert timestep_bounds(0.5, 0.5, 1000) == (500, 500)  # 499.5 rounds half up
    assert timestep_bounds(0.0, 1.0, 1) == (0, 0)


def test_sample_timesteps_is_uniform_over_the_inclusive_bounds():
    n, (lo, hi) = 20000, timestep_bounds(0.02, 0.98, 1000)
    t = sample_timesteps(n, 0.02, 0.98, 1000, generator=_gen(0))
    assert t.dtype == torch.int64 and t.shape == (n,)
    # Each of the 960 values is missed with probability (1 - 1/960)^20000 ~ 1e-9.
    assert int(t.min()) == lo and int(t.max()) == hi
    # Mean of U{20..979}: 499.5, standard error sqrt((960^2 - 1) / 12 / n) ~ 1.96; 5 sigma.
    assert abs(t.double().mean().item() - 499.5) < 5 * 1.96
    # Chi-square over 20 bins of 48 values (df 19): P(chi2 > 60) < 1e-5.
    counts = torch.bincount((t - lo) // 48, minlength=20).double()
    assert counts.numel() == 20
    assert float(((counts - n / 20) ** 2 / (n / 20)).sum()) < 60.0


def test_sample_timesteps_is_reproducible_from_the_generator():
    a = sample_timesteps(64, generator=_gen(3))
    assert torch.equal(a, sample_timesteps(64, generator=_gen(3)))
    assert not torch.equal(a, sample_timesteps(64, generator=_gen(4)))
    assert torch.equal(sample_timesteps(5, 0.3, 0.3, 11, generator=_gen(0)), torch.full((5,), 3))


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"n": 0}, ValueError, "n must be"),
        ({"n": 2.0}, TypeError, "n must be an int"),
        ({"t_min": -0.1}, ValueError, "t_min"),
        ({"t_max": 1.5}, ValueError, "t_max"),
        ({"t_min": 0.6, "t_max": 0.4}, ValueError, "t_min must be <= t_max"),
        ({"num_train_timesteps": 0}, ValueError, "num_train_timesteps"),
        ({"generator": 7}, TypeError, "generator"),
    ],
)
def test_sample_timesteps_rejects_bad_input(kwargs, error, match):
    with pytest.raises(error, match=match):
        sample_timesteps(**{"n": 4, **kwargs})


# ---------------------------------------------------------------------------- t_max schedules


def test_constant_and_linear_schedules_at_begin_middle_end():
    assert [ConstantMaxT(0.75).t_max(s, 100) for s in (0, 50, 100)] == [0.75] * 3
    linear = LinearMaxT(0.98, 0.5)
    assert linear.t_max(0, 100) == 0.98 and linear.t_max(100, 100) == 0.5
    assert linear.t_max(50, 100) == pytest.approx(0.74, abs=1e-12)
    late = LinearMaxT(0.9, 0.3, begin=0.2, finish=0.6)
    got = [late.t_max(s, 10) for s in (0, 2, 4, 6, 10)]
    assert got == pytest.approx([0.9, 0.9, 0.6, 0.3, 0.3], abs=1e-12)
    jump = LinearMaxT(0.9, 0.3, begin=0.5, finish=0.5)
    assert [jump.t_max(s, 10) for s in (4, 5, 6)] == [0.9, 0.9, 0.3]
    linear.observe(3, loss=1.0, grad_norm=2.0)  # the adaptive hook is a no-op here
    assert linear.t_max(50, 100) == pytest.approx(0.74, abs=1e-12)


@pytest.mark.parametrize(
    ("text", "want"),
    [
        ("constant", ConstantMaxT(0.98)),
        ("constant:0.75", ConstantMaxT(0.75)),
        (" Linear:0.5 ", LinearMaxT(0.98, 0.5)),
        ("linear:0.98:0.25", LinearMaxT(0.98, 0.25)),
        ("linear:0.9:0.25:0.1", LinearMaxT(0.9, 0.25, 0.1)),
        ("linear:0.9:0.25:0.1:0.8", LinearMaxT(0.9, 0.25, 0.1, 0.8)),
        ("adaptive", AdaptiveMaxT()),
        ("adaptive:0.25", AdaptiveMaxT(end=0.25)),
        ("adaptive:0.9:0.25:0.5", AdaptiveMaxT(0.9, 0.25, 0.5)),
    ],
)
def test_parse_t_schedule_and_its_round_trips(text, want):
    got = parse_t_schedule(text)
    assert got == want and type(got) is type(want)
    assert parse_t_schedule(got.to_text()) == want
    config = json.loads(json.dumps(got.to_config()))
    assert config["kind"] in ("constant", "linear", "adaptive")
    assert schedule_from_config(config) == want


@pytest.mark.parametrize(
    "text",
    [
        "cosine",
        "",
        "linear",
        "constant:0.5:0.3",
        "linear:1:2:3:4:5",
        "linear:abc",
        "adaptive:1:2:3:4",
    ],
)
def test_parse_t_schedule_lists_the_accepted_forms(text):
    with pytest.raises(ValueError, match="accepted: constant, constant:<value>, linear:<end>"):
        parse_t_schedule(text)


def test_schedules_reject_bad_values():
    with pytest.raises(ValueError, match="t schedule 'linear:1.5': end must be in"):
        parse_t_schedule("linear:1.5")
    with pytest.raises(TypeError, match="t schedule must be a string"):
        parse_t_schedule(0.5)
    with pytest.raises(ValueError, match="value must be in"):
        ConstantMaxT(1.5)
    with pytest.raises(ValueError, match="begin must be <= finish"):
        LinearMaxT(begin=0.8, finish=0.2)
    with pytest.raises(ValueError, match="start must be finite"):
        LinearMaxT(start=math.nan)
    with pytest.raises(ValueError, match="step must be in"):
        LinearMaxT().t_max(101, 100)
    with pytest.raises(ValueError, match="total_steps must be in"):
        ConstantMaxT().t_max(0, 0)
    for config, match in [
        ({"kind": "cosine"}, "kind in"),
        ({"value": 0.5}, "kind in"),
        ([("kind", "constant")], "must be a dict"),
        ({"kind": "constant", "end": 0.5}, "unknown fields"),
        ({"kind": "linear", "end": 2.0}, "end must be in"),
    ]:
        with pytest.raises(ValueError, match=match):
            schedule_from_config(config)


def _feed(schedule, fractions, start=0, every=16, total=400):
    """Observe each fraction for ``every`` steps from step ``start`` (the trainer reports after
    every step; only every ``every``-th is read)."""
    for k, value in enumerate(fractions):
        for offset in range(every):
            schedule.observe(start + k * every + offset, occupied=value, total_steps=total)


def test_adaptive_schedule_waits_for_the_geometry_to_settle_then_anneals():
    s = AdaptiveMaxT(
        start=0.98, end=0.5, duration=0.25, tolerance=0.02, window=2, patience=2, earliest=0.1
    )
    _feed(s, [0.10, 0.12, 0.15, 0.18, 0.20])  # growing: never calm over two readings
    assert s.settled_at is None and s.calm == 0
    assert s.t_max(80, 400) == 0.98 and s.t_max(400, 400) == 0.98  # unsettled: stays high
    # a slow drift (1% a reading) is calm over a window of two readings only while it is < 2%
    _feed(s, [0.201, 0.2015, 0.2018, 0.2019], start=80)
    # readings at 80..128: 0.201 vs 0.18 (12%: no), 0.2015 vs 0.20 (0.75%: calm 1),
    # 0.2018 vs 0.201 (0.4%: calm 2 -> settled at 112)
    assert s.settled_at == 112
    assert s.history[-1] == 0.2018  # nothing is read once settled
    assert s.t_max(112, 400) == 0.98
    assert s.t_max(112 + 50, 400) == pytest.approx(0.98 - 0.5 * 0.48)
    assert s.t_max(112 + 100, 400) == pytest.approx(0.5)
    assert s.t_max(400, 400) == pytest.approx(0.5)
    _feed(s, [0.9, 0.1], start=160)  # once settled it stays settled
    assert s.settled_at == 112


def test_adaptive_schedule_neighbours_are_not_enough():
    """A fraction that creeps by 1.5% a reading looks calm to neighbouring readings but not
    over the window (four readings: about 6%): the first version's failure."""
    creep = [0.1 * 1.015**k for k in range(20)]
    s = AdaptiveMaxT(tolerance=0.03, window=4, patience=2, earliest=0.0)
    _feed(s, creep)
    assert s.settled_at is None
    neighbours = AdaptiveMaxT(tolerance=0.03, window=1, patience=2, earliest=0.0)
    _feed(neighbours, creep)
    assert neighbours.settled_at == 2 * 16


def test_adaptive_schedule_respects_earliest_and_resets_on_a_jump():
    s = AdaptiveMaxT(window=1, patience=2, earliest=0.5)
    _feed(s, [0.5, 0.5, 0.5, 0.5], total=200)  # calm, but before step 100
    assert s.settled_at is None and s.calm == 3
    s2 = AdaptiveMaxT(window=1, patience=2, earliest=0.1)
    _feed(s2, [0.5, 0.5, 0.9, 0.9, 0.9])
    assert s2.settled_at == 4 * 16  # the jump at the third reading reset the calm count


def test_adaptive_schedule_state_survives_a_checkpoint():
    s = AdaptiveMaxT(window=2, patience=2, earliest=0.1)
    _feed(s, [0.5, 0.49, 0.4])
    config = json.loads(json.dumps(s.to_config()))
    back = schedule_from_config(config)
    assert back == s and back.calm == s.calm and back.history == s.history
    _feed(s, [0.4, 0.4, 0.4], start=48)
    _feed(back, [0.4, 0.4, 0.4], start=48)
    assert s.settled_at == back.settled_at == 80


def test_adaptive_schedule_rejects_bad_values():
    with pytest.raises(ValueError, match="patience must be in"):
        AdaptiveMaxT(patience=0)
    with pytest.raises(ValueError, match="duration must be in"):
        AdaptiveMaxT(duration=2.0)
    with pytest.raises(ValueError, match="tolerance must be"):
        AdaptiveMaxT(tolerance=-1.0)


# ---------------------------------------------------------------------------------- weightings


def test_weightings_match_their_formulas():
    abar = torch.linspace(0.999, 0.01, 1000, dtype=torch.float64)
    t = torch.tensor([0, 1, 500, 998, 999])
    a = [float(abar[i]) for i in t]
    want = {
        "sds": [1 - x for x in a],
        "uniform": [1.0] * 5,
        "fantasia3d": [math.sqrt(x) * (1 - x) for x in a],
    }
    assert WEIGHTINGS["sds"] is weight_one_minus_alpha
    assert WEIGHTINGS["uniform"] is weight_uniform
    assert WEIGHTINGS["fantasia3d"] is weight_sqrt_alpha_one_minus
    assert sorted(WEIGHTINGS) == sorted(want)
    for name, fn in WEIGHTINGS.items():
        got = fn(abar, t)
        assert got.shape == (5,) and got.dtype == torch.float64
        torch.testing.assert_close(
            got, torch.tensor(want[name], dtype=torch.float64), rtol=0, atol=1e-15
        )


def test_weightings_reject_bad_timesteps():
    abar = torch.linspace(0.99, 0.01, 10)
    with pytest.raises(ValueError, match=r"t must be in \[0, 9\]"):
        weight_one_minus_alpha(abar, torch.tensor([10]))
    with pytest.raises(TypeError, match="t must have dtype"):
        weight_uniform(abar, torch.tensor([1.0]))
    with pytest.raises(ValueError, match="alphas_cumprod must have shape"):
        weight_sqrt_alpha_one_minus(abar[None], torch.tensor([1]))


# ------------------------------------------------------------------------ gradient and loss


def test_sds_gradient_is_weighted_guided_minus_true_noise(device):
    """Against an independent reference: x_t by hand, eps_u and eps_c in separate calls."""
    oracle = _two_group_oracle(device, torch.float64)
    g = _gen(11)
    z = (torch.rand(3, 3, 8, 8, generator=g, dtype=torch.float64) * 2 - 1).to(device)
    eps = torch.randn(3, 3, 8, 8, generator=g, dtype=torch.float64).to(device)
    t = torch.tensor([50, 400, 900], device=device)
    cond = oracle.encode_text(["a", "b", "a"])
    s = 7.5
    z.requires_grad_(True)
    r = sds_gradient(oracle, z, cond, t, s, weight_one_minus_alpha, noise=eps)

    a = oracle.alphas_cumprod.double()[t].view(-1, 1, 1, 1)
    x_t = a.sqrt() * z.detach() + (1 - a).sqrt() * eps
    eps_u = oracle.predict_noise(x_t, t, oracle.encode_unconditional().expand(3, -1, -1))
    eps_c = oracle.predict_noise(x_t, t, cond)
    eps_hat = eps_u + s * (eps_c - eps_u)
    want = (1 - a) * (eps_hat - eps)
    assert torch.equal(r.noisy, x_t) and torch.equal(r.noise, eps)
    torch.testing.assert_close(r.eps_guided, eps_hat, rtol=0, atol=1e-12)
    torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-12)
    torch.testing.assert_close(r.weights, (1 - a).flatten(), rtol=0, atol=0)
    assert not r.grad.requires_grad

    sds_loss(z, r.grad).backward()
    # z - (z - g) is g up to two roundings: |error| <= 2u (|z| + |g|) elementwise.
    bound = 2 * U64 * (z.detach().abs() + r.grad.abs())
    assert bool(((z.grad - r.grad).abs() <= bound).all())


def _perp_neg_case(device):
    # Three candidates: with two, every guided prediction lies on one line and nothing is
    # perpendicular.
    candidates = torch.rand(3, 3, 8, 8, generator=_gen(6), dtype=torch.float64) * 2 - 1
    oracle = OraclePrior(candidates.to(device), {"a": [0], "b": [1], "c": [2]})
    g = _gen(12)
    x_t = torch.randn(3, 3, 8, 8, generator=g, dtype=torch.float64).to(device)
    # high noise, so that the unconditional posterior weighs all three candidates
    t = torch.tensor([950, 970, 990], device=device)
    cond = oracle.encode_text(["a", "a", "b"])
    neg = oracle.encode_text(["b", "b", "a"])
    return oracle, x_t, t, cond, neg


def test_perp_neg_removes_the_perpendicular_negative_row_by_row(device):
    """Against a reference in separate U-Net calls: masked rows lose w times the part of
    eps_n - eps_u perpendicular to eps_c - eps_u, the others are plain CFG."""
    oracle, x_t, t, cond, neg = _perp_neg_case(device)
    s, w = 7.5, 1.5
    mask = torch.tensor([True, False, True])
    got = perp_neg_noise(oracle, x_t, t, cond, s, PerpNeg(neg, mask, w))

    eps_u = oracle.predict_noise(x_t, t, oracle.encode_unconditional().expand(3, -1, -1))
    d_c = oracle.predict_noise(x_t, t, cond) - eps_u
    d_n = oracle.predict_noise(x_t, t, neg) - eps_u
    for i in range(3):
        want = eps_u[i] + s * d_c[i]
        if mask[i]:
            unit = d_c[i].flatten() / d_c[i].norm()
            perp = d_n[i] - (d_n[i].flatten() @ unit) * unit.view_as(d_n[i])
            assert perp.norm() > 1e-3  # the case is not degenerate
            want = want - s * w * perp
            # what Perp-Neg changed is orthogonal to the guidance direction
            change = (got[i] - eps_u[i] - s * d_c[i]).flatten()
            assert abs(float(change @ unit)) < 1e-9 * float(change.norm() + 1)
        torch.testing.assert_close(got[i], want, rtol=0, atol=1e-10)


def test_perp_neg_without_weight_or_negatives_is_plain_cfg(device):
    oracle, x_t, t, cond, neg = _perp_neg_case(device)
    cfg = oracle.predict_noise_cfg(x_t, t, cond, 7.5)
    for mask, w in ((torch.tensor([True, True, True]), 0.0), (torch.zeros(3, dtype=bool), 2.0)):
        got = perp_neg_noise(oracle, x_t, t, cond, 7.5, PerpNeg(neg, mask, w))
        torch.testing.assert_close(got, cfg, rtol=0, atol=1e-12)


def test_sds_gradient_guides_through_perp_neg(device):
    oracle, x_t, t, cond, neg = _perp_neg_case(device)
    z = x_t.clone()  # any latents: the noise is given
    eps = torch.randn(z.shape, generator=_gen(3), dtype=torch.float64).to(device)
    negative = PerpNeg(neg, torch.tensor([True, False, True]), 1.0)
    r = sds_gradient(oracle, z, cond, t, 7.5, noise=eps, negative=negative)
    want = perp_neg_noise(oracle, r.noisy, t, cond, 7.5, negative)
    torch.testing.assert_close(r.eps_guided, want, rtol=0, atol=0)
    plain = sds_gradient(oracle, z, cond, t, 7.5, noise=eps)
    assert not torch.allclose(plain.grad, r.grad)


@pytest.mark.parametrize(
    "negative, match",
    [
        (
            lambda neg: PerpNeg(neg, torch.tensor([True, False]), 1.0),
            "negative.mask must have shape",
        ),
        (lambda neg: PerpNeg(neg, torch.tensor([1, 0, 1]), 1.0), "negative.mask must have dtype"),
        (lambda neg: PerpNeg(neg[:2], torch.ones(3, dtype=bool), 1.0), "negative.embeddings"),
        (lambda neg: PerpNeg(neg, torch.ones(3, dtype=bool), -1.0), "negative.weight"),
    ],
)
def test_perp_neg_rejects_bad_negatives(negative, match):
    oracle, x_t, t, cond, neg = _perp_neg_case("cpu")
    with pytest.raises((TypeError, ValueError), match=match):
        perp_neg_noise(oracle, x_t, t, cond, 7.5, negative(neg))


def test_sds_loss_gradient_is_exactly_grad_when_representable():
    g = _gen(2)
    z = (torch.randint(-64, 65, (2, 4, 5, 5), generator=g) / 64).requires_grad_(True)
    grad = torch.randint(-256, 257, (2, 4, 5, 5), generator=g) / 1024  # z - grad is exact
    loss = sds_loss(z, grad)
    loss.backward()
    assert torch.equal(z.grad, grad)
    assert loss.item() == 0.5 * float((grad.double() ** 2).sum())
    scaled = torch.zeros_like(z, requires_grad=True)
    (0.25 * sds_loss(scaled, grad)).backward()  # the trainer's scale reaches the gradient
    assert torch.equal(scaled.grad, 0.25 * grad)


def test_one_candidate_gradient_is_the_analytic_pull():
    """With one candidate c, eps_hat - eps = sqrt(abar / (1 - abar)) (z - c): the noise cancels."""
    c = torch.rand(1, 3, 8, 8, generator=_gen(1), dtype=torch.float64) * 2 - 1
    oracle = OraclePrior(c)
    z = torch.randn(4, 3, 8, 8, generator=_gen(2), dtype=torch.float64)
    t = torch.tensor([20, 300, 700, 979])
    emb = oracle.encode_text(["anything"] * 4)
    for weighting in WEIGHTINGS.values():
        r = sds_gradient(oracle, z, emb, t, 3.0, weighting, generator=_gen(3))
        a = oracle.alphas_cumprod.double()[t].view(-1, 1, 1, 1)
        want = weighting(oracle.alphas_cumprod.double(), t).view(-1, 1, 1, 1)
        want = want * (a / (1 - a)).sqrt() * (z - c)
        torch.testing.assert_close(r.grad, want, rtol=0, atol=1e-11)


def test_sds_gradient_noise_is_reproducible_from_the_generator():
    oracle = _two_group_oracle()
    z = torch.zeros(2, 3, 8, 8)
    args = (oracle, z, oracle.encode_text(["a", "b"]), torch.tensor([100, 800]), 5.0)
    one, two = sds_gradient(*args, generator=_gen(9)), sds_gradient(*args, generator=_gen(9))
    assert torch.equal(one.noise, two.noise) and torch.equal(one.grad, two.grad)
    assert not torch.equal(one.noise, sds_gradient(*args, generator=_gen(10)).noise)


def test_clip_gradient_norm_is_per_sample():
    grad = torch.randn(3, 4, 2, 2, generator=_gen(4), dtype=torch.float64)
    grad[1] *= 1e-3
    grad[2] = 0.0
    norms = grad.flatten(1).norm(dim=1)
    clipped = clip_gradient_norm(grad, 0.5)
    assert norms[0] > 0.5 > norms[1]
    torch.testing.assert_close(clipped[0].norm(), torch.tensor(0.5, dtype=torch.float64))
    torch.testing.assert_close(clipped[0], grad[0] * (0.5 / norms[0]), rtol=1e-15, atol=0)
    assert torch.equal(clipped[1:], grad[1:])  # under the limit (or zero): bit for bit


# ------------------------------------------------------------------------------ convergence


def _optimise(oracle, z0, prompt, guidance, steps, seed, lr):
    """Plain SGD on sds_loss of a free image tensor z [1, 3, 8, 8]."""
    g = _gen(seed)
    z = z0.clone().requires_grad_(True)
    optimiser = torch.optim.SGD([z], lr=lr)
    emb = oracle.encode_text([prompt])
    for _ in range(steps):
        t = sample_timesteps(1, 0.02, 0.98, oracle.num_train_timesteps, generator=g)
        r = sds_gradient(oracle, z, emb, t, guidance, generator=g)
        optimiser.zero_grad()
        sds_loss(z, r.grad).backward()
        optimiser.step()
    return z.detach()


def test_sds_converges_to_the_single_candidate(one_torch_thread):
    c = torch.rand(1, 3, 8, 8, generator=_gen(0)) * 2 - 1
    z0 = torch.zeros(1, 3, 8, 8)
    z = _optimise(OraclePrior(c), z0, "x", guidance=1.0, steps=200, seed=0, lr=1.0)
    # Measured: MSE 0.34 -> 9e-16 (the pull is sqrt(abar (1 - abar)) (z - c) per step).
    assert ((z - c) ** 2).mean() < ((z0 - c) ** 2).mean() / 1e4


@pytest.mark.parametrize("seed", [0, 1])
def test_guidance_pulls_towards_the_prompted_group(seed, one_torch_thread):
    oracle = _two_group_oracle()
    c = oracle.candidates
    start = 0.75 * c[1:] + 0.25 * c[:1]  # nearer candidate 1 ("b")

    def distances(z):
        return [float((z - c[k]).pow(2).mean().sqrt()) for k in (0, 1)]

    # Unguided (s = 0: the unconditional mixture) SDS is mode-seeking: it stays with "b".
    # Measured (seeds 0, 1): distances to a, b = (0.84, 0.02), (0.75, 0.10).
    near_a, near_b = distances(_optimise(oracle, start, "a", 0.0, 300, seed, lr=0.5))
    assert near_b < 0.5 * near_a
    # Guided towards "a" (s = 7.5) it crosses over. Measured: (0.13, 0.98), (0.22, 1.07).
    near_a, near_b = distances(_optimise(oracle, start, "a", 7.5, 300, seed, lr=0.5))
    assert near_a < 0.5 * near_b


# ---------------------------------------------------------------------------------- bad input


def _sds_args(**changes):
    oracle = _two_group_oracle()
    args = {
        "prior": oracle,
        "latents": torch.zeros(2, 3, 8, 8),
        "text_embeddings": oracle.encode_text(["a", "b"]),
        "t": torch.tensor([10, 20]),
        "guidance_scale": 5.0,
    }
    return {**args, **changes}


@pytest.mark.parametrize(
    ("changes", "error", "match"),
    [
        ({"prior": object()}, TypeError, "prior must be"),
        ({"latents": torch.zeros(2, 4, 8, 8)}, ValueError, r"latents must have shape \[\*, 3"),
        ({"latents": torch.zeros(3, 8, 8)}, ValueError, "latents must have shape"),
        ({"latents": torch.zeros(0, 3, 8, 8)}, ValueError, "latents must be"),
        ({"latents": torch.zeros(2, 3, 8, 8, dtype=torch.int32)}, TypeError, "latents must"),
        ({"latents": torch.zeros(2, 3, 8, 8, device="meta")}, ValueError, "prior's device"),
        ({"latents": torch.full((2, 3, 8, 8), math.nan)}, ValueError, "latents must be finite"),
        ({"text_embeddings": torch.ones(3, 1, 2)}, ValueError, "text_embeddings must have"),
        ({"text_embeddings": torch.ones(2, 2)}, ValueError, "text_embeddings must have"),
        ({"t": torch.tensor([10])}, ValueError, r"t must have shape \[2\]"),
        ({"t": torch.tensor([10.0, 20.0])}, TypeError, "t must have dtype"),
        ({"t": torch.tensor([10, 1000])}, ValueError, r"t must be in \[0, 999\]"),
        ({"guidance_scale": -1.0}, ValueError, "guidance_scale must be in"),
        ({"guidance_scale": "7.5"}, TypeError, "guidance_scale must be a number"),
        ({"weighting": "sds"}, TypeError, "weighting must be callable"),
        ({"noise": torch.zeros(2, 3, 4, 4)}, ValueError, "noise must have shape"),
        ({"noise": torch.zeros(2, 3, 8, 8), "generator": _gen(0)}, ValueError, "not both"),
        ({"generator": 3}, TypeError, "generator must be"),
        ({"weighting": lambda a, t: a[:1]}, ValueError, "weighting.* must have shape"),
    ],
)
def test_sds_gradient_rejects_bad_input(changes, error, match):
    with pytest.raises(error, match=match):
        sds_gradient(**_sds_args(**changes))


def test_sds_gradient_fails_loud_on_a_non_finite_prediction():
    oracle = _two_group_oracle()
    oracle.predict_noise_cfg = lambda x, t, c, s: torch.full_like(x, math.inf)
    with pytest.raises(FloatingPointError, match="NaN or inf"):
        sds_gradient(**_sds_args(prior=oracle))


def test_loss_and_clip_reject_bad_input():
    z = torch.zeros(2, 3, 4, 4)
    with pytest.raises(ValueError, match="grad must have shape"):
        sds_loss(z, torch.zeros(2, 3, 4, 5))
    with pytest.raises(TypeError, match="grad must have dtype float32"):
        sds_loss(z, torch.zeros(2, 3, 4, 4, dtype=torch.float64))
    with pytest.raises(TypeError, match="latents must be a torch.Tensor"):
        sds_loss([0.0], z)
    for bad in (0.0, -1.0, math.inf):
        with pytest.raises(ValueError, match="max_norm must be"):
            clip_gradient_norm(z, bad)
    with pytest.raises(ValueError, match="grad must be finite"):
        clip_gradient_norm(torch.full((2, 3), math.nan), 1.0)
    with pytest.raises(ValueError, match="at least one dimension"):
        clip_gradient_norm(torch.tensor(1.0), 1.0)
