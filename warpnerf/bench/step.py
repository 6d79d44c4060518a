"""``warpnerf bench step``: where one generation step's time goes, method by backend.

A ``Generation`` for a catalogue prompt with the embedded prior (the defaults of ``generate``,
so the numbers are those of a real run's step) trains ``warmup`` steps of ``loop.Loop``, then
``steps`` timed steps (their median is the s/step). During the timed steps the pieces of the
step are wrapped with timers, on this run's objects only (nothing global is changed after the
call):

- a marched representation's ``march`` (the sampler: occupancy-grid march, or nerfacto's
  proposal networks), ``field`` (encoding + heads at the samples), ``normals`` (the extra
  density evaluations of shaded steps), ``composite``; a rasterised one's (Gaussians)
  ``project`` and ``rasterize`` (tile compositing); ``render other`` is the rest of the render
  (camera rays, sample points, gathers; the Gaussians' normals and shading);
- ``vae encode`` (DreamFusion), ``sds`` (the UNet's guided noise prediction, batch 2 x 2);
- ``backward`` (everything the loss's backward runs), ``optimizer``, ``grid update`` (the
  sampler's) or ``update`` (a representation without a sampler: the Gaussians' densification);
- ``other``: the step's total minus all of the above (camera sampling, losses, logging).

``backward`` is split further with ``torch.profiler`` over the timed steps: the autograd nodes
are grouped into the VAE encoder's convolutions, the MLP's matrix products, each Warp op's
hand-written backward and the rest of torch.
"""

from __future__ import annotations

import contextlib
import json
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch

from warpnerf import precision, wait_policy

#: Autograd node name fragments -> the group they are reported in (first match wins).
BACKWARD_GROUPS = (
    ("Convolution", "vae encoder (conv)"),
    ("_HashEncode", "hash encoding (warp)"),
    ("_VMSample", "tensorf sampling (warp)"),
    ("_Composite", "composite (warp)"),
    ("_Shade", "shading (warp)"),
    ("_Rasterize", "rasterize (warp)"),
    ("_Project", "projection (warp)"),
    ("Addmm", "mlp (matmul)"),
    ("Mm", "mlp (matmul)"),
)
_NODE = "autograd::engine::evaluate_function: "


class _Timers:
    """Accumulated seconds per label of wrapped callables (only while ``active``)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.active = False

    def wrap(self, label: str, fn: Callable) -> Callable:
        def timed(*args, **kwargs):
            if not self.active:
                return fn(*args, **kwargs)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - start

        return timed


@contextlib.contextmanager
def _patched(obj: Any, name: str, value: Any):
    """Set ``obj.name`` to ``value`` for the block (an instance or a module attribute)."""
    had = name in vars(obj)
    old = vars(obj).get(name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        if had:
            setattr(obj, name, old)
        else:
            delattr(obj, name)


def _backward_group(node: str) -> str:
    for fragment, group in BACKWARD_GROUPS:
        if fragment in node:
            return group
    return "other torch"


def _representation_patches(rep, timers: _Timers) -> list[tuple[Any, str, Callable]]:
    """The timed pieces of ``rep``'s render and update: the volume renderer's (its sampler's
    march and update, its field, normals and compositing) where it has a sampler and a field,
    the rasteriser's projection and compositing (used by Gaussians), and the representation's
    own ``update`` where there is no sampler."""
    from warpnerf import renderer
    from warpnerf.ops import gaussians as splats

    patches = [
        (
            renderer,
            "forward_difference_normals",
            timers.wrap("normals", renderer.forward_difference_normals),
        ),
        (renderer, "composite", timers.wrap("composite", renderer.composite)),
        (splats, "project_gaussians", timers.wrap("project", splats.project_gaussians)),
        (splats, "rasterize_projected", timers.wrap("rasterize", splats.rasterize_projected)),
    ]
    sampler, field = getattr(rep, "sampler", None), getattr(rep, "field", None)
    if field is not None:
        patches.append((field, "forward", timers.wrap("field", field.forward)))
    if sampler is None:
        return [*patches, (rep, "update", timers.wrap("update", rep.update))]
    return [
        *patches,
        (sampler, "march", timers.wrap("march", sampler.march)),
        (sampler, "update", timers.wrap("grid update", sampler.update)),
    ]


def bench_step(
    prompt: str = "a red cube",
    method: str = "dreamfusion",
    backend: str | None = None,
    steps: int = 30,
    warmup: int = 10,
    threads: int | None = None,
    overrides: dict | None = None,
) -> dict[str, Any]:
    """Profile ``steps`` training steps after ``warmup`` (module docstring).

    Args:
        prompt: a prompt the embedded prior knows. method, backend: as ``generate``'s (None:
            the default representation).
        steps: timed steps (>= 1). warmup: untimed steps first (>= 0; compiles, grid warm-up).
        threads: torch threads (default: torch's current setting).
        overrides: other config fields ({field path: value}).

    Returns:
        {"config": {...}, "s_per_step_median", "s_per_step": [..], "phases_s_per_step":
        {label: seconds per step}, "backward_s_per_step": {group: seconds per step},
        "torch_threads", "omp_wait_policy", "bf16_units"}.
    """
    from warpnerf import representations

    backend = representations.DEFAULT if backend is None else backend
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if warmup < 0:
        raise ValueError(f"warmup must be >= 0, got {warmup}")
    if threads is not None:
        if threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        torch.set_num_threads(threads)
    values = {("run", "steps"): warmup + steps, **(overrides or {})}
    run, loop = _warmed_run(prompt, method, backend, values, warmup)
    timers = _Timers()
    totals, backward = _timed_steps(run, loop, timers, steps)
    per = lambda d: dict(sorted(((k, v / steps) for k, v in d.items()), key=lambda kv: -kv[1]))  # noqa: E731
    return {
        "config": {"prompt": prompt, "method": method, "backend": backend},
        "steps": steps,
        "warmup": warmup,
        "s_per_step_median": statistics.median(totals),
        "s_per_step": totals,
        "phases_s_per_step": per(_phases(dict(timers.seconds), sum(totals))),
        "backward_s_per_step": per(backward),
        "torch_threads": torch.get_num_threads(),
        "omp_wait_policy": wait_policy.current(),
        "bf16_units": precision.cpu_has_bf16_units(),
        "parameters": run.representation.num_parameters(),
    }


def _warmed_run(prompt: str, method: str, backend: str, values: dict, warmup: int):
    """A generation of ``values``' length after ``warmup`` untimed steps, and its loop."""
    from warpnerf.generation import GenerateConfig, Generation
    from warpnerf.loop import Loop
    from warpnerf.prior.interface import load_prior

    config = GenerateConfig.defaults(prompt, method, backend, values)
    run = Generation(config, load_prior(config.prior.path))
    loop = Loop(run, lambda row: None, log_every=10**9, checkpoint_every=10**9, progress=False)
    for _ in range(warmup):
        loop.step()
    for hook in run.step_hooks:
        if hook.name == "size_hold":
            # The hold's checks are timed as they come; its target (DDIM samples, seconds, once
            # per run) is not a step's cost, so a stand-in that no render reaches replaces it.
            hook.hold.target = 1.0
    return run, loop


def _timed_steps(run, loop, timers: _Timers, steps: int) -> tuple[list[float], dict]:
    """``steps`` steps with every phase wrapped by ``timers`` and the backward profiled:
    (step times, {backward group: seconds})."""
    from warpnerf import sds
    from warpnerf.distillation import variants

    prior = run.prior
    patches = [
        (run.method, "latents", timers.wrap("render", run.method.latents)),
        (prior, "encode_image", timers.wrap("vae encode", prior.encode_image)),
        *_representation_patches(run.representation, timers),
        (sds, "sds_gradient", timers.wrap("sds", sds.sds_gradient)),
        (variants, "sds_gradient", timers.wrap("sds", variants.sds_gradient)),
        (torch.Tensor, "backward", timers.wrap("backward", torch.Tensor.backward)),
        (run.optimizer, "step", timers.wrap("optimizer", run.optimizer.step)),
    ]
    totals = []
    with contextlib.ExitStack() as stack:
        for obj, name, value in patches:
            stack.enter_context(_patched(obj, name, value))
        profiler = torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU])
        with profiler:
            timers.active = True
            for _ in range(steps):
                start = time.perf_counter()
                loop.step()
                totals.append(time.perf_counter() - start)
            timers.active = False
    backward: dict[str, float] = defaultdict(float)
    for event in profiler.events():
        if event.name.startswith(_NODE):
            backward[_backward_group(event.name[len(_NODE) :])] += event.cpu_time_total * 1e-6
    return totals, backward


#: The timed phases that run inside the method's render (``render other`` is the rest of it).
_INSIDE_RENDER = ("vae encode", "march", "field", "normals", "composite", "project", "rasterize")


def _phases(seconds: dict[str, float], total: float) -> dict[str, float]:
    """{phase: seconds} with the render split into its parts and ``other`` the untimed rest."""
    inside = sum(seconds.get(k, 0.0) for k in _INSIDE_RENDER)
    phases = {k: v for k, v in seconds.items() if k != "render"}
    phases["render other"] = max(seconds.get("render", 0.0) - inside, 0.0)
    phases["other"] = max(total - sum(phases.values()), 0.0)
    return phases


def format_report(result: dict[str, Any]) -> str:
    """A plain-text breakdown (ms per step and share of the mean step)."""
    c = result["config"]
    mean = statistics.fmean(result["s_per_step"])
    lines = [
        f"{c['method']} / {c['backend']} / {c['prompt']!r}: median "
        f"{result['s_per_step_median']:.3f} s/step over {result['steps']} steps after "
        f"{result['warmup']}, torch threads "
        f"{result['torch_threads']} (OpenMP wait policy {result['omp_wait_policy']}), "
        f"bfloat16 {'in hardware' if result['bf16_units'] else 'emulated (MLPs in float32)'}, "
        f"{result['parameters']} parameters",
    ]
    for title, key in (("step", "phases_s_per_step"), ("backward", "backward_s_per_step")):
        lines.append(f"  {title}:")
        for label, s in result[key].items():
            lines.append(f"    {label:<26} {1e3 * s:8.1f} ms  {100 * s / mean:5.1f}%")
    return "\n".join(lines)


def main(as_json: bool = False, emulate_bf16: bool = False, **kwargs) -> int:
    """Run ``bench_step`` and print the breakdown (or one JSON object with ``as_json``);
    ``emulate_bf16``: inside ``precision.emulating()`` (bf16 MLPs without bf16 units)."""
    emulation = precision.emulating() if emulate_bf16 else contextlib.nullcontext()
    with contextlib.redirect_stdout(sys.stderr), emulation:
        result = bench_step(**kwargs)
    print(json.dumps(result, indent=2) if as_json else format_report(result))
    return 0
