"""The cached prior (``warpnerf.prior.cached``): the full prior's outputs, bit for bit, from a
cache that needs neither diffusers nor transformers once warm."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch

from warpnerf.prior.cached import CachedPrior
from warpnerf.prior.interface import EMBEDDED_DIR, DiffusersPrior, load_prior

PROMPTS = ["a red cube", "a red cube, front view"]


@pytest.fixture
def cache_env(monkeypatch, tmp_path):
    monkeypatch.setenv("WARPNERF_CACHE_DIR", str(tmp_path))
    return tmp_path


@pytest.fixture(scope="module")
def exact():
    return DiffusersPrior(EMBEDDED_DIR, torch.device("cpu"), torch.float32, "frozen")


def _outputs(prior, batch: int) -> dict[str, torch.Tensor]:
    """Every cached call at one batch size (inputs fixed by the seed and the batch)."""
    gen = torch.Generator().manual_seed(batch)
    text = prior.encode_text(PROMPTS)
    x = torch.randn(2 * batch, 4, 16, 16, generator=gen)
    t = torch.randint(0, 1000, (2 * batch,), generator=gen)
    rgb = torch.rand(batch, 64, 64, 3, generator=gen).requires_grad_()
    latents = prior.encode_image(rgb)
    (latents.square().sum()).backward()
    return {
        "text": text,
        "unconditional": prior.encode_unconditional(),
        "eps": prior.predict_noise(x, t, text.repeat(batch, 1, 1)),
        "cfg": prior.predict_noise_cfg(x[:batch], t[:batch], text[:1].expand(batch, -1, -1), 5.0),
        "latents": latents.detach(),
        "rgb_grad": rgb.grad,
        "decoded": prior.decode_latents(torch.randn(batch, 4, 16, 16, generator=gen)),
    }


def _assert_equal(got: dict, want: dict) -> None:
    for key in want:
        assert torch.equal(got[key], want[key]), key


def test_cold_and_warm_caches_give_the_full_priors_outputs(cache_env, exact):
    cold = load_prior()
    assert isinstance(cold, CachedPrior)
    for batch in (2, 1, 3):  # the traces take any batch size
        _assert_equal(_outputs(cold, batch), _outputs(exact, batch))
    assert cold.full is not None  # the cold cache needed the modules
    warm = load_prior()
    for batch in (3, 2):
        _assert_equal(_outputs(warm, batch), _outputs(exact, batch))
    assert warm.full is None  # everything came from the cache
    assert warm.alphas_cumprod.equal(exact.alphas_cumprod)
    assert warm.latent_size == exact.latent_size and warm.closed_vocabulary


def test_a_warm_cache_imports_neither_diffusers_nor_transformers(cache_env):
    warm_up = load_prior()
    _outputs(warm_up, 2)
    code = (
        "import sys, torch\n"
        "from warpnerf.prior.interface import load_prior\n"
        "p = load_prior()\n"
        "e = p.encode_text(['a red cube'])\n"
        "x, t = torch.randn(2, 4, 16, 16), torch.tensor([9, 9])\n"
        "p.predict_noise_cfg(x, t, e.expand(2, -1, -1), 5.0)\n"
        "p.encode_image(torch.rand(2, 64, 64, 3)); p.decode_latents(torch.randn(2, 4, 16, 16))\n"
        "print(sorted(m for m in ('diffusers', 'transformers') if m in sys.modules), p.full)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "[] None"


def test_misses_load_the_full_prior_and_keep_its_errors(cache_env, exact):
    prior = load_prior()
    prior.encode_text(PROMPTS)
    warm = load_prior()
    with pytest.raises(ValueError, match="does not know: dragon"):
        warm.encode_text(["a red dragon"])
    assert warm.full is not None  # the check is the full prior's own
    assert warm.scheduler.config.num_train_timesteps == 1000  # served by the full prior
    with pytest.raises(AttributeError):
        _ = warm._no_such_attribute


def test_unreadable_entries_are_made_again(cache_env, exact):
    prior = load_prior()
    want = _outputs(prior, 2)
    for entry in prior.cache.iterdir():
        entry.write_bytes(b"not a cache entry")
    _assert_equal(_outputs(load_prior(), 2), want)
    _assert_equal(_outputs(load_prior(), 2), want)  # and written back whole


def test_cache_off_and_the_exact_path_load_the_full_prior(monkeypatch):
    monkeypatch.setenv("WARPNERF_CACHE_DIR", "off")
    assert isinstance(load_prior(), DiffusersPrior)
    monkeypatch.delenv("WARPNERF_CACHE_DIR")
    assert isinstance(load_prior(fast=False), DiffusersPrior)


def test_memo_keeps_a_number_for_the_next_process(cache_env):
    calls = []

    def compute():
        calls.append(1)
        return 0.25

    assert load_prior().memo({"k": 1}, compute) == 0.25
    assert load_prior().memo({"k": 1}, compute) == 0.25 and len(calls) == 1
    assert load_prior().memo({"k": 2}, compute) == 0.25 and len(calls) == 2


def test_the_size_holds_target_is_sampled_once_per_prompt_and_seed(cache_env, monkeypatch):
    from warpnerf import size_hold
    from warpnerf.prior import sample

    seeds, real = [], sample.sample_prompts

    def counting(*args, **kwargs):
        seeds.append(kwargs["seed"])
        return real(*args, **kwargs)

    monkeypatch.setattr(sample, "sample_prompts", counting)
    first = size_hold.prior_area(load_prior(), "a red cube", 1, 2, seed=0)
    again = size_hold.prior_area(load_prior(), "a red cube", 1, 2, seed=0)
    size_hold.prior_area(load_prior(), "a red cube", 1, 2, seed=1)
    assert first == again and seeds == [0, 1]
