"""Where bfloat16 pays: autocast only on devices that compute it in hardware.

The fields' MLPs, the Latent-NeRF blend's VAE round trip and the prior's training ask for
bfloat16 autocast (their ``bf16`` options). On CPUs with AMX-BF16 or AVX512-BF16 units it is
faster than float32; on a CPU without them (AVX2 only, e.g. AMD Zen 3) oneDNN emulates it and a
small MLP's forward and backward cost 10-20x their float32 time (docs/generation.md). So
``bf16=True`` means "bfloat16 where it is computed in hardware": ``autocast_bf16`` runs
float32 elsewhere. CUDA devices compute it everywhere this project runs.

``emulating()`` turns the hardware check off inside its block, so that a run recorded with
emulated bfloat16 (the golden runs, ``tests/golden``) can be reproduced bit for bit.
"""

from __future__ import annotations

import contextlib
import functools
from pathlib import Path

import torch

_emulate = False


@contextlib.contextmanager
def emulating():
    """Autocast ``bf16=True`` options to bfloat16 on every CPU inside the block (emulated where
    the CPU has no units: slow, for reproducing records made that way)."""
    global _emulate
    before, _emulate = _emulate, True
    try:
        yield
    finally:
        _emulate = before


@functools.cache
def cpu_has_bf16_units(cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether this CPU computes bfloat16 in hardware: AMX-BF16 or AVX512-BF16 among the flags
    of ``cpuinfo`` (Linux); False where the file is not there."""
    if not cpuinfo.is_file():
        return False
    for line in cpuinfo.read_text(encoding="utf-8", errors="replace").splitlines():
        if line.startswith("flags"):
            return bool(set(line.partition(":")[2].split()) & {"amx_bf16", "avx512_bf16"})
    return False


def bf16_runs(requested: bool, device: torch.device | str) -> bool:
    """Whether a ``bf16=requested`` option autocasts on ``device`` (module docstring)."""
    kind = torch.device(device).type
    hardware = kind == "cuda" or (kind == "cpu" and (_emulate or cpu_has_bf16_units()))
    return bool(requested) and hardware


def autocast_bf16(requested: bool, device: torch.device | str):
    """``torch.autocast`` to bfloat16 where ``bf16_runs``, else a context that changes nothing."""
    device = torch.device(device)
    if bf16_runs(requested, device):
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()
