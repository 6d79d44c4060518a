"""Ray-box intersection and ray marching through an occupancy mask (pure Warp, no gradients).

Conventions (the torch twin in ``warpnerf.twins.march`` does exactly the same arithmetic):

* Slab method with ``inv_d = 1 / d``. An axis with ``d == 0`` (a ray parallel to that slab) is
  handled explicitly: the slab is the whole line when ``lo <= o <= hi`` and empty otherwise, so
  ``0 * inf`` never produces NaN. ``near``/``far`` are the initial values of the entry/exit folds,
  i.e. ``t_near = max(near, entries)``, ``t_far = min(far, exits)``; a hit needs ``t_near < t_far``.
* A sample interval is ``[t0, t1]`` with ``t1 = min(next t, t_far)``; it is kept when its midpoint
  ``(t0 + t1) / 2`` lies in an occupied cell: ``u = (o + d * t_mid - lo) * scale`` (``scale = res /
  (hi - lo)``), ``cell = clamp(floor(u), 0, res - 1)``.
* Fixed step (``cone == 0``): ``t_k = t_near + k * step`` (the lattice, never accumulated).
  Cone stepping (``cone > 0``): ``t_{k+1} = t_k + clamp(t_k * cone, step, step_max)``.
* The first ``cap`` kept intervals of a ray are its samples.

Skipping is only an optimisation: it never changes which intervals are kept. A grid lookup at a
midpoint also returns a t up to which its answer holds: the ray's exit from the cell (or, for an
empty cell, from the largest empty block around it: 4^3 cells, then 16^3, from two coarse masks),
shrunk by ``SKIP_MARGIN`` cells on every side so that rounding in the cell index of later
midpoints cannot leave the block. Later midpoints before that t reuse the answer without a
lookup. With a fixed step an empty block is jumped over on the lattice, to the index
``floor((t_exit - t_near) / step - 1/2)`` (a further step of margin), and the count pass adds a
run of occupied intervals up to that index at once; with cone stepping the recursion is
stepped through without lookups. The fill pass starts at the first sample's interval, which the
count pass records (``resume_k``/``resume_t``).

The module disables floating-point contraction (``fuse_fp=False``) so that every ``a * b + c``
rounds twice, as in torch: Warp and the twin then produce bit-identical samples.
"""

from typing import Any

import warp as wp

wp.set_module_options({"enable_backward": False, "fuse_fp": False})

#: Shrink of a cell (in cells, each side) before skipping through it; see the module docstring.
SKIP_MARGIN = 0.01


@wp.func
def slab_fold(o: Any, d: Any, inv_d: Any, lo: Any, hi: Any, t_in: Any, t_out: Any):
    """Fold one axis' slab [lo, hi] into the running interval (t_in, t_out)."""
    if d == type(d)(0.0):
        if o < lo or o > hi:
            return type(d)(wp.inf), type(d)(-wp.inf)
        return t_in, t_out
    t1 = (lo - o) * inv_d
    t2 = (hi - o) * inv_d
    return wp.max(t_in, wp.min(t1, t2)), wp.min(t_out, wp.max(t1, t2))


@wp.func
def ray_box(o: Any, d: Any, inv_d: Any, lo: Any, hi: Any, near: Any, far: Any):
    """Entry and exit of a ray through the box [lo, hi], clamped to [near, far]."""
    t_in, t_out = slab_fold(o[0], d[0], inv_d[0], lo[0], hi[0], near, far)
    t_in, t_out = slab_fold(o[1], d[1], inv_d[1], lo[1], hi[1], t_in, t_out)
    t_in, t_out = slab_fold(o[2], d[2], inv_d[2], lo[2], hi[2], t_in, t_out)
    return t_in, t_out


@wp.func
def safe_inv(d: Any):
    """1 / d per component (0 where d == 0; slab_fold never reads those)."""
    zero = type(d[0])(0.0)
    one = type(d[0])(1.0)
    x = zero
    y = zero
    z = zero
    if d[0] != zero:
        x = one / d[0]
    if d[1] != zero:
        y = one / d[1]
    if d[2] != zero:
        z = one / d[2]
    return type(d)(x, y, z)


@wp.func
def block_exit(o: Any, d: Any, inv_d: Any, lo: Any, cell: Any, u: Any, a0: int, a1: int):
    """One axis: where the ray leaves the block [a0, a1) shrunk by SKIP_MARGIN (cell units).

    ``u`` is the current point in cell units; -inf when it is not safely inside the block.
    """
    b0 = type(u)(a0) + type(u)(SKIP_MARGIN)
    b1 = type(u)(a1) - type(u)(SKIP_MARGIN)
    if u < b0 or u > b1:
        return type(u)(-wp.inf)
    if d > type(d)(0.0):
        return (lo + b1 * cell - o) * inv_d
    if d < type(d)(0.0):
        return (lo + b0 * cell - o) * inv_d
    return type(u)(wp.inf)


@wp.func
def lookup(
    o: Any,
    d: Any,
    inv_d: Any,
    t_mid: Any,
    lo: Any,
    scale: Any,
    cell: Any,
    occ: wp.array3d(dtype=wp.uint8),
    coarse: wp.array3d(dtype=wp.uint8),
    coarse2: wp.array3d(dtype=wp.uint8),
    shift: int,
):
    """Whether t_mid's cell is occupied, and a t up to which that answer holds (t_mid if unsure).

    An empty cell in an empty coarse block (2^``shift`` cells per side) answers for the block.
    The block is shrunk by ``SKIP_MARGIN`` cells per side, so points before the returned t land
    in it even after rounding.
    """
    u = wp.cw_mul(o + d * t_mid - lo, scale)
    ix = wp.clamp(int(wp.floor(u[0])), 0, occ.shape[0] - 1)
    iy = wp.clamp(int(wp.floor(u[1])), 0, occ.shape[1] - 1)
    iz = wp.clamp(int(wp.floor(u[2])), 0, occ.shape[2] - 1)
    occupied = occ[ix, iy, iz] != wp.uint8(0)
    c0 = wp.vec3i(ix, iy, iz)
    c1 = wp.vec3i(ix + 1, iy + 1, iz + 1)
    if not occupied:
        bx = ix >> shift
        by = iy >> shift
        bz = iz >> shift
        if coarse[bx, by, bz] == wp.uint8(0):
            s2 = shift + shift
            if coarse2[ix >> s2, iy >> s2, iz >> s2] == wp.uint8(0):
                bx = ix >> s2
                by = iy >> s2
                bz = iz >> s2
            else:
                s2 = shift
            c0 = wp.vec3i(bx << s2, by << s2, bz << s2)
            c1 = wp.vec3i(
                wp.min((bx + 1) << s2, occ.shape[0]),
                wp.min((by + 1) << s2, occ.shape[1]),
                wp.min((bz + 1) << s2, occ.shape[2]),
            )
    t_x = block_exit(o[0], d[0], inv_d[0], lo[0], cell[0], u[0], c0[0], c1[0])
    t_y = block_exit(o[1], d[1], inv_d[1], lo[1], cell[1], u[1], c0[1], c1[1])
    t_z = block_exit(o[2], d[2], inv_d[2], lo[2], cell[2], u[2], c0[2], c1[2])
    t_exit = wp.min(t_x, wp.min(t_y, t_z))
    if t_exit > t_mid:
        return occupied, t_exit
    return occupied, t_mid


@wp.kernel
def coarse_kernel(occ: wp.array3d(dtype=wp.uint8), shift: int, coarse: wp.array3d(dtype=wp.uint8)):
    """coarse[b] = 1 iff a cell of block b (2^shift cells per side, clipped) is occupied."""
    bx, by, bz = wp.tid()
    found = wp.uint8(0)
    for ix in range(bx << shift, wp.min((bx + 1) << shift, occ.shape[0])):
        for iy in range(by << shift, wp.min((by + 1) << shift, occ.shape[1])):
            for iz in range(bz << shift, wp.min((bz + 1) << shift, occ.shape[2])):
                found = found | occ[ix, iy, iz]
    coarse[bx, by, bz] = wp.uint8(wp.min(int(found), 1))


@wp.kernel
def ray_aabb_kernel(
    origins: wp.array(dtype=Any),
    directions: wp.array(dtype=Any),
    lo: Any,
    hi: Any,
    near: Any,
    far: Any,
    t_near: wp.array(dtype=Any),
    t_far: wp.array(dtype=Any),
    hit: wp.array(dtype=wp.uint8),
):
    i = wp.tid()
    d = directions[i]
    t_in, t_out = ray_box(origins[i], d, safe_inv(d), lo, hi, near, far)
    if t_in < t_out:
        t_near[i] = t_in
        t_far[i] = t_out
        hit[i] = wp.uint8(1)
    else:
        t_near[i] = type(near)(0.0)
        t_far[i] = type(near)(0.0)
        hit[i] = wp.uint8(0)


@wp.func
def next_t(t0: Any, t_lo: Any, k: int, step: Any, cone: Any, step_max: Any):
    """The end of interval k starting at t0: the next lattice point, or t0 + the cone step."""
    if cone > type(cone)(0.0):
        return t0 + wp.clamp(t0 * cone, step, step_max)
    return t_lo + type(step)(k + 1) * step


@wp.kernel
def march_kernel(
    origins: wp.array(dtype=Any),
    directions: wp.array(dtype=Any),
    occ: wp.array3d(dtype=wp.uint8),
    coarse: wp.array3d(dtype=wp.uint8),
    coarse2: wp.array3d(dtype=wp.uint8),
    shift: int,
    lo: Any,
    hi: Any,
    scale: Any,
    cell: Any,
    near: Any,
    far: Any,
    step: Any,
    cone: Any,
    step_max: Any,
    max_samples: int,
    ray_start: int,
    ray_stride: int,
    write: int,
    offsets: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    resume_k: wp.array(dtype=wp.int32),
    resume_t: wp.array(dtype=Any),
    ray_indices: wp.array(dtype=wp.int32),
    t_starts: wp.array(dtype=Any),
    t_ends: wp.array(dtype=Any),
):
    """Count (write == 0) or fill (write == 1) the samples of ray ``ray_start + tid * ray_stride``.

    Count: ``counts[i]`` = samples (capped), ``resume_k/t[i]`` = index and start of the first one.
    Fill: marches from the resume point and writes ``counts[i]`` samples from ``offsets[i]`` on.
    A cell lookup also yields the t up to which the ray stays in that cell (``lookup``), so
    the following intervals reuse its state without lookups; an empty cell with a fixed step is
    jumped over on the lattice.
    """
    i = ray_start + wp.tid() * ray_stride
    o = origins[i]
    d = directions[i]
    inv_d = safe_inv(d)
    half = type(step)(0.5)
    inv_step = type(step)(1.0) / step
    fixed = cone == type(cone)(0.0)
    t_lo, t_hi = ray_box(o, d, inv_d, lo, hi, near, far)
    cap = max_samples
    base = wp.int32(0)
    k = wp.int32(0)
    t0 = t_lo
    if write != 0:
        cap = counts[i]
        base = offsets[i]
        if cap > 0:
            k = resume_k[i]
            t0 = resume_t[i]
    n = wp.int32(0)
    t_known = type(step)(-wp.inf)
    known_occupied = wp.bool(False)
    # lattice runs may be counted without stepping when no interval of the ray can be degenerate
    exact_runs = step > type(step)(1.0e-6) * wp.max(wp.abs(t_lo), wp.abs(t_hi))
    while n < cap and t0 < t_hi:
        t_next = next_t(t0, t_lo, k, step, cone, step_max)
        if not fixed and t_next <= t0:
            break
        t1 = wp.min(t_next, t_hi)
        k_next = k + 1
        run = wp.int32(0)
        if t1 > t0:
            t_mid = (t0 + t1) * half
            if t_mid >= t_known:
                known_occupied, t_known = lookup(
                    o, d, inv_d, t_mid, lo, scale, cell, occ, coarse, coarse2, shift
                )
                if fixed and t_known > t_mid:
                    # intervals before this lattice index have midpoints before t_known - step
                    x = (wp.min(t_known, t_hi) - t_lo) * inv_step - half
                    k_end = int(wp.floor(x))
                    if not known_occupied:
                        k_next = wp.max(k_next, k_end)
                    elif write == 0 and exact_runs and k_end > k_next:
                        run = wp.min(k_end - k, cap - n)
            if known_occupied:
                if write != 0:
                    ray_indices[base + n] = i
                    t_starts[base + n] = t0
                    t_ends[base + n] = t1
                elif n == 0:
                    resume_k[i] = k
                    resume_t[i] = t0
                if run > 0:
                    k_next = k + run
                    n += run
                else:
                    n += 1
        k = k_next
        if fixed:
            t0 = t_lo + type(step)(k) * step
        else:
            t0 = t_next
    if write == 0:
        counts[i] = n


def _overloads(vec, scalar):
    wp.overload(
        ray_aabb_kernel,
        {
            "origins": wp.array(dtype=vec),
            "directions": wp.array(dtype=vec),
            "lo": vec,
            "hi": vec,
            "near": scalar,
            "far": scalar,
            "t_near": wp.array(dtype=scalar),
            "t_far": wp.array(dtype=scalar),
            "hit": wp.array(dtype=wp.uint8),
        },
    )
    wp.overload(
        march_kernel,
        {
            "origins": wp.array(dtype=vec),
            "directions": wp.array(dtype=vec),
            "occ": wp.array3d(dtype=wp.uint8),
            "coarse": wp.array3d(dtype=wp.uint8),
            "coarse2": wp.array3d(dtype=wp.uint8),
            "shift": int,
            "lo": vec,
            "hi": vec,
            "scale": vec,
            "cell": vec,
            "near": scalar,
            "far": scalar,
            "step": scalar,
            "cone": scalar,
            "step_max": scalar,
            "max_samples": int,
            "ray_start": int,
            "ray_stride": int,
            "write": int,
            "offsets": wp.array(dtype=wp.int32),
            "counts": wp.array(dtype=wp.int32),
            "resume_k": wp.array(dtype=wp.int32),
            "resume_t": wp.array(dtype=scalar),
            "ray_indices": wp.array(dtype=wp.int32),
            "t_starts": wp.array(dtype=scalar),
            "t_ends": wp.array(dtype=scalar),
        },
    )


_overloads(wp.vec3f, wp.float32)
_overloads(wp.vec3d, wp.float64)
