"""Typed torch functions over the Warp kernels (zero-copy), differentiable where they say so."""
