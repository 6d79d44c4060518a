"""The oracle prior is the exact denoiser of its candidate set."""

from __future__ import annotations

import math

import pytest
import torch

from warpnerf.prior.oracle import OraclePrior


def _noised(prior, x0, t, seed=0):
    """x_t = sqrt(abar) x0 + sqrt(1 - abar) eps with the prior's public float32 abar."""
    eps = torch.randn(x0.shape, generator=torch.Generator().manual_seed(seed), dtype=x0.dtype)
    a = prior.alphas_cumprod.to(x0.dtype)[t].view(-1, 1, 1, 1)
    return a.sqrt() * x0 + (1 - a).sqrt() * eps, eps


@pytest.mark.parametrize("t", [0, 1, 10, 250, 500, 999])
def test_one_candidate_recovers_the_true_noise(t):
    x0 = torch.rand(1, 3, 8, 8, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    oracle = OraclePrior(x0 * 2 - 1)
    x0 = oracle._flat.view(1, 3, 8, 8)
    tt = torch.tensor([t, t])
    xt, eps = _noised(oracle, x0.expand(2, -1, -1, -1), tt, seed=t)
    uncond = oracle.encode_unconditional().expand(2, -1, -1)
    # float64 all the way: only rounding of x_t, amplified by 1 / sqrt(1 - abar) <= 100.
    torch.testing.assert_close(oracle.predict_noise(xt, tt, uncond), eps, rtol=0, atol=1e-12)
    # float32 x_t (the production dtype): its rounding (~6e-8 |x_t|) divided by sqrt(1 - abar).
    eps32 = oracle.predict_noise(xt.float(), tt, uncond)
    atol = 4e-7 / math.sqrt(1 - float(oracle.alphas_cumprod[t]))
    torch.testing.assert_close(eps32.double(), eps, rtol=0, atol=atol)


def test_posterior_mean_matches_the_formula():
    g = torch.Generator().manual_seed(2)
    candidates = torch.randn(5, 3, 4, 4, generator=g, dtype=torch.float64)
    groups = {"odd": [1, 3], "all": range(5)}
    oracle = OraclePrior(candidates, groups)
    t = torch.tensor([600, 600, 900])
    xt = torch.randn(3, 3, 4, 4, generator=g, dtype=torch.float64)
    emb = torch.cat([oracle.encode_text(["odd", "all"]), oracle.encode_unconditional()])
    got = oracle.posterior_mean(xt, t, emb)
    for b, members in enumerate([[1, 3], range(5), range(5)]):
        a = float(oracle.alphas_cumprod[t[b]])
        logits = torch.stack(
            [-((xt[b] - math.sqrt(a) * candidates[i]) ** 2).sum() / (2 * (1 - a)) for i in members]
        )
        want = sum(
            w * candidates[i] for w, i in zip(torch.softmax(logits, 0), members, strict=True)
        )
        # float64; the expanded squared distance cancels ||x_t||^2 ~ 48 exactly enough.
        torch.testing.assert_close(got[b], want, rtol=1e-10, atol=1e-10)


def test_small_t_picks_the_nearest_candidate():
    g = torch.Generator().manual_seed(3)
    candidates = torch.rand(6, 3, 8, 8, generator=g) * 2 - 1
    oracle = OraclePrior(candidates)
    target = torch.tensor([4, 1])
    t = torch.tensor([5, 5])
    xt, eps = _noised(oracle, candidates[target], t, seed=3)
    uncond = oracle.encode_unconditional().expand(2, -1, -1)
    mean = oracle.posterior_mean(xt, t, uncond)
    torch.testing.assert_close(mean.float(), candidates[target], rtol=0, atol=1e-6)
    # float32 x_t rounding / sqrt(1 - abar_5) ~ 6e-8 / 0.026.
    torch.testing.assert_close(oracle.predict_noise(xt, t, uncond), eps, rtol=0, atol=1e-5)
    # at t = 999 the candidates are all nearly equally likely: the mean is near the average.
    far = oracle.posterior_mean(xt, torch.tensor([999, 999]), uncond)
    assert (far - candidates.mean(0).double()).abs().max() < 0.5 * candidates.abs().max()


def test_text_selects_groups_and_the_unconditional_is_the_union():
    candidates = torch.stack([torch.full((3, 2, 2), -0.5), torch.full((3, 2, 2), 0.5)])
    oracle = OraclePrior(candidates, {"low": [0], "high": [1]})
    assert oracle.prompts == ("low", "high")
    emb = oracle.encode_text(["LOW", "  high "])
    assert emb.shape == (2, 1, 2)
    xt = torch.zeros(2, 3, 2, 2)
    t = torch.tensor([999, 999])
    mean = oracle.posterior_mean(xt, t, emb)
    assert torch.allclose(mean[0].float(), candidates[0]) and torch.allclose(
        mean[1].float(), candidates[1]
    )
    union = oracle.posterior_mean(xt, t, oracle.encode_unconditional().expand(2, -1, -1))
    assert union.abs().max() < 1e-12  # x_t = 0 is equidistant: the average of -0.5 and 0.5
    with pytest.raises(ValueError, match="known prompts: 'low'; 'high'"):
        oracle.encode_text(["medium"])
    with pytest.raises(ValueError, match="encode_unconditional"):
        oracle.encode_text([""])
    ignoring = OraclePrior(candidates)
    assert torch.equal(ignoring.encode_text(["anything at all"]), torch.ones(1, 1, 2))


def test_from_catalogue_renders_near_the_camera():
    oracle = OraclePrior.from_catalogue(
        ["a frog", "a red cube"],
        azimuth=40.0,
        elevation=15.0,
        n_views=4,
        spread=10.0,
        resolution=16,
    )
    assert oracle.candidates.shape == (8, 3, 16, 16)
    assert (oracle.latent_channels, oracle.latent_scale, oracle.image_size) == (3, 1, 16)
    assert oracle.cameras.azimuth[0] == 40.0 and oracle.cameras.elevation[0] == 15.0
    assert ((oracle.cameras.azimuth - 40).abs() <= 10).all()
    assert set(oracle.view_words) <= {"front", "side"}
    words = sorted(set(oracle.view_words))
    assert set(oracle.prompts) == {"a frog", "a red cube"} | {
        f"{p}, {w} view" for p in ("a frog", "a red cube") for w in words
    }
    front = oracle.encode_text(["a frog, front view"])[0, 0]
    assert front.sum() == oracle.view_words.count("front") and front[4:].sum() == 0
    # pixel space: candidates are the renders mapped to [-1, 1]; encode/decode invert each other.
    rgb = oracle.decode_latents(oracle.candidates)
    assert rgb.min() >= 0 and rgb.max() <= 1 and (rgb < 0.99).any()
    torch.testing.assert_close(oracle.encode_image(rgb), oracle.candidates, rtol=0, atol=1e-6)
    pixels = rgb[:1].clone().requires_grad_(True)
    oracle.encode_image(pixels).sum().backward()
    assert torch.equal(pixels.grad, torch.full_like(pixels, 2.0))


def test_bad_input():
    oracle = OraclePrior(torch.zeros(2, 3, 4, 4))
    emb = oracle.encode_unconditional()
    with pytest.raises(ValueError, match=r"noisy_latents must be \[B, 3, 4, 4\]"):
        oracle.predict_noise(torch.zeros(1, 3, 8, 8), torch.tensor([0]), emb)
    with pytest.raises(ValueError, match="text_embeddings"):
        oracle.predict_noise(torch.zeros(1, 3, 4, 4), torch.tensor([0]), torch.ones(1, 1, 3))
    with pytest.raises(ValueError, match="at least one candidate"):
        oracle.predict_noise(torch.zeros(1, 3, 4, 4), torch.tensor([0]), torch.zeros(1, 1, 2))
    with pytest.raises(ValueError, match="candidates"):
        OraclePrior(torch.zeros(0, 3, 4, 4))
    with pytest.raises(ValueError, match=r"groups\['x'\]"):
        OraclePrior(torch.zeros(2, 3, 4, 4), {"x": [2]})
    with pytest.raises(ValueError, match="not in the catalogue; known prompts"):
        OraclePrior.from_catalogue("a dog", resolution=8)
