import os

import pytest

# Under pytest-xdist (`-n 2`) two workers share the two cores: torch's OpenMP pool sleeps
# between regions instead of spinning on a descheduled peer (warpnerf/wait_policy.py).
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

# The tests fill a cache of their own, never the user's (~/.cache/warpnerf): some fake what
# the prior computes, and the cached prior would keep the fakes (warpnerf/prior/cached.py).
if "WARPNERF_CACHE_DIR" not in os.environ:
    import tempfile

    os.environ["WARPNERF_CACHE_DIR"] = tempfile.mkdtemp(prefix="warpnerf-test-cache-")

import torch  # noqa: E402 (after the wait policy: libgomp reads it when torch loads it)

from warpnerf import _wp

_wp.init()


def _devices() -> list[str]:
    import warp as wp

    devices = ["cpu"]
    if torch.cuda.is_available() and wp.is_cuda_available():
        devices.append("cuda")
    return devices


DEVICES = _devices()


@pytest.fixture(params=DEVICES)
def device(request) -> str:
    """Every test that takes `device` runs on the CPU and, where one is present, on CUDA."""
    return request.param


@pytest.fixture
def one_torch_thread():
    """Run torch single-threaded for the test: on 2 shared cores torch's intra-op threads can wait
    on each other (measured: a 115k-element isfinite 2 ms on 1 thread, 74 ms on 2 when busy)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="session")
def prior():
    """The embedded prior, loaded once for the whole session (seconds per load; nothing in the
    tests writes to it)."""
    from warpnerf.prior.interface import load_prior

    return load_prior()


@pytest.fixture(scope="session")
def tiny_runs(prior, tmp_path_factory):
    """{method: (folder, summary)} of one finished tiny run per method (``tiny.tiny_config``),
    made once for the session. Tests that write into a run folder work on a copy."""
    from tiny import tiny_config

    from warpnerf.generation import generate

    root = tmp_path_factory.mktemp("tiny-runs")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        runs = {}
        for method in ("dreamfusion", "latent-nerf"):
            out = root / method
            runs[method] = (out, generate(tiny_config(method), out, progress=False, prior=prior))
        return runs
    finally:
        torch.set_num_threads(threads)
