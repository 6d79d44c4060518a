"""Lambertian shading with a per-batch light (pure Warp, pointwise; the tape adjoint is exact).

    n_hat = n / sqrt(|n|^2 + eps^2)        (normals arrive unnormalised, e.g. -grad sigma)
    l_hat = l / |l|                        (light direction of the point's batch element)
    shade = ambient + (1 - ambient) * relu(n_hat . l_hat)
    rgb   = albedo * shade                 (textureless: rgb = (shade, shade, shade))

The eps inside the square root keeps the normalisation smooth at n = 0 (a zero normal shades
with ambient only). ``relu`` is written as ``where(d > 0, d, 0)``, whose adjoint is 0 at d = 0
exactly (the same convention as ``torch.relu``). The light gets no gradient (it is sampled).
These kernels are straight-line code, so Warp's generated adjoint (tape or ``adjoint=True``
launch) gives the exact gradient w.r.t. albedo and normals.
"""

from typing import Any

import warp as wp


@wp.func
def lambert_factor(n: Any, light: Any, ambient: Any, eps: Any):
    """ambient + (1 - ambient) * relu(n_hat . l_hat) for one point."""
    zero = type(ambient)(0.0)
    one = type(ambient)(1.0)
    inv_n = one / wp.sqrt(wp.dot(n, n) + eps * eps)
    inv_l = one / wp.length(light)
    d = wp.dot(n, light) * (inv_n * inv_l)
    return ambient + (one - ambient) * wp.where(d > zero, d, zero)


@wp.func
def load_vec3(a: Any, i: int):
    """Row i of an [N, 3] array as a 3-vector."""
    return wp.vector(a[i, 0], a[i, 1], a[i, 2])


@wp.kernel
def lambertian_kernel(
    albedo: wp.array2d(dtype=Any),
    normals: wp.array2d(dtype=Any),
    light_dirs: wp.array2d(dtype=Any),
    batch_index: wp.array(dtype=wp.int32),
    ambient: Any,
    eps: Any,
    rgb: wp.array2d(dtype=Any),
):
    i = wp.tid()
    light = load_vec3(light_dirs, batch_index[i])
    s = lambert_factor(load_vec3(normals, i), light, ambient, eps)
    rgb[i, 0] = albedo[i, 0] * s
    rgb[i, 1] = albedo[i, 1] * s
    rgb[i, 2] = albedo[i, 2] * s


@wp.kernel
def textureless_kernel(
    normals: wp.array2d(dtype=Any),
    light_dirs: wp.array2d(dtype=Any),
    batch_index: wp.array(dtype=wp.int32),
    ambient: Any,
    eps: Any,
    rgb: wp.array2d(dtype=Any),
):
    i = wp.tid()
    light = load_vec3(light_dirs, batch_index[i])
    s = lambert_factor(load_vec3(normals, i), light, ambient, eps)
    rgb[i, 0] = s
    rgb[i, 1] = s
    rgb[i, 2] = s


def _overload_all() -> None:
    for scalar in (wp.float32, wp.float64):
        a = wp.array2d(dtype=scalar)
        wp.overload(
            lambertian_kernel,
            {
                "albedo": a,
                "normals": a,
                "light_dirs": a,
                "ambient": scalar,
                "eps": scalar,
                "rgb": a,
            },
        )
        wp.overload(
            textureless_kernel,
            {"normals": a, "light_dirs": a, "ambient": scalar, "eps": scalar, "rgb": a},
        )


_overload_all()
