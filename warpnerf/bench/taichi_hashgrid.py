"""Taichi peer of the hash encoding, for the benchmark only (needs ``pip install warpnerf[bench]``).

The same encoding as ``warpnerf.kernels.hashgrid`` (clamp, N_l cells, dense rows where
(N_l + 1)^3 <= T, the uint32 hash above), written the way a Taichi user would: one kernel over
``ti.ndrange(N, L)`` that Taichi parallelises over the CPU cores, and Taichi's own autodiff
(``kernel.grad()``, real atomics) for the table gradient. Timings cover the kernels only (the
inputs live in Taichi fields, the copy from torch is not timed); the result is checked against
the torch twin once per size so the comparison is between equal computations.

Importing this module raises ImportError when ``taichi`` is absent; callers skip cleanly.
"""

from __future__ import annotations

from typing import Any

import taichi as ti
import torch

from warpnerf.bench.timing import median_ms
from warpnerf.ops.hash_encoding import HashGridConfig
from warpnerf.twins.hashgrid import hash_encode_torch

_initialised = False


def _init() -> None:
    global _initialised
    if not _initialised:
        ti.init(arch=ti.cpu, default_fp=ti.f32, log_level=ti.WARN)
        _initialised = True


def _build(n: int, config: HashGridConfig):
    """Fields and the forward kernel for ``n`` points (T, F, L baked in as constants)."""
    levels, size, features = config.num_levels, config.table_size, config.features_per_level
    res = ti.field(ti.i32, shape=levels)
    hashed = ti.field(ti.i32, shape=levels)
    pos = ti.Vector.field(3, ti.f32, shape=n)
    table = ti.field(ti.f32, shape=(levels, size, features), needs_grad=True)
    out = ti.field(ti.f32, shape=(n, levels * features), needs_grad=True)
    res.from_numpy(torch.tensor(config.resolutions, dtype=torch.int32).numpy())
    hashed.from_numpy(torch.tensor(config.hashed, dtype=torch.int32).numpy())

    @ti.kernel
    def encode():
        for i, l in ti.ndrange(n, levels):
            r = res[l]
            p = ti.math.clamp(pos[i], 0.0, 1.0) * ti.cast(r, ti.f32)
            c = ti.min(ti.cast(ti.floor(p), ti.i32), r - 1)
            f = p - ti.cast(c, ti.f32)
            acc = ti.Vector.zero(ti.f32, features)
            for dz, dy, dx in ti.static(ti.ndrange(2, 2, 2)):
                v = c + ti.Vector([dx, dy, dz])
                w = (f[0] if dx else 1.0 - f[0]) * (
                    (f[1] if dy else 1.0 - f[1]) * (f[2] if dz else 1.0 - f[2])
                )
                h = ti.cast(v[0], ti.u32) ^ (ti.cast(v[1], ti.u32) * ti.u32(2654435761))
                h = (h ^ (ti.cast(v[2], ti.u32) * ti.u32(805459861))) & ti.u32(size - 1)
                d = v[0] + (r + 1) * (v[1] + (r + 1) * v[2])
                row = ti.select(hashed[l] != 0, ti.cast(h, ti.i32), d)
                acc += w * ti.Vector([table[l, row, k] for k in ti.static(range(features))])
            for k in ti.static(range(features)):
                out[i, l * features + k] = acc[k]

    return pos, table, out, encode


def bench_taichi_hash_encoding(
    log2_sizes: tuple[int, ...] = (14, 16, 19),
    num_points: int = 131072,
    num_levels: int = 16,
    features: int = 2,
    reps: int = 5,
    seed: int = 0,
) -> dict[str, dict[str, Any]]:
    """Forward and forward+backward (table gradient by Taichi autodiff) times in ms.

    Returns:
        ``{"log2_T=16": {"taichi_fwd_ms", "taichi_fwd_bwd_ms", "max_abs_err_vs_twin"}, ...}``.
    """
    _init()
    gen = torch.Generator().manual_seed(seed)
    positions = torch.rand(num_points, 3, generator=gen)
    results = {}
    for log2_t in log2_sizes:
        config = HashGridConfig(
            num_levels=num_levels, features_per_level=features, log2_hashmap_size=log2_t
        )
        pos, table, out, encode = _build(num_points, config)
        values = torch.empty(num_levels, config.table_size, features).uniform_(-1, 1, generator=gen)
        pos.from_torch(positions)
        table.from_torch(values)
        out.grad.from_torch(torch.randn(num_points, config.output_dim, generator=gen))

        def forward(encode=encode) -> None:
            encode()
            ti.sync()

        def forward_backward(encode=encode, table=table) -> None:
            encode()
            table.grad.fill(0.0)
            encode.grad()
            ti.sync()

        times = median_ms({"fwd": forward, "fwd_bwd": forward_backward}, reps)
        twin = hash_encode_torch(positions, values, config.base_resolution, config.max_resolution)
        results[f"log2_T={log2_t}"] = {
            "taichi_fwd_ms": times["fwd"],
            "taichi_fwd_bwd_ms": times["fwd_bwd"],
            "max_abs_err_vs_twin": float((out.to_torch() - twin).abs().max()),
        }
    return results
