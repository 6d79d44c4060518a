"""Occupancy-grid kernels (pure Warp, float32, no gradients): cell points, EMA update, threshold.

The grid has R^3 cells over a box; flat cell index ``c = (i * R + j) * R + k`` for integer cell
coordinates (i, j, k) along (x, y, z), i.e. C order of an [R, R, R] array indexed [i, j, k].

* ``cell_points_kernel``: the world point ``lo + ((i, j, k) + jitter) * cell_size`` of each cell.
* ``ema_kernel``: ``density[c] = max(density[c] * decay, sigma)`` for each chosen cell. The
  chosen cells must be distinct (one thread per cell, no two threads write the same entry); the
  caller guarantees it (``warpnerf.ops.marching.occupancy_ema_update_`` checks it).
* ``binarize_kernel``: ``mask = density > threshold`` as uint8.

Floating-point contraction is off (``fuse_fp=False``) so the torch twin matches bit for bit.
"""

import warp as wp

wp.set_module_options({"enable_backward": False, "fuse_fp": False})


@wp.kernel
def cell_points_kernel(
    cells: wp.array(dtype=wp.int32),
    jitter: wp.array(dtype=wp.vec3f),
    lo: wp.vec3f,
    cell_size: wp.vec3f,
    res: int,
    points: wp.array(dtype=wp.vec3f),
):
    m = wp.tid()
    c = cells[m]
    i = c // (res * res)
    j = (c // res) % res
    k = c % res
    u = jitter[m]
    ijk = wp.vec3f(float(i) + u[0], float(j) + u[1], float(k) + u[2])
    points[m] = lo + wp.cw_mul(ijk, cell_size)


@wp.kernel
def ema_kernel(
    cells: wp.array(dtype=wp.int32),
    sigma: wp.array(dtype=wp.float32),
    decay: float,
    density: wp.array(dtype=wp.float32),
):
    m = wp.tid()
    c = cells[m]
    density[c] = wp.max(density[c] * decay, sigma[m])


@wp.kernel
def binarize_kernel(
    density: wp.array(dtype=wp.float32),
    threshold: float,
    mask: wp.array(dtype=wp.uint8),
):
    c = wp.tid()
    if density[c] > threshold:
        mask[c] = wp.uint8(1)
    else:
        mask[c] = wp.uint8(0)
