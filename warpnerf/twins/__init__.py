"""Plain PyTorch twins of the Warp kernels: the same math written plainly.

They are the references the tests compare against and the baselines the benchmarks time.
"""
