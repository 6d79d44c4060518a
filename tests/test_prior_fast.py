"""The prior's fast UNet paths against the float32 eager call, on fixed inputs.

Tolerances, in units of the largest output value (the embedded prior's v, ~4.6 here):

- ``frozen`` (the CPU default) runs eager's kernels without Python: measured difference 0.
  Allowed: 1e-6 (~10 float32 ulps), for constant arithmetic that freezing may fold. Through
  guidance s the error of eps_u + s (eps_c - eps_u) is at most (1 + 2s) times that: 2e-5 of
  eps at s = 10, against an SDS residual eps_hat - eps of order 1 per element.
- ``split`` (opt-in) runs batch-2 kernels: measured 6e-7, allowed 2e-6.
- ``bf16`` (opt-in, CPUs with bfloat16 units; emulated here, so only its accuracy is tested):
  measured 0.37% rms and 0.7% max. Allowed: 1% rms and 2% max. Guidance multiplies it: at
  s = 10, (s - 1) delta_u - s delta_c is up to ~14x the rms for independent branch errors,
  ~7% rms of eps, a bias the SDS residual's spread (~1 per element) mostly hides.
"""

from __future__ import annotations

import copy
import warnings

import pytest
import torch

from warpnerf.bench.unet import _inputs
from warpnerf.prior import fast
from warpnerf.prior.cached import CachedPrior
from warpnerf.prior.interface import load_prior
from warpnerf.prior.models import TINY, build_unet


@pytest.fixture(scope="module")
def prior():
    return load_prior(fast=False)


@pytest.fixture(scope="module")
def reference(prior):
    x, t, c = _inputs(prior)
    return (x, t, c), fast.EagerUNet(prior.unet)(x, t, c).double()


def test_frozen_equals_eager(prior, reference):
    (x, t, c), ref = reference
    frozen = fast.FrozenUNet(prior.unet)
    scale = float(ref.abs().max())
    torch.testing.assert_close(frozen(x, t, c).double(), ref, rtol=0, atol=1e-6 * scale)
    # one trace serves every batch size: a single camera, and Perp-Neg's extra rows.
    for rows in ([0, 2], [0, 1, 2, 3, 1, 3]):
        out = frozen(x[rows], t[rows], c[rows]).double()
        want = fast.EagerUNet(prior.unet)(x[rows], t[rows], c[rows]).double()
        torch.testing.assert_close(out, want, rtol=0, atol=1e-6 * scale)
    assert len(frozen._traces) == 1


def test_split_halves_equal_eager_to_rounding(prior, reference):
    """Halves of the batch on two cores: batch-2 kernels, float32 rounding (measured 6e-7)."""
    (x, t, c), ref = reference
    runner = fast.SplitFrozenUNet(prior.unet)
    scale, threads = float(ref.abs().max()), torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        torch.testing.assert_close(runner(x, t, c).double(), ref, rtol=0, atol=2e-6 * scale)
        assert torch.get_num_threads() == 2  # the call restores the thread count
        for rows in ([1], [0, 1, 3]):  # batch 1 is not split; odd batches split unevenly
            want = fast.EagerUNet(prior.unet)(x[rows], t[rows], c[rows]).double()
            out = runner(x[rows], t[rows], c[rows]).double()
            torch.testing.assert_close(out, want, rtol=0, atol=2e-6 * scale)
    finally:
        torch.set_num_threads(threads)


def test_bf16_error_is_within_its_tolerance(prior, reference):
    (x, t, c), ref = reference
    out = fast.BFloat16UNet(prior.unet)(x, t, c)
    assert out.dtype == torch.float32
    diff = out.double() - ref
    rms = float(diff.pow(2).mean().sqrt() / ref.pow(2).mean().sqrt())
    assert 1e-4 < rms < 1e-2, rms  # above 1e-4: it really ran in bfloat16
    assert float(diff.abs().max()) < 2e-2 * float(ref.abs().max())


def test_load_prior_fast_switch(prior, reference, monkeypatch, tmp_path):
    (x, t, c), _ = reference
    monkeypatch.setenv("WARPNERF_CACHE_DIR", str(tmp_path))
    fast_prior = load_prior()
    assert isinstance(fast_prior, CachedPrior)  # the frozen trace, kept in the prior's cache
    assert isinstance(prior.unet_runner, fast.EagerUNet)  # fast=False: the exact path
    emb = fast_prior.encode_text(["a red cube, front view", "a red cube, side view"])
    eps_fast = fast_prior.predict_noise_cfg(x[:2], t[:2], emb, 5.0)
    eps_exact = prior.predict_noise_cfg(x[:2], t[:2], emb, 5.0)
    # (1 + 2 s) times the frozen tolerance, s = 5.
    torch.testing.assert_close(eps_fast, eps_exact, rtol=0, atol=11 * 1e-6 * 4.7)
    assert list(tmp_path.glob("prior/*/unet-*.pt"))  # its trace is kept for the next process


def test_bad_fast_values_are_named():
    cpu = torch.device("cpu")
    assert fast.resolve_mode(True, cpu) == "frozen" and fast.resolve_mode(False, cpu) == "eager"
    assert fast.resolve_mode(True, torch.device("cuda")) == "cuda-graph"
    with pytest.raises(ValueError, match="fast must be"):
        load_prior(fast="turbo")
    with pytest.raises(ValueError, match="fast must be"):
        fast.resolve_mode(1, cpu)
    with pytest.raises(ValueError, match="needs a CUDA device"):
        fast.resolve_mode("cuda-graph", cpu)
    if not fast.cpu_has_bf16_units():
        with pytest.raises(ValueError, match="bfloat16 units"):
            fast.resolve_mode("bf16", cpu)


def test_compile_failure_warns_once_and_runs_eagerly(prior, reference, monkeypatch):
    (x, t, c), ref = reference

    def broken(module, **kwargs):
        def call(*args):
            raise RuntimeError("no C++ compiler\nsecond line")

        return call

    monkeypatch.setattr(torch, "compile", broken)
    runner = fast.CompiledUNet(prior.unet)
    with pytest.warns(RuntimeWarning, match=r"torch.compile of .* failed \(RuntimeError: no C\+\+"):
        out = runner(x, t, c)
    torch.testing.assert_close(out.double(), ref, rtol=0, atol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        runner(x, t, c)  # no second warning


def test_tracing_failure_warns_once_and_runs_eagerly(tiny, monkeypatch):
    unet, (x, t, c), ref = tiny

    def broken(*args, **kwargs):
        raise RuntimeError("TorchScript is gone")

    monkeypatch.setattr(torch.jit, "trace", broken)
    runner = fast.FrozenUNet(unet)
    with pytest.warns(RuntimeWarning, match=r"tracing of .* failed \(RuntimeError: TorchScript"):
        torch.testing.assert_close(runner(x, t, c), ref, rtol=0, atol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        torch.testing.assert_close(runner(x, t, c), ref, rtol=0, atol=0)


def test_cpu_flags_detection(tmp_path):
    cases = {
        "amx": "processor\t: 0\nflags\t\t: fpu avx2 avx512f amx_bf16 amx_tile\n",
        "avx512_bf16": "flags\t: sse avx512_bf16\n",
        "avx2": "processor\t: 0\nflags\t\t: fpu sse avx2 fma\nbugs\t: amx_bf16\n",
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
    assert fast.cpu_has_bf16_units(tmp_path / "amx")
    assert fast.cpu_has_bf16_units(tmp_path / "avx512_bf16")
    assert not fast.cpu_has_bf16_units(tmp_path / "avx2")  # only the flags line counts
    assert not fast.cpu_has_bf16_units(tmp_path / "missing")


@pytest.fixture(scope="module")
def tiny():
    """A randomly initialised UNet of the embedded prior's structure at tiny widths, its inputs
    and its eager output: cheap to trace."""
    torch.manual_seed(0)
    unet = build_unet(TINY).eval().requires_grad_(False)
    g = torch.Generator().manual_seed(1)
    side = TINY.latent_size
    x = torch.randn(3, TINY.latent_channels, side, side, generator=g)
    c = torch.randn(3, TINY.max_length, TINY.text_hidden, generator=g)
    t = torch.tensor([5, 500, 990])
    return unet, (x, t, c), fast.EagerUNet(unet)(x, t, c)


def test_frozen_traces_are_kept_across_processes(tiny, tmp_path, monkeypatch):
    unet, (x, t, c), ref = tiny
    out = fast.FrozenUNet(unet, cache_dir=tmp_path)(x, t, c)
    torch.testing.assert_close(out, ref, rtol=0, atol=1e-6 * float(ref.abs().max()))
    (entry,) = tmp_path.glob("unet-*.pt")
    again = fast.FrozenUNet(unet, cache_dir=tmp_path)
    monkeypatch.setattr(again, "_trace", lambda *args: pytest.fail("traced instead of loaded"))
    torch.testing.assert_close(again(x, t, c), out, rtol=0, atol=0)
    entry.write_bytes(b"not a TorchScript archive")  # a broken entry is traced again
    torch.testing.assert_close(fast.FrozenUNet(unet, cache_dir=tmp_path)(x, t, c), out)
    assert torch.jit.load(str(entry)) is not None


def test_trace_key_follows_the_weights_and_signature(tiny):
    unet = tiny[0]
    changed = copy.deepcopy(unet)
    with torch.no_grad():
        changed.conv_out.bias[0] += 1e-3
    signature = ((4, 16, 16), (16, 16), torch.float32)
    key = fast._trace_digest(unet, signature)
    assert key == fast._trace_digest(unet, signature)
    assert key != fast._trace_digest(changed, signature)
    assert key != fast._trace_digest(unet, ((4, 8, 8), (16, 16), torch.float32))


def test_default_cache_dir(monkeypatch, tmp_path):
    monkeypatch.setenv("WARPNERF_CACHE_DIR", str(tmp_path))
    assert fast.default_cache_dir() == tmp_path / "unet"
    monkeypatch.setenv("WARPNERF_CACHE_DIR", "off")
    assert fast.default_cache_dir() is None
    monkeypatch.delenv("WARPNERF_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert fast.default_cache_dir() == tmp_path / "xdg" / "warpnerf" / "unet"


def test_guidance_and_perp_neg_are_one_unet_call(prior, reference, monkeypatch):
    """Conditional, unconditional and Perp-Neg rows go through the UNet as one batch."""
    from warpnerf.sds import PerpNeg, perp_neg_noise

    (x, t, c), _ = reference
    batches = []
    runner = prior.unet_runner

    def counting(sample, timesteps, context):
        batches.append(sample.shape[0])
        return runner(sample, timesteps, context)

    monkeypatch.setattr(prior, "unet_runner", counting)
    emb = prior.encode_text(["a red cube, front view", "a red cube, back view"])
    prior.predict_noise_cfg(x[:2], t[:2], emb, 5.0)
    negative = PerpNeg(emb.flip(0), torch.tensor([True, False]), 1.0)
    perp_neg_noise(prior, x[:2], t[:2], emb, 5.0, negative)
    assert batches == [4, 5]  # 2 unconditional + 2 conditional (+ 1 negative row)
