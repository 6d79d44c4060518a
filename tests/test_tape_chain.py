"""One wp.Tape drives encode -> field heads -> composite -> shade; its gradient matches the twins.

The Warp-level launchers of the hash encoding, compositing and shading are chained on Warp
arrays inside a single tape (the compositing and encoding backwards enter it through
``tape.record_func``, the heads and shading through the tape's own adjoints). The same chain
written with the torch twins and differentiated by autograd is the reference.
"""

from typing import Any

import pytest
import torch
import warp as wp

from warpnerf import _wp
from warpnerf.ops.compositing import composite_wp
from warpnerf.ops.hash_encoding import HashGridConfig, hash_encode_wp
from warpnerf.ops.shading import lambertian_shade_wp
from warpnerf.packing import packed_to_padded
from warpnerf.twins.composite import composite_padded
from warpnerf.twins.hashgrid import hash_encode_torch
from warpnerf.twins.shading import lambertian_shade

CONFIG = HashGridConfig(
    num_levels=4, features_per_level=2, log2_hashmap_size=8, base_resolution=2, max_resolution=16
)


@wp.kernel
def field_heads(
    enc: wp.array2d(dtype=Any), sigma: wp.array(dtype=Any), feat: wp.array2d(dtype=Any)
):
    """sigma = exp(f0); albedo = sigmoid(f1..f3); raw normal = f4..f6 (one sample per thread)."""
    i = wp.tid()
    one = enc.dtype(1.0)
    sigma[i] = wp.exp(enc[i, 0] * enc.dtype(20.0))
    for c in range(3):
        feat[i, c] = one / (one + wp.exp(-enc[i, 1 + c] * enc.dtype(100.0)))
        feat[i, 3 + c] = enc[i, 4 + c] * enc.dtype(100.0) + enc.dtype(0.1)


def heads_torch(enc: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    albedo = torch.sigmoid(enc[:, 1:4] * 100.0)
    normal = enc[:, 4:7] * 100.0 + 0.1
    return torch.exp(enc[:, 0] * 20.0), torch.cat([albedo, normal], dim=1)


def _packed_rays(generator: torch.Generator, n_rays: int, max_count: int, dtype, device):
    counts = torch.randint(0, max_count + 1, (n_rays,), generator=generator)
    counts[0] = 0  # an empty ray composites to the background
    first = torch.cumsum(counts, 0) - counts
    packed_info = torch.stack([first, counts], 1).to(torch.int32)
    ray_indices = torch.repeat_interleave(torch.arange(n_rays), counts).to(torch.int32)
    n = int(counts.sum())
    positions = torch.rand(n, 3, generator=generator, dtype=dtype)
    t_starts = torch.rand(n, generator=generator, dtype=dtype)
    t_ends = t_starts + 0.05 + 0.1 * torch.rand(n, generator=generator, dtype=dtype)
    tensors = positions, t_starts, t_ends, ray_indices, packed_info
    return tuple(t.to(device) for t in tensors)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_one_tape_drives_encode_composite_shade(device, dtype):
    gen = torch.Generator().manual_seed(3)
    positions, t_starts, t_ends, ray_indices, packed_info = _packed_rays(gen, 9, 7, dtype, device)
    n, n_rays = positions.shape[0], packed_info.shape[0]
    table = (torch.rand(4, 256, 2, generator=gen, dtype=dtype) * 2 - 1).mul(0.05).to(device)
    lights = torch.nn.functional.normalize(torch.randn(2, 3, generator=gen, dtype=dtype), dim=1)
    ray_batch = (torch.arange(n_rays) % 2).to(torch.int32)
    upstream = torch.randn(n_rays, 3, generator=gen, dtype=dtype)
    lights, ray_batch, upstream = lights.to(device), ray_batch.to(device), upstream.to(device)
    scalar, vec3 = _wp.float_type(dtype), wp.vec3d if dtype == torch.float64 else wp.vec3f
    wdev = _wp.wp_device(device)

    table_grad = torch.zeros_like(table)
    tape = wp.Tape()
    pos_wp = _wp.to_wp(positions, vec3)
    table_wp = _wp.to_wp(table, grad=table_grad)
    enc = wp.zeros((n, CONFIG.output_dim), dtype=scalar, device=wdev, requires_grad=True)
    sigma = wp.zeros(n, dtype=scalar, device=wdev, requires_grad=True)
    feat = wp.zeros((n, 6), dtype=scalar, device=wdev, requires_grad=True)
    with tape:
        hash_encode_wp(pos_wp, table_wp, enc, CONFIG, tape=tape)
        wp.launch(field_heads, dim=n, inputs=[enc], outputs=[sigma, feat], device=wdev)
        out = composite_wp(
            sigma,
            feat,
            _wp.to_wp(t_starts),
            _wp.to_wp(t_ends),
            _wp.to_wp(ray_indices),
            _wp.to_wp(packed_info),
            _wp.to_wp(torch.ones(1, 6, dtype=dtype, device=device)),
            tape=tape,
        )
        rgb = lambertian_shade_wp(
            out.color[:, 0:3], out.color[:, 3:6], _wp.to_wp(lights), _wp.to_wp(ray_batch), tape=tape
        )
    tape.backward(grads={rgb: _wp.to_wp(upstream)})

    ref_table = table.clone().requires_grad_(True)
    sig_t, feat_t = heads_torch(hash_encode_torch(positions, ref_table, 2, 16))
    pad = [packed_to_padded(v, packed_info)[0] for v in (sig_t, feat_t)]
    mask = packed_to_padded(t_starts, packed_info)[1]
    ts, te = (packed_to_padded(v, packed_info)[0] for v in (t_starts, t_ends))
    color = composite_padded(
        pad[0], pad[1], ts, te, mask, torch.ones(6, dtype=dtype, device=device)
    )[0]
    rgb_ref = lambertian_shade(color[:, :3], color[:, 3:], lights, ray_batch)
    (rgb_ref * upstream).sum().backward()

    # The chain is a composition of ops each already matched to its twin; what this test adds is
    # that gradients flow through all of them in one tape. Tolerances: float32 rounding through
    # exp / sigmoid / transmittance products of ~10 samples (relative ~1e-5); float64 is exact to
    # its rounding.
    tol = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-9, atol=1e-11)
    torch.testing.assert_close(wp.to_torch(rgb), rgb_ref.detach(), **tol)
    assert float(ref_table.grad.abs().max()) > 1e-3  # the check below is not vacuous
    torch.testing.assert_close(table_grad, ref_table.grad, **tol)
