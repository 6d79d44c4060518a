"""Hash encoding: Warp op vs torch twin, hand-written backward vs the tape, threads, bad input."""

from __future__ import annotations

import pytest
import torch
import warp as wp
from hypothesis import given, settings
from hypothesis import strategies as st

from warpnerf.kernels import hashgrid as kernels
from warpnerf.ops.hash_encoding import (
    HashEncoding,
    HashGridConfig,
    hash_encode,
    hash_encode_wp,
    init_hash_table,
)
from warpnerf.twins.hashgrid import hash_encode_torch, level_resolutions

# Forward tolerance: each feature is a convex combination (weights >= 0, summing to 1) of 8
# table values in [-1, 1], computed by kernel and twin with the same operations in the same
# order. Only a compiler's FMA contraction can differ: at most one rounding of a value <= 1 per
# term, 8 ulp(1) = 4.8e-7 in float32. (On the CPU the results are in fact bit-identical.)
FWD_TOL = {torch.float32: dict(rtol=0.0, atol=1e-6), torch.float64: dict(rtol=0.0, atol=1e-14)}


def _cfg(levels, log2_t, base, finest, features=2):
    return HashGridConfig(
        num_levels=levels,
        features_per_level=features,
        log2_hashmap_size=log2_t,
        base_resolution=base,
        max_resolution=finest,
    )


CONFIGS = {
    "dense": _cfg(3, 12, 2, 15),  # N = 2, 5, 15: (N + 1)^3 <= T = 4096 everywhere (16^3 = T)
    "hashed": _cfg(3, 8, 8, 40),  # N = 8, 17, 40: (N + 1)^3 > T = 256 everywhere
    "boundary": _cfg(2, 12, 15, 16),  # 16^3 = 2^12 exactly: dense; 17^3 = 2^12 + 817: hashed
    # T = 2^13 is not a cube: 20^3 = 8000 <= 8192 < 21^3 = 9261, so N = 19 dense, N = 20 hashed.
    "not_a_cube": _cfg(2, 13, 19, 20),
    "mixed": _cfg(5, 13, 4, 200),  # N = 4, 10, 28, 75, 200: two dense levels, three hashed
    "f1": _cfg(4, 12, 4, 32, features=1),  # N = 4, 8, 16, 32: two dense, two hashed
    "f4": _cfg(4, 12, 4, 32, features=4),
    "f8": _cfg(4, 12, 4, 32, features=8),
}


def _inputs(config, n, device, dtype=torch.float32, seed=0, lo=-0.1, hi=1.1):
    """Random positions in [lo, hi]^3 (partly outside the cube) and a table uniform in [-1, 1]."""
    gen = torch.Generator().manual_seed(seed)
    positions = torch.rand(n, 3, generator=gen, dtype=dtype) * (hi - lo) + lo
    shape = (config.num_levels, config.table_size, config.features_per_level)
    table = torch.rand(shape, generator=gen, dtype=dtype) * 2 - 1
    return positions.to(device), table.to(device)


def _twin(positions, table, config):
    return hash_encode_torch(positions, table, config.base_resolution, config.max_resolution)


def _grads(fn, positions, table, grad_out):
    p = positions.clone().requires_grad_()
    t = table.clone().requires_grad_()
    torch.autograd.backward(fn(p, t), grad_out)
    return p.grad, t.grad


# ---------------------------------------------------------------- config
def test_resolutions_follow_the_geometric_series():
    assert HashGridConfig().resolutions == (
        16, 22, 30, 42, 58, 80, 111, 153, 212, 294, 406, 561, 776, 1072, 1482, 2048,
    )  # fmt: skip
    # b = 2 exactly: every level must land on its power of two despite rounding.
    assert HashGridConfig(num_levels=8).resolutions == (16, 32, 64, 128, 256, 512, 1024, 2048)
    assert HashGridConfig(num_levels=1, base_resolution=5, max_resolution=9).resolutions == (5,)
    for config in (*CONFIGS.values(), HashGridConfig(num_levels=11, max_resolution=4096)):
        want = level_resolutions(config.num_levels, config.base_resolution, config.max_resolution)
        assert list(config.resolutions) == want
    assert not any(CONFIGS["dense"].hashed) and all(CONFIGS["hashed"].hashed)
    assert CONFIGS["boundary"].hashed == (False, True)
    assert CONFIGS["f4"].resolutions == (4, 8, 16, 32)
    assert CONFIGS["f4"].hashed == (False, False, True, True)
    assert CONFIGS["not_a_cube"].hashed == (False, True)
    assert CONFIGS["mixed"].hashed == (False, False, True, True, True)
    config = HashGridConfig(num_levels=3, features_per_level=4, log2_hashmap_size=10)
    assert (config.table_size, config.output_dim, config.num_params) == (1024, 12, 3 * 1024 * 4)


# ---------------------------------------------------------------- forward
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_forward_matches_twin(device, name):
    config = CONFIGS[name]
    positions, table = _inputs(config, 3000, device)
    out = hash_encode(positions, table, config)
    assert out.shape == (3000, config.output_dim) and out.dtype == torch.float32
    torch.testing.assert_close(out, _twin(positions, table, config), **FWD_TOL[torch.float32])


def test_forward_float64_matches_twin(device):
    config = CONFIGS["mixed"]
    positions, table = _inputs(config, 2000, device, dtype=torch.float64)
    out = hash_encode(positions, table, config)
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, _twin(positions, table, config), **FWD_TOL[torch.float64])


def test_special_positions(device):
    """0, 1, every cell boundary k / N_l of every level, and points outside (clamped)."""
    config = CONFIGS["mixed"]
    coords = [torch.tensor([0.0, 1.0, 0.5, 1 - 2**-24, 2**-24])]
    coords += [torch.arange(n + 1, dtype=torch.float64) / n for n in config.resolutions]
    grid = torch.cat(coords).float()
    gen = torch.Generator().manual_seed(1)
    positions = grid[torch.randint(len(grid), (4000, 3), generator=gen)]
    positions[:8] = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 1.0, 0.0]] * 3)[:8]
    positions = positions.to(device)
    _, table = _inputs(config, 1, device)
    torch.testing.assert_close(
        hash_encode(positions, table, config),
        _twin(positions, table, config),
        **FWD_TOL[torch.float32],
    )
    outside = torch.tensor([[-0.5, 1.5, 0.25], [-1e9, 1e9, 2.0], [1.0 + 2**-23, -0.0, 7.0]])
    outside = outside.to(device)
    assert torch.equal(
        hash_encode(outside, table, config), hash_encode(outside.clamp(0, 1), table, config)
    )
    torch.testing.assert_close(
        hash_encode(outside, table, config), _twin(outside, table, config), **FWD_TOL[torch.float32]
    )


def test_empty_and_non_contiguous_inputs(device):
    config = CONFIGS["mixed"]
    positions, table = _inputs(config, 300, device)
    empty = torch.zeros(0, 3, device=device, requires_grad=True)
    out = hash_encode(empty, table, config)
    assert out.shape == (0, config.output_dim)
    out.sum().backward()
    assert empty.grad.shape == (0, 3)
    wide = torch.cat([positions, positions[:, :1]], dim=1)[:, :3]  # row stride 4
    assert not wide.is_contiguous()
    assert torch.equal(hash_encode(wide, table, config), hash_encode(positions, table, config))


# ---------------------------------------------------------------- backward
def _tape_reference(positions, table, grad_out, config):
    """Table and position gradients from the tape's own adjoint of the forward kernel."""
    n, levels, f = positions.shape[0], config.num_levels, config.features_per_level
    vec = wp.types.vector(f, wp.float32)
    pos_wp = wp.from_torch(positions.clone(), dtype=wp.vec3, requires_grad=True)
    table_wp = wp.from_torch(table.clone(), dtype=vec, requires_grad=True)
    out_wp = wp.zeros((n, levels), dtype=vec, device=pos_wp.device, requires_grad=True)
    kernel = kernels.KERNELS["forward", wp.float32, f]
    tape = wp.Tape()
    with tape:
        for level in range(levels):
            args = [
                level,
                config.resolutions[level],
                int(config.hashed[level]),
                config.table_size - 1,
            ]
            wp.launch(kernel, dim=n, inputs=[pos_wp, table_wp, *args, out_wp], device=pos_wp.device)
    tape.backward(
        grads={out_wp: wp.from_torch(grad_out.reshape(n, levels, f).contiguous(), dtype=vec)}
    )
    return wp.to_torch(pos_wp.grad).reshape(n, 3), wp.to_torch(table_wp.grad).reshape(table.shape)


def test_hand_written_backward_matches_tape_adjoint(device):
    config = CONFIGS["mixed"]
    positions, table = _inputs(config, 4000, device)
    grad_out = torch.randn(4000, config.output_dim, generator=torch.Generator().manual_seed(2))
    grad_out = grad_out.to(device)
    tape_pos, tape_table = _tape_reference(positions, table, grad_out, config)
    op_pos, op_table = _grads(lambda p, t: hash_encode(p, t, config), positions, table, grad_out)
    if device == "cpu":  # same products, same order of adds (corners reversed, as the adjoint)
        assert torch.equal(op_table, tape_table)
    else:  # GPU atomics add in any order
        torch.testing.assert_close(op_table, tape_table, rtol=1e-5, atol=1e-5)
    # Position gradients: the same terms grouped differently; |d out / d x| <= N_l * 2 |g| per
    # level, so compare relative to the largest gradient.
    scale = tape_pos.abs().max().item()
    torch.testing.assert_close(op_pos, tape_pos, rtol=0.0, atol=1e-6 * scale)


@pytest.mark.parametrize("name", ["mixed", "f1", "f8", "hashed"])
def test_backward_matches_twin(device, name):
    config = CONFIGS[name]
    positions, table = _inputs(config, 3000, device)
    gen = torch.Generator().manual_seed(3)
    grad_out = torch.randn(3000, config.output_dim, generator=gen).to(device)
    op = _grads(lambda p, t: hash_encode(p, t, config), positions, table, grad_out)
    twin = _grads(lambda p, t: _twin(p, t, config), positions, table, grad_out)
    # Table gradients are sums of w * g over the points hitting a row, added in another order
    # by torch's index backward: a few ulp of the sum of |w g|, itself < ~30 here.
    torch.testing.assert_close(op[1], twin[1], rtol=0.0, atol=3e-5)
    # Position gradients: N_l-scaled differences of corner features; relative to the largest.
    scale = twin[0].abs().max().item()
    torch.testing.assert_close(op[0], twin[0], rtol=0.0, atol=1e-6 * scale)
    outside = ((positions < 0) | (positions > 1)).to(device)
    assert bool((op[0][outside] == 0).all()) and bool((op[0][~outside] != 0).all())


def test_position_grad_only_when_requested(device):
    config = CONFIGS["mixed"]
    positions, table = _inputs(config, 500, device)
    table.requires_grad_()
    hash_encode(positions, table, config).sum().backward()
    assert positions.grad is None and table.grad is not None
    frozen = table.detach()
    p = positions.clone().requires_grad_()
    hash_encode(p, frozen, config).square().sum().backward()
    twin_p = positions.clone().requires_grad_()
    _twin(twin_p, frozen, config).square().sum().backward()
    torch.testing.assert_close(
        p.grad, twin_p.grad, rtol=1e-5, atol=1e-6 * twin_p.grad.abs().max().item()
    )


def test_gradcheck_float64(device):
    config = HashGridConfig(num_levels=2, log2_hashmap_size=8, base_resolution=2, max_resolution=8)
    assert config.hashed == (False, True)
    positions, table = _inputs(config, 6, device, dtype=torch.float64, lo=0.05, hi=0.95)
    positions.requires_grad_()
    table.requires_grad_()
    assert torch.autograd.gradcheck(lambda p, t: hash_encode(p, t, config), (positions, table))


def test_double_backward_raises(device):
    config = CONFIGS["mixed"]
    positions, table = _inputs(config, 50, device)
    positions.requires_grad_()
    (grad,) = torch.autograd.grad(
        hash_encode(positions, table, config).sum(), positions, create_graph=True
    )
    with pytest.raises(RuntimeError, match="double backward"):
        grad.sum().backward()


def test_two_threads_equal_one_thread_exactly(device):
    config = HashGridConfig(num_levels=7, log2_hashmap_size=12, max_resolution=512)
    positions, table = _inputs(config, 5000, device)
    grad_out = torch.randn(5000, config.output_dim, generator=torch.Generator().manual_seed(4))
    results = []
    for threads in (1, 2):
        fn = lambda p, t, k=threads: hash_encode(p, t, config, num_threads=k)  # noqa: E731
        results.append((fn(positions, table), *_grads(fn, positions, table, grad_out.to(device))))
    for one, two in zip(*results, strict=True):
        assert torch.equal(one, two)


@pytest.mark.parametrize("levels", [1, 2, 3, 4, 5, 6])
def test_level_pairs_equal_single_level_launches_exactly(device, levels):
    """The forward's pair kernel (and the trailing single level of an odd L) gives the bits of
    one ``encode_level`` launch per level written into a contiguous [N, L * F] output."""
    config = _cfg(levels, 10, 4, 90)  # N from 4 up: dense and hashed levels both
    positions, table = _inputs(config, 777, device, seed=levels)
    want = torch.zeros(777, config.output_dim, device=device)
    features = config.features_per_level
    vec = wp.types.vector(features, wp.float32)
    pos_wp = wp.from_torch(positions, dtype=wp.vec3)
    table_wp = wp.from_torch(table, dtype=vec)
    out_wp = wp.from_torch(want.view(777, levels, features), dtype=vec)
    for level in range(levels):
        args = [pos_wp, table_wp, level, config.resolutions[level], int(config.hashed[level])]
        args += [config.table_size - 1, out_wp]
        wp.launch(kernels.KERNELS["forward", wp.float32, features], 777, args, device=pos_wp.device)
    assert torch.equal(hash_encode(positions, table, config), want)


# ---------------------------------------------------------------- Warp-level launcher
def test_launcher_under_tape_matches_op(device):
    config = CONFIGS["mixed"]
    n = 1000
    positions, table = _inputs(config, n, device)
    grad_out = torch.randn(n, config.output_dim, generator=torch.Generator().manual_seed(5))
    pos_wp = wp.from_torch(positions.clone(), dtype=wp.vec3, requires_grad=True)
    table_wp = wp.from_torch(table.clone(), requires_grad=True)
    out_wp = wp.zeros((n, config.output_dim), dtype=float, device=pos_wp.device, requires_grad=True)
    tape = wp.Tape()
    with tape:
        assert hash_encode_wp(pos_wp, table_wp, out_wp, config, tape=tape) is out_wp
    tape.backward(grads={out_wp: wp.from_torch(grad_out.to(device))})
    op_pos, op_table = _grads(
        lambda p, t: hash_encode(p, t, config), positions, table, grad_out.to(device)
    )
    assert torch.equal(wp.to_torch(out_wp), hash_encode(positions, table, config))
    assert torch.equal(wp.to_torch(table_wp.grad), op_table)
    assert torch.equal(wp.to_torch(pos_wp.grad).reshape(n, 3), op_pos)
    tape.zero()
    assert not wp.to_torch(table_wp.grad).any() and not wp.to_torch(pos_wp.grad).any()
    plain = wp.zeros((n, config.output_dim), dtype=float, device=pos_wp.device)
    hash_encode_wp(pos_wp, table_wp, plain, config)  # no tape: two threads, forward only
    assert torch.equal(wp.to_torch(plain), wp.to_torch(out_wp))


def test_module_and_init(device):
    config = HashGridConfig(num_levels=4, log2_hashmap_size=10)
    enc = HashEncoding(config, generator=torch.Generator().manual_seed(0)).to(device)
    again = HashEncoding(config, generator=torch.Generator().manual_seed(0))
    assert enc.table.shape == (4, 1024, 2) and enc.output_dim == 8
    assert torch.equal(enc.table.detach().cpu(), again.table.detach())
    table = enc.table.detach()
    assert float(table.abs().max()) <= 1e-4 and float(table.std()) > 1e-5
    assert sum(p.numel() for p in enc.parameters()) == config.num_params
    enc(torch.rand(64, 3, device=device)).sum().backward()
    assert enc.table.grad is not None and enc.table.grad.abs().sum() > 0
    assert init_hash_table(config, dtype=torch.float64).dtype == torch.float64


@settings(max_examples=30, deadline=None)
@given(
    levels=st.integers(1, 4),
    features=st.sampled_from(kernels.FEATURE_SIZES),
    log2_t=st.integers(8, 12),
    base=st.integers(1, 40),
    growth=st.integers(1, 30),
    seed=st.integers(0, 2**31 - 1),
)
def test_property_op_matches_twin(levels, features, log2_t, base, growth, seed):
    config = HashGridConfig(
        num_levels=levels,
        features_per_level=features,
        log2_hashmap_size=log2_t,
        base_resolution=base,
        max_resolution=base * growth,
    )
    positions, table = _inputs(config, 200, "cpu", seed=seed, lo=-0.2, hi=1.2)
    gen = torch.Generator().manual_seed(seed)
    grad_out = torch.randn(200, config.output_dim, generator=gen)
    torch.testing.assert_close(
        hash_encode(positions, table, config),
        _twin(positions, table, config),
        **FWD_TOL[torch.float32],
    )
    op = _grads(lambda p, t: hash_encode(p, t, config), positions, table, grad_out)
    twin = _grads(lambda p, t: _twin(p, t, config), positions, table, grad_out)
    torch.testing.assert_close(op[1], twin[1], rtol=0.0, atol=1e-5)
    torch.testing.assert_close(
        op[0], twin[0], rtol=0.0, atol=1e-6 * max(1.0, twin[0].abs().max().item())
    )


# ---------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("kwargs", "error", "name"),
    [
        (dict(log2_hashmap_size=7), ValueError, "log2_hashmap_size"),
        (dict(log2_hashmap_size=25), ValueError, "log2_hashmap_size"),
        (dict(num_levels=0), ValueError, "num_levels"),
        (dict(features_per_level=3), ValueError, "features_per_level"),
        (dict(features_per_level=2.0), TypeError, "features_per_level"),
        (dict(base_resolution=0), ValueError, "base_resolution"),
        (dict(base_resolution=64, max_resolution=32), ValueError, "max_resolution"),
    ],
)
def test_bad_config(kwargs, error, name):
    with pytest.raises(error, match=name):
        HashGridConfig(**kwargs)


def test_bad_inputs(device):
    config = CONFIGS["mixed"]
    positions, table = _inputs(config, 10, device)
    nan = positions.clone()
    nan[3, 1] = float("nan")
    cases = [
        ((positions[:, :2], table), ValueError, "positions"),
        ((positions[None], table), ValueError, "positions"),
        ((positions.half(), table), TypeError, "positions"),
        ((positions.long(), table), TypeError, "positions"),
        ((nan, table), ValueError, "positions"),
        ((positions, table[:, :-1]), ValueError, "table"),
        ((positions, table[..., :1]), ValueError, "table"),
        ((positions, table.double()), TypeError, "table"),
        ((positions, table.to("meta")), ValueError, "table"),
        (([[0.5, 0.5, 0.5]], table), TypeError, "positions"),
    ]
    for args, error, name in cases:
        with pytest.raises(error, match=name):
            hash_encode(*args, config)
    with pytest.raises(TypeError, match="config"):
        hash_encode(positions, table, {"num_levels": 5})
    with pytest.raises(ValueError, match="num_threads"):
        hash_encode(positions, table, config, num_threads=3)


def test_launcher_bad_inputs(device):
    config = CONFIGS["mixed"]
    positions, table = _inputs(config, 10, device)
    pos_wp = wp.from_torch(positions, dtype=wp.vec3)
    table_wp = wp.from_torch(table)
    out_wp = wp.zeros((10, config.output_dim), dtype=float, device=pos_wp.device)
    with pytest.raises(ValueError, match="out"):
        hash_encode_wp(pos_wp, table_wp, out_wp, config, tape=wp.Tape())
    with pytest.raises(TypeError, match="positions"):
        hash_encode_wp(wp.from_torch(positions), table_wp, out_wp, config)
    with pytest.raises(TypeError, match="table"):
        hash_encode_wp(pos_wp, wp.from_torch(table.double()), out_wp, config)
    with pytest.raises(ValueError, match="out"):
        hash_encode_wp(
            pos_wp, table_wp, wp.zeros((10, 3), dtype=float, device=pos_wp.device), config
        )
    nan = positions.clone()
    nan[0, 0] = float("nan")
    with pytest.raises(ValueError, match="positions"):
        hash_encode_wp(wp.from_torch(nan, dtype=wp.vec3), table_wp, out_wp, config)


@pytest.mark.parametrize(("n", "levels"), [(1, 3), (50, 1), (1, 1)])
def test_outputs_never_alias_the_reused_scratch(device, n, levels):
    """The forward stages its output in a buffer reused by the next call: what it returns must
    be its own memory, also where N or L is 1 and a reshape could have been a view."""
    config = _cfg(levels, 10, 4, 90)
    positions, table = _inputs(config, n, device, seed=3)
    first = hash_encode(positions, table, config)
    kept = first.clone()
    hash_encode(positions.flip(0) * 0.5, table * 2.0, config)
    assert torch.equal(first, kept)
