"""Benchmarks of the hash encoding: the Warp op against its torch twin and a memory floor.

Everything returns plain dicts of rough numbers (milliseconds, millions of reads per second);
``warpnerf bench kernels`` prints them. Timings are medians of ``reps`` runs after one warm-up,
with the implementations alternated inside each run so that a drifting machine affects them
alike. At the default sizes the whole module takes about a minute on 2 cores, most of it in the
torch twin.

The "gather floor" is what random reads from memory cost on this machine, independent of the
encoding: a tiny Warp kernel in which every thread sums ``READS_PER_THREAD`` float64 values at
hashed (pseudo-random, independent) indices of a table, run on two host threads. Its reads per
second, for a table of the encoding's byte size and for one level's byte size (level-major
processing only touches one level at a time), bound the encoding's corner reads per second
(8 per point and level in the forward pass). The floors are timed in the same alternated runs as
the forwards, so a neighbour that slows the machine slows numerator and denominator alike.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
import warp as wp

from warpnerf import _wp
from warpnerf.bench.timing import median_ms
from warpnerf.ops.hash_encoding import HashGridConfig, hash_encode
from warpnerf.twins.hashgrid import hash_encode_torch

READS_PER_THREAD = wp.constant(8)
GOLDEN = wp.constant(wp.uint32(0x9E3779B1))


@wp.kernel(enable_backward=False)
def _gather_sum(
    table: wp.array(dtype=wp.float64), mask: int, offset: int, out: wp.array(dtype=float)
):
    """out[t] = sum of READS_PER_THREAD table entries at hashed indices of (offset + t, k)."""
    t = wp.tid() + offset
    acc = wp.float64(0.0)
    for k in range(READS_PER_THREAD):
        h = wp.uint32(t * READS_PER_THREAD + k) * GOLDEN
        h = h ^ (h >> wp.uint32(15))
        acc += table[int(h & wp.uint32(mask))]
    out[t] = float(acc)


class GatherFloor:
    """The gather kernel over a table of ``table_bytes`` (rounded down to a power of two of
    float64 entries), ``num_reads`` random independent 8-byte reads per call, split over two host
    threads: call it to run once; ``reads_per_s(ms)`` turns a time into millions of reads/s.
    A callable, so it can join the alternated runs of ``median_ms`` beside what it bounds."""

    def __init__(self, table_bytes: int, num_reads: int = 1 << 24):
        _wp.init()
        self.entries = 1 << max(int(table_bytes // 8).bit_length() - 1, 0)
        self.table = wp.full(self.entries, 1.0, dtype=wp.float64, device="cpu")
        self.half = num_reads // READS_PER_THREAD // 2
        self.out = wp.empty(2 * self.half, dtype=float, device="cpu")
        self.pool = ThreadPoolExecutor(max_workers=1)
        wp.load_module(_gather_sum.module, device="cpu")

    def _launch(self, offset: int) -> None:
        args = [self.table, self.entries - 1, offset, self.out]
        wp.launch(_gather_sum, dim=self.half, inputs=args, device="cpu")

    def __call__(self) -> None:
        future = self.pool.submit(self._launch, self.half)
        self._launch(0)
        future.result()

    def reads_per_s(self, ms: float) -> float:
        return 2 * self.half * READS_PER_THREAD / (ms * 1e-3) / 1e6

    def close(self) -> None:
        self.pool.shutdown()


def _fwd_bwd(encode: Callable, positions, table, grad_out) -> Callable[[], None]:
    def run() -> None:
        table.grad = None
        encode(positions, table).backward(grad_out)

    return run


def bench_hash_encoding(
    log2_sizes: tuple[int, ...] = (14, 16, 19),
    num_points: int = 131072,
    num_levels: int = 16,
    features: int = 2,
    reps: int = 5,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """Forward and forward+backward (table gradient) of the Warp op vs the torch twin.

    The twin runs with ``torch.set_num_threads(2)``; the Warp op with its default two host
    threads (``warp_1thread_*``: one). Positions are uniform in the unit cube (the worst case
    for caches: real ray samples are more coherent).

    Returns:
        ``{"log2_T=16": {"warp_fwd_ms", "warp_fwd_bwd_ms", "warp_1thread_fwd_bwd_ms",
        "torch_fwd_ms", "torch_fwd_bwd_ms", "speedup_fwd", "speedup", "corner_reads_M_per_s",
        "floor_table_M_per_s", "floor_level_M_per_s", "fraction_of_level_floor"}, ...}``
        where ``speedup`` is torch / Warp for forward+backward and the floors are
        ``GatherFloor`` runs over the whole table's and one level's byte size, alternated with
        the forwards (one machine state for the numerator and the denominator).
    """
    _wp.init()
    torch.set_num_threads(2)
    gen = torch.Generator().manual_seed(seed)
    positions = torch.rand(num_points, 3, generator=gen)
    results = {}
    for log2_t in log2_sizes:
        config = HashGridConfig(
            num_levels=num_levels, features_per_level=features, log2_hashmap_size=log2_t
        )
        table = torch.empty(num_levels, config.table_size, features)
        table = table.uniform_(-1.0, 1.0, generator=gen).requires_grad_()
        grad_out = torch.randn(num_points, config.output_dim, generator=gen)

        def warp(p, t, config=config):
            return hash_encode(p, t, config)

        def warp1(p, t, config=config):
            return hash_encode(p, t, config, num_threads=1)

        def twin(p, t, config=config):
            return hash_encode_torch(p, t, config.base_resolution, config.max_resolution)

        table_bytes = table.numel() * table.element_size()
        floors = {
            "table": GatherFloor(table_bytes),
            "level": GatherFloor(table_bytes // num_levels),
        }
        with torch.no_grad():  # the floors alternate with the forwards: the same machine state
            fwd = median_ms(
                {
                    "warp": lambda t=table: warp(positions, t),
                    "torch": lambda t=table: twin(positions, t),
                    "floor_table": floors["table"],
                    "floor_level": floors["level"],
                },
                reps,
            )
        both = median_ms(
            {
                "warp": _fwd_bwd(warp, positions, table, grad_out),
                "warp1": _fwd_bwd(warp1, positions, table, grad_out),
                "torch": _fwd_bwd(twin, positions, table, grad_out),
            },
            reps,
        )
        floor_table = floors["table"].reads_per_s(fwd["floor_table"])
        floor_level = floors["level"].reads_per_s(fwd["floor_level"])
        for floor in floors.values():
            floor.close()
        reads = num_points * num_levels * 8 / (fwd["warp"] * 1e-3) / 1e6
        results[f"log2_T={log2_t}"] = {
            "warp_fwd_ms": fwd["warp"],
            "warp_fwd_bwd_ms": both["warp"],
            "warp_1thread_fwd_bwd_ms": both["warp1"],
            "torch_fwd_ms": fwd["torch"],
            "torch_fwd_bwd_ms": both["torch"],
            "speedup_fwd": fwd["torch"] / fwd["warp"],
            "speedup": both["torch"] / both["warp"],
            "corner_reads_M_per_s": reads,
            "floor_table_M_per_s": floor_table,
            "floor_level_M_per_s": floor_level,
            "fraction_of_level_floor": reads / floor_level,
        }
    return results


def bench_all(reps: int = 5) -> dict[str, Any]:
    """The Warp-vs-torch table and, when ``taichi`` is installed, the Taichi peer."""
    results: dict[str, Any] = {"hash_encoding": bench_hash_encoding(reps=reps)}
    try:
        from warpnerf.bench import taichi_hashgrid
    except ImportError:
        results["taichi"] = {"skipped": "taichi is not installed (pip install warpnerf[bench])"}
    else:
        results["taichi"] = taichi_hashgrid.bench_taichi_hash_encoding(reps=reps)
    return results
