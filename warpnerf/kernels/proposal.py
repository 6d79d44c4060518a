"""Proposal sampling kernels: inverse-CDF resampling of packed intervals, interlevel envelopes.

Pure Warp, no gradients (``enable_backward=False``): both kernels produce sample positions or
integer index ranges, which are not differentiated. The torch twin in
``warpnerf.twins.proposal`` does the same arithmetic in the same order, and the module is
compiled without floating-point contraction (``fuse_fp=False``), so results agree bit for bit.

``resample_kernel`` (one thread per ray). A ray's bins are its packed intervals
``[t_start_i, t_end_i]``, i = 0..n-1, in order (gaps between bins carry no mass). Bin i gets the
mass ``m_i = max(w_i, 0) + padding``; when the total is 0 (all weights 0 and no padding) the
masses fall back to the bin widths, i.e. uniform in t. The unnormalised CDF is the running sum
of the masses accumulated in float64 and rounded to float32 after each bin,
``C_i = f32(sum_{k<=i} m_k)``: exactly what ``torch.cumsum`` does for float32 on the CPU. Edge
k of K is the inverse CDF at ``u_k = (k + j_k) / K`` with ``j_k`` the caller's jitter in
[0, 1) (training, stratified) or 1/2 (evaluation, the strata's midpoints): with ``y = u_k *
C_{n-1}``, the bin is the first i with ``C_i > y`` (the last bin if none), and the edge is
``t_start_i + f (t_end_i - t_start_i)``, ``f = clamp((y - C_{i-1}) / (C_i - C_{i-1}), 0, 1)``
(``f = 0`` for a bin of zero mass). The u_k increase with k and the inverse CDF is monotone,
so a ray's edges are sorted; the kernel finds the bins by one merge-like walk, O(n + K).

``envelope_kernel`` (one thread per ray) gives, for each interval ``[t_j, t_{j+1}]`` of a ray's
K + 1 sorted edges, the range ``[lo_j, hi_j)`` of the M intervals ``[T_i, T_{i+1}]`` of the
ray's M + 1 sorted envelope edges that overlap it (open overlap: ``T_{i+1} > t_j`` and
``T_i < t_{j+1}``; intervals that only touch do not count): ``lo_j`` = the number of envelope
intervals with ``T_{i+1} <= t_j``, ``hi_j`` = the number with ``T_i < t_{j+1}``. The Mip-NeRF 360
envelope of interval j is then ``W[hi_j] - W[lo_j]`` with W the exclusive cumulative sum of the
envelope weights (computed in torch, where it is differentiable).
"""

import warp as wp

wp.set_module_options({"enable_backward": False, "fuse_fp": False})


@wp.kernel(enable_backward=False)
def resample_kernel(
    packed_info: wp.array2d(dtype=wp.int32),
    t_starts: wp.array(dtype=wp.float32),
    t_ends: wp.array(dtype=wp.float32),
    weights: wp.array(dtype=wp.float32),
    padding: wp.float32,
    jitter: wp.array(dtype=wp.float32),
    use_jitter: int,
    num_edges: int,
    out_offsets: wp.array(dtype=wp.int32),
    edges: wp.array(dtype=wp.float32),
):
    r = wp.tid()
    first = packed_info[r, 0]
    n = packed_info[r, 1]
    if n == 0:
        return
    acc = wp.float64(0.0)
    for i in range(n):
        acc += wp.float64(wp.max(weights[first + i], wp.float32(0.0)) + padding)
    total = wp.float32(acc)
    widths = wp.int32(0)
    if total == wp.float32(0.0):  # no mass anywhere: uniform in t (masses = bin widths)
        widths = 1
        acc = wp.float64(0.0)
        for i in range(n):
            acc += wp.float64(t_ends[first + i] - t_starts[first + i])
        total = wp.float32(acc)
    out = out_offsets[r]
    big_k = wp.float32(num_edges)
    i = wp.int32(0)
    acc = wp.float64(0.0)
    c_prev = wp.float32(0.0)
    s = first
    m = wp.max(weights[s], wp.float32(0.0)) + padding
    if widths == 1:
        m = t_ends[s] - t_starts[s]
    acc += wp.float64(m)
    c_cur = wp.float32(acc)
    for k in range(num_edges):
        j = wp.float32(0.5)
        if use_jitter != 0:
            j = jitter[out + k]
        u = (wp.float32(k) + j) / big_k
        y = u * total
        while y >= c_cur and i < n - 1:
            i += 1
            s = first + i
            m = wp.max(weights[s], wp.float32(0.0)) + padding
            if widths == 1:
                m = t_ends[s] - t_starts[s]
            acc += wp.float64(m)
            c_prev = c_cur
            c_cur = wp.float32(acc)
        f = wp.float32(0.0)
        denom = c_cur - c_prev
        if denom > wp.float32(0.0):
            f = wp.clamp((y - c_prev) / denom, wp.float32(0.0), wp.float32(1.0))
        t0 = t_starts[first + i]
        edges[out + k] = t0 + f * (t_ends[first + i] - t0)


@wp.kernel(enable_backward=False)
def envelope_kernel(
    t_edges: wp.array2d(dtype=wp.float32),
    env_edges: wp.array2d(dtype=wp.float32),
    lo: wp.array2d(dtype=wp.int32),
    hi: wp.array2d(dtype=wp.int32),
):
    r = wp.tid()
    n_int = t_edges.shape[1] - 1
    m_int = env_edges.shape[1] - 1
    a = wp.int32(0)  # envelope intervals with T_{a+1} <= t_j (non-decreasing in j)
    b = wp.int32(0)  # envelope intervals with T_b < t_{j+1}
    for j in range(n_int):
        t0 = t_edges[r, j]
        t1 = t_edges[r, j + 1]
        while a < m_int:  # (Warp's `and` need not short-circuit: no read past the row)
            if env_edges[r, a + 1] > t0:
                break
            a += 1
        while b < m_int:
            if env_edges[r, b] >= t1:
                break
            b += 1
        lo[r, j] = a
        hi[r, j] = b
