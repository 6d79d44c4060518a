"""warpnerf: text-to-3D by score distillation on NVIDIA Warp kernels that run on the CPU."""

__version__ = "0.1.0"
