"""Multiresolution hash encoding (Instant-NGP) as Warp kernels: one 1D launch per level.

Conventions (exactly those of ``warpnerf.twins.hashgrid`` and ``warpnerf.ops.hash_encoding``):

- A position ``x`` in the unit cube is clamped to ``[0, 1]^3`` (so its gradient is zero outside).
- Level ``l`` has ``N_l`` cells and ``N_l + 1`` vertices per axis. With ``p = x * N_l``, the
  lower corner is ``i0 = clamp(floor(p), 0, N_l - 1)`` and the trilinear weights come from
  ``frac = p - i0`` (so ``x = 1`` lands on vertex ``N_l`` with weight 1).
- Vertex ``(x, y, z)`` of a *dense* level (``(N_l + 1)^3 <= T``) is table row
  ``x + y (N_l + 1) + z (N_l + 1)^2``; on a *hashed* level it is row
  ``(x * 1 ^ y * 2654435761 ^ z * 805459861) mod T`` in uint32 arithmetic (T a power of two).
- Table ``[L, T]`` of ``vecF`` (a ``[L, T, F]`` float tensor); features ``[N, L]`` of ``vecF``
  indexed ``out[i, level]`` (a ``[N, L * F]`` tensor: level l at columns l F .. l F + F - 1).

Each kernel handles ONE level for all points (``dim = N``), or two neighbouring levels
(``encode_level_pair``, the forward's fast path): level-major processing keeps the working set to
one or two levels' tables, and two host threads can run alternate levels at once because
every launch writes only its own level (CPU atomics are plain read-modify-writes).

All kernels are generic over the float type (float32, float64) and the feature vector length
F in {1, 2, 4, 8}; the overloads are declared at import so the module compiles once.
"""

from __future__ import annotations

from typing import Any

import warp as wp

PRIME_Y = wp.constant(wp.uint32(2654435761))
PRIME_Z = wp.constant(wp.uint32(805459861))

FEATURE_SIZES = (1, 2, 4, 8)
FLOAT_TYPES = (wp.float32, wp.float64)


@wp.func
def _corner_rows(x0: int, y0: int, z0: int, res: int, hashed: int, mask: int):
    """Table rows of the 8 corners of the cell at (x0, y0, z0), ordered c = dx + 2 dy + 4 dz."""
    if hashed != 0:
        hx0 = wp.uint32(x0)
        hx1 = hx0 + wp.uint32(1)
        hy0 = wp.uint32(y0) * PRIME_Y
        hy1 = hy0 + PRIME_Y
        hz0 = wp.uint32(z0) * PRIME_Z
        hz1 = hz0 + PRIME_Z
        m = wp.uint32(mask)
        return (
            int((hx0 ^ hy0 ^ hz0) & m),
            int((hx1 ^ hy0 ^ hz0) & m),
            int((hx0 ^ hy1 ^ hz0) & m),
            int((hx1 ^ hy1 ^ hz0) & m),
            int((hx0 ^ hy0 ^ hz1) & m),
            int((hx1 ^ hy0 ^ hz1) & m),
            int((hx0 ^ hy1 ^ hz1) & m),
            int((hx1 ^ hy1 ^ hz1) & m),
        )
    sy = res + 1
    sz = sy * sy
    r = x0 + y0 * sy + z0 * sz
    return (r, r + 1, r + sy, r + sy + 1, r + sz, r + sz + 1, r + sz + sy, r + sz + sy + 1)


@wp.func
def _cell(p: Any, res: int):
    """Lower corner (x0, y0, z0) and fractions (fx, fy, fz) of clamp(p, 0, 1) * res."""
    zero = type(p[0])(0.0)
    one = type(p[0])(1.0)
    rf = type(p[0])(res)
    px = wp.clamp(p[0], zero, one) * rf
    py = wp.clamp(p[1], zero, one) * rf
    pz = wp.clamp(p[2], zero, one) * rf
    x0 = wp.min(wp.max(int(wp.floor(px)), 0), res - 1)
    y0 = wp.min(wp.max(int(wp.floor(py)), 0), res - 1)
    z0 = wp.min(wp.max(int(wp.floor(pz)), 0), res - 1)
    return x0, y0, z0, px - type(px)(x0), py - type(py)(y0), pz - type(pz)(z0)


@wp.func
def _interpolate(
    p: Any, table: wp.array2d(dtype=Any), level: int, res: int, hashed: int, mask: int
):
    """``sum_c w_c(p) table[level, row_c(p)]``: the trilinear blend of one level's 8 corners."""
    x0, y0, z0, fx, fy, fz = _cell(p, res)
    one = type(fx)(1.0)
    gx = one - fx
    gy = one - fy
    gz = one - fz
    r0, r1, r2, r3, r4, r5, r6, r7 = _corner_rows(x0, y0, z0, res, hashed, mask)
    lo = gy * gz
    hi = fy * gz
    acc = (gx * lo) * table[level, r0] + (fx * lo) * table[level, r1]
    acc = acc + (gx * hi) * table[level, r2] + (fx * hi) * table[level, r3]
    lo = gy * fz
    hi = fy * fz
    acc = acc + (gx * lo) * table[level, r4] + (fx * lo) * table[level, r5]
    acc = acc + (gx * hi) * table[level, r6] + (fx * hi) * table[level, r7]
    return acc


@wp.kernel
def encode_level(
    positions: wp.array(dtype=Any),
    table: wp.array2d(dtype=Any),
    level: int,
    res: int,
    hashed: int,
    mask: int,
    out: wp.array2d(dtype=Any),
):
    """Features of one level: ``out[i, level] = sum_c w_c(x_i) table[level, row_c(x_i)]``.

    Args:
        positions: [N] vec3, points in the unit cube (clamped).
        table: [L, T] vecF, the feature table.
        level: the level to encode.
        res: N_l, cells per axis at this level.
        hashed: 1 for a hashed level, 0 for a dense one.
        mask: T - 1 (T is a power of two).
        out: [N, L] vecF, written at column ``level`` (any strides).
    """
    i = wp.tid()
    out[i, level] = _interpolate(positions[i], table, level, res, hashed, mask)


@wp.kernel(enable_backward=False)
def encode_level_pair(
    positions: wp.array(dtype=Any),
    table: wp.array2d(dtype=Any),
    level: int,
    res: int,
    hashed: int,
    res_next: int,
    hashed_next: int,
    mask: int,
    out: wp.array2d(dtype=Any),
):
    """``encode_level`` for levels ``level`` and ``level + 1`` in one launch (the same arithmetic,
    so the same bits): a thread's fixed cost (launch step, position load, output write) is then
    paid once per two levels, measured 1.2x faster on the forward at N = 2^17, L = 16, F = 2.
    Arguments as in ``encode_level``; ``res_next`` / ``hashed_next`` describe ``level + 1``."""
    i = wp.tid()
    p = positions[i]
    out[i, level] = _interpolate(p, table, level, res, hashed, mask)
    out[i, level + 1] = _interpolate(p, table, level + 1, res_next, hashed_next, mask)


@wp.kernel(enable_backward=False)
def encode_level_backward(
    positions: wp.array(dtype=Any),
    table: wp.array2d(dtype=Any),
    level: int,
    res: int,
    hashed: int,
    mask: int,
    grad_out: wp.array2d(dtype=Any),
    grad_table: wp.array2d(dtype=Any),
    want_table: int,
    want_positions: int,
    grad_positions: wp.array(dtype=Any),
):
    """Hand-written backward of ``encode_level`` (no replay of the forward).

    When ``want_table`` is 1, scatter-adds ``w_c * grad_out[i, level]`` into
    ``grad_table[level, row_c]`` for the 8 corners; when ``want_positions`` is 1, adds this
    level's ``d out / d x`` contracted with ``grad_out`` into ``grad_positions[i]`` (zero where
    the position was clamped).

    Args:
        positions, table, level, res, hashed, mask: as in ``encode_level``.
        grad_out: [N, L] vecF, upstream gradient of ``out``.
        grad_table: [L, T] vecF, accumulated into (only row ``level`` is touched).
        want_table: 1 to accumulate table gradients, 0 to skip them.
        want_positions: 1 to accumulate position gradients, 0 to skip them.
        grad_positions: [N] vec3, accumulated into (read-modify-write, one thread per point).
    """
    i = wp.tid()
    p = positions[i]
    x0, y0, z0, fx, fy, fz = _cell(p, res)
    one = type(fx)(1.0)
    gx = one - fx
    gy = one - fy
    gz = one - fz
    r0, r1, r2, r3, r4, r5, r6, r7 = _corner_rows(x0, y0, z0, res, hashed, mask)
    g = grad_out[i, level]
    if want_table != 0:
        # Corners in reverse order, as the tape's adjoint of encode_level visits them: with two
        # corners on one hashed row, the sums then round alike and the results are bit-identical.
        lo = gy * fz
        hi = fy * fz
        wp.atomic_add(grad_table, level, r7, (fx * hi) * g)
        wp.atomic_add(grad_table, level, r6, (gx * hi) * g)
        wp.atomic_add(grad_table, level, r5, (fx * lo) * g)
        wp.atomic_add(grad_table, level, r4, (gx * lo) * g)
        lo = gy * gz
        hi = fy * gz
        wp.atomic_add(grad_table, level, r3, (fx * hi) * g)
        wp.atomic_add(grad_table, level, r2, (gx * hi) * g)
        wp.atomic_add(grad_table, level, r1, (fx * lo) * g)
        wp.atomic_add(grad_table, level, r0, (gx * lo) * g)
    if want_positions != 0:
        # e_c = <grad_out, table row of corner c>; the weights' partial derivatives do the rest.
        e0 = wp.dot(g, table[level, r0])
        e1 = wp.dot(g, table[level, r1])
        e2 = wp.dot(g, table[level, r2])
        e3 = wp.dot(g, table[level, r3])
        e4 = wp.dot(g, table[level, r4])
        e5 = wp.dot(g, table[level, r5])
        e6 = wp.dot(g, table[level, r6])
        e7 = wp.dot(g, table[level, r7])
        dx = gy * gz * (e1 - e0) + fy * gz * (e3 - e2) + gy * fz * (e5 - e4) + fy * fz * (e7 - e6)
        dy = gx * gz * (e2 - e0) + fx * gz * (e3 - e1) + gx * fz * (e6 - e4) + fx * fz * (e7 - e5)
        dz = gx * gy * (e4 - e0) + fx * gy * (e5 - e1) + gx * fy * (e6 - e2) + fx * fy * (e7 - e3)
        zero = type(fx)(0.0)
        rf = type(fx)(res)
        inside = type(p)(
            wp.where(p[0] >= zero and p[0] <= one, rf, zero),
            wp.where(p[1] >= zero and p[1] <= one, rf, zero),
            wp.where(p[2] >= zero and p[2] <= one, rf, zero),
        )
        grad_positions[i] = grad_positions[i] + wp.cw_mul(inside, type(p)(dx, dy, dz))


@wp.kernel(enable_backward=False)
def accumulate(dst: wp.array(dtype=Any), src: wp.array(dtype=Any)):
    """``dst[i] += src[i]`` (adds one lane's position gradients into the result)."""
    i = wp.tid()
    dst[i] = dst[i] + src[i]


def _declare_overloads() -> dict:
    """Concrete overloads: ("forward" | "pair" | "backward", float type, F), ("accumulate", float
    type)."""
    kernels = {}
    for scalar in FLOAT_TYPES:
        vec3 = wp.types.vector(3, scalar)
        for f in FEATURE_SIZES:
            feat = wp.types.vector(f, scalar)
            kernels["forward", scalar, f] = wp.overload(
                encode_level,
                {
                    "positions": wp.array(dtype=vec3),
                    "table": wp.array2d(dtype=feat),
                    "out": wp.array2d(dtype=feat),
                },
            )
            kernels["pair", scalar, f] = wp.overload(
                encode_level_pair,
                {
                    "positions": wp.array(dtype=vec3),
                    "table": wp.array2d(dtype=feat),
                    "out": wp.array2d(dtype=feat),
                },
            )
            kernels["backward", scalar, f] = wp.overload(
                encode_level_backward,
                {
                    "positions": wp.array(dtype=vec3),
                    "table": wp.array2d(dtype=feat),
                    "grad_out": wp.array2d(dtype=feat),
                    "grad_table": wp.array2d(dtype=feat),
                    "grad_positions": wp.array(dtype=vec3),
                },
            )
        kernels["accumulate", scalar] = wp.overload(
            accumulate, {"dst": wp.array(dtype=vec3), "src": wp.array(dtype=vec3)}
        )
    return kernels


KERNELS = _declare_overloads()
