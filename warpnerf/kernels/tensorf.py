"""TensoRF's vector-matrix (VM) factor sampling as Warp kernels, forward and hand-written backward.

Conventions (exactly those of ``warpnerf.twins.tensorf`` and ``warpnerf.ops.tensorf``):

- A point ``x`` in the unit cube is clamped to ``[0, 1]^3`` (so its gradient is zero outside).
- The grid has ``N`` cells and ``N + 1`` vertices per axis. Per axis, with ``p = x * N``, the
  lower vertex is ``i0 = clamp(floor(p), 0, N - 1)`` and the weight of vertex ``i0 + 1`` is
  ``f = p - i0`` (so ``x = 1`` lands on vertex ``N`` with weight 1), as in the hash grid.
- Three components ``m`` (TensoRF's order): a plane over axes ``(a, b)`` and a line along the
  remaining axis ``c``: m = 0: plane (x, y), line z; m = 1: plane (x, z), line y; m = 2: plane
  (y, z), line x.
- ``planes`` is ``[3, N + 1, N + 1, R]`` indexed ``planes[m, i_a, i_b, r]`` and ``lines`` is
  ``[3, N + 1, R]`` indexed ``lines[m, i_c, r]``: the R rank values of one vertex are contiguous,
  so one point reads 4 + 2 runs of R floats per component. The kernels see the same memory as
  ``[3, N + 1, N + 1, R / K]`` and ``[3, N + 1, R / K]`` arrays of ``vector(K)`` (K, the widest
  of ``CHUNKS`` dividing R): K ranks per step, which the C++ compiler vectorises (measured on
  2e5 points, R = 48: 5x faster than one rank per step).
- The rank-r term of component m at a point is ``P_mr(a, b) * L_mr(c)``, P bilinear, L linear.
  ``reduce = 1`` writes ``out[i, 0] = sum_m sum_r`` (TensoRF's density feature); ``reduce = 0``
  writes ``out[i, m R + r]`` (the appearance features, component-major).

The backward is hand-written (one thread per point, no replay of the forward): it scatter-adds
the factor gradients with ``wp.atomic_add`` (on the CPU a launch is one thread, so the adds are
exact and deterministic; two host threads must never share a gradient buffer) and, on request,
writes each point's gradient (its own row: no atomics).

Both kernels are generic over the float type (float32, float64); the overloads are declared at
import so the module compiles once.
"""

from __future__ import annotations

from typing import Any

import warp as wp

FLOAT_TYPES = (wp.float32, wp.float64)
CHUNKS = (8, 4, 1)
"""Rank chunk widths K, widest first: a rank is processed K lanes at a time."""

# Nothing here is differentiated by the tape (the backward is hand-written): no adjoints to
# generate, which roughly halves the module's compile time.
wp.set_module_options({"enable_backward": False})


@wp.func
def _axis(u: Any, res: int):
    """Lower vertex i0 and fraction f of clamp(u, 0, 1) * res on one axis."""
    zero = type(u)(0.0)
    one = type(u)(1.0)
    p = wp.clamp(u, zero, one) * type(u)(res)
    i0 = wp.min(wp.max(int(wp.floor(p)), 0), res - 1)
    return i0, p - type(u)(i0)


@wp.func
def _inside(u: Any, res: int):
    """d clamp(u, 0, 1) * res / du: res inside [0, 1], 0 outside."""
    zero = type(u)(0.0)
    one = type(u)(1.0)
    return wp.where(u >= zero and u <= one, type(u)(res), zero)


@wp.func
def _component_forward(
    planes: wp.array4d(dtype=Any),
    lines: wp.array3d(dtype=Any),
    m: int,
    a0: int,
    fa: Any,
    b0: int,
    fb: Any,
    c0: int,
    fc: Any,
    reduce: int,
    out_terms: wp.array2d(dtype=Any),
    i: int,
):
    """Rank terms of component m at one point: written to ``out_terms`` or (reduce) summed."""
    one = type(fa)(1.0)
    ga = one - fa
    gb = one - fb
    gc = one - fc
    w00 = ga * gb
    w10 = fa * gb
    w01 = ga * fb
    w11 = fa * fb
    chunks = planes.shape[3]
    acc = type(fa)(0.0)
    for r in range(chunks):
        pv = w00 * planes[m, a0, b0, r] + w10 * planes[m, a0 + 1, b0, r]
        pv = pv + w01 * planes[m, a0, b0 + 1, r] + w11 * planes[m, a0 + 1, b0 + 1, r]
        lv = gc * lines[m, c0, r] + fc * lines[m, c0 + 1, r]
        if reduce != 0:
            acc = acc + wp.dot(pv, lv)
        else:
            out_terms[i, m * chunks + r] = wp.cw_mul(pv, lv)
    return acc


@wp.kernel
def vm_forward(
    points: wp.array(dtype=Any),
    planes: wp.array4d(dtype=Any),
    lines: wp.array3d(dtype=Any),
    res: int,
    reduce: int,
    out_sum: wp.array(dtype=Any),
    out_terms: wp.array2d(dtype=Any),
):
    """VM features of points (module docstring).

    Args:
        points: [M] vec3, points in the unit cube (clamped).
        planes: [3, N + 1, N + 1, R / K] vecK plane factors.
        lines: [3, N + 1, R / K] vecK line factors.
        res: N, cells per axis.
        reduce: 1 to write the sum over components and ranks into ``out_sum`` ([M]); 0 to
            write every term into ``out_terms`` ([M, 3 R / K] vecK). The other is not touched.
        out_sum, out_terms: the features (overwritten).
    """
    i = wp.tid()
    p = points[i]
    x0, fx = _axis(p[0], res)
    y0, fy = _axis(p[1], res)
    z0, fz = _axis(p[2], res)
    s = _component_forward(planes, lines, 0, x0, fx, y0, fy, z0, fz, reduce, out_terms, i)
    s = s + _component_forward(planes, lines, 1, x0, fx, z0, fz, y0, fy, reduce, out_terms, i)
    s = s + _component_forward(planes, lines, 2, y0, fy, z0, fz, x0, fx, reduce, out_terms, i)
    if reduce != 0:
        out_sum[i] = s


@wp.func
def _component_backward(
    planes: wp.array4d(dtype=Any),
    lines: wp.array3d(dtype=Any),
    m: int,
    a0: int,
    fa: Any,
    b0: int,
    fb: Any,
    c0: int,
    fc: Any,
    reduce: int,
    grad_sum: wp.array(dtype=Any),
    grad_terms: wp.array2d(dtype=Any),
    i: int,
    grad_planes: wp.array4d(dtype=Any),
    grad_lines: wp.array3d(dtype=Any),
    want_factors: int,
    want_points: int,
):
    """Backward of ``_component_forward``: scatter factor gradients, return d/d(fa, fb, fc)."""
    one = type(fa)(1.0)
    ga = one - fa
    gb = one - fb
    gc = one - fc
    w00 = ga * gb
    w10 = fa * gb
    w01 = ga * fb
    w11 = fa * fb
    chunks = planes.shape[3]
    da = type(fa)(0.0)
    db = type(fa)(0.0)
    dc = type(fa)(0.0)
    g_sum = type(fa)(0.0)
    if reduce != 0:
        g_sum = grad_sum[i]
    for r in range(chunks):
        p00 = planes[m, a0, b0, r]
        p10 = planes[m, a0 + 1, b0, r]
        p01 = planes[m, a0, b0 + 1, r]
        p11 = planes[m, a0 + 1, b0 + 1, r]
        l0 = lines[m, c0, r]
        l1 = lines[m, c0 + 1, r]
        pv = w00 * p00 + w10 * p10 + w01 * p01 + w11 * p11
        lv = gc * l0 + fc * l1
        gp = g_sum * lv  # upstream gradient of the plane values
        gl = g_sum * pv  # upstream gradient of the line values
        if reduce == 0:
            g = grad_terms[i, m * chunks + r]
            gp = wp.cw_mul(g, lv)
            gl = wp.cw_mul(g, pv)
        if want_factors != 0:
            wp.atomic_add(grad_planes, m, a0, b0, r, w00 * gp)
            wp.atomic_add(grad_planes, m, a0 + 1, b0, r, w10 * gp)
            wp.atomic_add(grad_planes, m, a0, b0 + 1, r, w01 * gp)
            wp.atomic_add(grad_planes, m, a0 + 1, b0 + 1, r, w11 * gp)
            wp.atomic_add(grad_lines, m, c0, r, gc * gl)
            wp.atomic_add(grad_lines, m, c0 + 1, r, fc * gl)
        if want_points != 0:
            da = da + wp.dot(gp, gb * (p10 - p00) + fb * (p11 - p01))
            db = db + wp.dot(gp, ga * (p01 - p00) + fa * (p11 - p10))
            dc = dc + wp.dot(gl, l1 - l0)
    return da, db, dc


@wp.kernel
def vm_backward(
    points: wp.array(dtype=Any),
    planes: wp.array4d(dtype=Any),
    lines: wp.array3d(dtype=Any),
    res: int,
    reduce: int,
    grad_sum: wp.array(dtype=Any),
    grad_terms: wp.array2d(dtype=Any),
    grad_planes: wp.array4d(dtype=Any),
    grad_lines: wp.array3d(dtype=Any),
    want_factors: int,
    want_points: int,
    grad_points: wp.array(dtype=Any),
):
    """Hand-written backward of ``vm_forward``.

    When ``want_factors`` is 1, scatter-adds into ``grad_planes`` and ``grad_lines``; when
    ``want_points`` is 1, adds ``d out / d x`` contracted with the upstream gradient into
    ``grad_points[i]`` (zero along an axis where the point was clamped).

    Args:
        points, planes, lines, res, reduce: as in ``vm_forward``.
        grad_sum: [M], upstream gradient of ``out_sum`` (read when ``reduce`` is 1).
        grad_terms: [M, 3 R / K] vecK, upstream gradient of ``out_terms`` (when 0).
        grad_planes: [3, N + 1, N + 1, R / K] vecK, accumulated into (atomics).
        grad_lines: [3, N + 1, R / K] vecK, accumulated into (atomics).
        want_factors: 1 to accumulate factor gradients, 0 to skip them.
        want_points: 1 to accumulate point gradients, 0 to skip them.
        grad_points: [M] vec3, accumulated into (one thread per point).
    """
    i = wp.tid()
    p = points[i]
    x0, fx = _axis(p[0], res)
    y0, fy = _axis(p[1], res)
    z0, fz = _axis(p[2], res)
    dx0, dy0, dz0 = _component_backward(
        planes, lines, 0, x0, fx, y0, fy, z0, fz, reduce, grad_sum, grad_terms, i,
        grad_planes, grad_lines, want_factors, want_points,
    )  # fmt: skip
    dx1, dz1, dy1 = _component_backward(
        planes, lines, 1, x0, fx, z0, fz, y0, fy, reduce, grad_sum, grad_terms, i,
        grad_planes, grad_lines, want_factors, want_points,
    )  # fmt: skip
    dy2, dz2, dx2 = _component_backward(
        planes, lines, 2, y0, fy, z0, fz, x0, fx, reduce, grad_sum, grad_terms, i,
        grad_planes, grad_lines, want_factors, want_points,
    )  # fmt: skip
    if want_points != 0:
        d = type(p)(dx0 + dx1 + dx2, dy0 + dy1 + dy2, dz0 + dz1 + dz2)
        scale = type(p)(_inside(p[0], res), _inside(p[1], res), _inside(p[2], res))
        grad_points[i] = grad_points[i] + wp.cw_mul(scale, d)


def chunk_size(rank: int) -> int:
    """K, the widest chunk in ``CHUNKS`` that divides ``rank``."""
    return next(k for k in CHUNKS if rank % k == 0)


def _declare_overloads() -> dict:
    """Concrete overloads: ("forward" | "backward", float type, K)."""
    kernels = {}
    for scalar in FLOAT_TYPES:
        vec3 = wp.types.vector(3, scalar)
        for k in CHUNKS:
            vec = wp.types.vector(k, scalar)
            kernels["forward", scalar, k] = wp.overload(
                vm_forward,
                {
                    "points": wp.array(dtype=vec3),
                    "planes": wp.array4d(dtype=vec),
                    "lines": wp.array3d(dtype=vec),
                    "out_sum": wp.array(dtype=scalar),
                    "out_terms": wp.array2d(dtype=vec),
                },
            )
            kernels["backward", scalar, k] = wp.overload(
                vm_backward,
                {
                    "points": wp.array(dtype=vec3),
                    "planes": wp.array4d(dtype=vec),
                    "lines": wp.array3d(dtype=vec),
                    "grad_sum": wp.array(dtype=scalar),
                    "grad_terms": wp.array2d(dtype=vec),
                    "grad_planes": wp.array4d(dtype=vec),
                    "grad_lines": wp.array3d(dtype=vec),
                    "grad_points": wp.array(dtype=vec3),
                },
            )
    return kernels


KERNELS = _declare_overloads()
