"""Pure Warp kernels (no torch). Each file holds one family; its torch twin is in warpnerf.twins."""
