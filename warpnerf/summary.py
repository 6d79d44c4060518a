"""A run's ``summary.json``: one builder for generation, the fit and experiments' runs."""

from __future__ import annotations

import resource
import statistics

import torch

from warpnerf import precision, wait_policy


def peak_rss_mb() -> float:
    """The process's peak resident memory so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def build(task, times: list[float], wall_s: float) -> dict:
    """The summary of a finished ``loop.Task``: what it was (``task.summary_fields()``), its
    steps, ``wall_time_s`` (this session's loop), ``train_time_s`` (time in steps over every
    session), the median s/step of this session (its first 5 steps left out when there are
    more), peak RSS, parameters, the representation's ``log_fields`` (the Gaussians' count),
    torch threads, the OpenMP wait policy and whether the CPU computes bfloat16 in hardware
    (``bf16_units``: where it does not, the fields' MLPs run float32). Evaluation and outputs
    are added by the caller."""
    return {
        **task.summary_fields(),
        "steps": task.step,
        "wall_time_s": round(wall_s, 2),
        "train_time_s": round(task.elapsed_s, 2),
        "s_per_step_median": statistics.median(times[5:] or times) if times else None,
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "parameters": task.representation.num_parameters(),
        **task.representation.log_fields(),
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": wait_policy.current(),
        "bf16_units": precision.cpu_has_bf16_units(),
    }
