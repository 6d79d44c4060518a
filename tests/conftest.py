import pytest
import torch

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
