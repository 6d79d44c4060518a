"""Latent-NeRF's size hold: the geometry stops growing when the object is as big as the
prior draws it.

Over the white image's latent a Latent-NeRF object keeps growing (the ratchet that
``latent_blend.encoded_background`` describes). The prior knows the size at which to stop: its
own samples of the prompt have it.

- **Target** (``prior_area``, once per run, lazily at the first check): the mean
  ``image_areas`` of ``samples_per_view`` DDIM samples of "<prompt>, <view> view" for each view
  word, seeded by the run's seed (their own generator: the run's randomness is untouched), at
  ``guidance`` 1: the conditional alone, whose objects have the ground truth's size (guidance
  draws them bigger).
- **The render's area** (``render_area``, every ``every`` steps until the hold, no gradient):
  the latent render over the white latent at ``check_cameras`` (8 fixed cameras from the
  training box), decoded by the VAE, so measured as the prior's samples are.
- **The hold** (``SizeHold.update``): at the first check from step ``warmup`` on where the
  render's area has grown to ``ratio`` of the target from below it, the representation's
  density parameters stop training; the colours train on to the end. "From below": the
  starting blob is bigger than a small object, and a hold there would keep the blob. "From step
  ``warmup``": the young blob of a small object passes the prior's area before it has a shape.
  A run that never grows to that size is the unheld run, step for step.

The hold's state (target, step of the hold, last ratio) is in the run's checkpoint; the values
of the defaults and why: docs/results.md. The target depends only on the prior, the prompt, the
seed and the options, so the cached prior keeps it (``Prior.memo``): a second run of a prompt
and seed does not sample it again.
"""

from __future__ import annotations

import functools
import hashlib
import sys
from dataclasses import dataclass
from pathlib import Path

import torch

from warpnerf import _checks
from warpnerf.cameras import Cameras, sample_training_cameras
from warpnerf.catalogue import VIEW_WORDS, prompt_with_view
from warpnerf.prior.classifier import image_areas  # the prior gate's area, per image

#: Seed of the 8 check cameras' draw from the training box (fixed: every run checks the same).
CHECK_SEED = 12345
CHECK_CAMERAS = 8


@dataclass(frozen=True)
class SizeHoldConfig:
    """When Latent-NeRF's size hold checks, and against what (module docstring)."""

    every: int = 25
    """Steps between checks until the hold (each renders and decodes 8 small images)."""
    samples_per_view: int = 8
    """DDIM samples of the prompt per view word for the target (32 in all, once per run)."""
    ddim_steps: int = 30
    """DDIM steps of those samples."""
    guidance: float | None = 1.0
    """Classifier-free guidance of those samples (1: the conditional alone, the ground truth's
    size; guidance inflates what the prior draws); None: the prior's recommended scale."""
    ratio: float = 0.96
    """Hold when the render's area reaches this fraction of the prior's."""
    warmup: int = 200
    """No hold before this step (the checks still run, and still arm it)."""

    def __post_init__(self) -> None:
        _checks.check_int("every", self.every, low=1)
        _checks.check_int("samples_per_view", self.samples_per_view, low=1, high=256)
        _checks.check_int("ddim_steps", self.ddim_steps, low=1, high=1000)
        _checks.check_float("ratio", self.ratio, positive=True, high=10.0)
        if self.guidance is not None:
            _checks.check_float("guidance", self.guidance, low=0.0, high=100.0)
        _checks.check_int("warmup", self.warmup, low=0)


def check_cameras() -> Cameras:
    """The 8 check cameras: a fixed draw (``CHECK_SEED``) from the benchmark's training box."""
    return sample_training_cameras(CHECK_CAMERAS, torch.Generator().manual_seed(CHECK_SEED))


def prior_area(
    prior,
    prompt: str,
    samples_per_view: int,
    ddim_steps: int,
    seed: int,
    guidance: float | None = None,
) -> float:
    """Mean ``image_areas`` of ``samples_per_view`` DDIM samples of ``"<prompt>, <view> view"``
    for each view word (at ``guidance``, None: the prior's recommended; ``seed`` seeds their
    noise)."""
    from warpnerf.prior.sample import sample_prompts

    def compute() -> float:
        texts = [prompt_with_view(prompt, v) for v in VIEW_WORDS for _ in range(samples_per_view)]
        samples = sample_prompts(prior, texts, seed=seed, guidance=guidance, steps=ddim_steps)
        return float(image_areas(samples).mean())

    memo = getattr(prior, "memo", None)
    if memo is None:
        return compute()
    key = {
        "what": "size_hold.prior_area", "prompt": prompt, "samples_per_view": samples_per_view,
        "ddim_steps": ddim_steps, "seed": seed, "guidance": guidance, "code": _code_digest(),
    }  # fmt: skip
    return memo(key, compute)


@functools.cache
def _code_digest() -> str:
    """sha256 of the sources the prior's area is computed by (a change makes a new memo)."""
    from warpnerf.prior import classifier, sample, schedule

    digest = hashlib.sha256()
    for module in (sys.modules[__name__], classifier, sample, schedule):
        digest.update(Path(module.__file__).read_bytes())
    return digest.hexdigest()[:16]


def render_area(method, representation) -> float:
    """Mean ``image_areas`` of the method's render of ``representation`` at ``check_cameras``,
    decoded by the VAE (``LatentNeRF.render_area``; no gradient)."""
    return method.render_area(representation, check_cameras())


class SizeHold:
    """The hold of one run (module docstring): ``held_at`` is the step after which the density
    is frozen (None before)."""

    def __init__(self, config: SizeHoldConfig) -> None:
        self.config = config
        self.target: float | None = None  #: the prior's area, once measured
        self.held_at: int | None = None
        self.armed = False  #: a check has seen the render below the target
        self.ratio: float | None = None  #: the last check's render area / target

    def update(self, area: float, step: int) -> float:
        """One check after ``step`` steps: hold if ``area`` has grown to ``config.ratio`` times
        the target since a check that found it below, and ``step`` is at least ``config.warmup``;
        returns the ratio area / target."""
        if self.target is None:
            raise RuntimeError("SizeHold.update needs its target (prior_area) first")
        self.ratio = area / max(self.target, 1e-6)
        if self.ratio < self.config.ratio:
            self.armed = True
        elif self.armed and self.held_at is None and step >= self.config.warmup:
            self.held_at = step
        return self.ratio

    def state_dict(self) -> dict:
        return {
            "target": self.target,
            "held_at": self.held_at,
            "armed": self.armed,
            "ratio": self.ratio,
        }

    def load_state_dict(self, state: dict) -> None:
        self.target = state["target"]
        self.held_at = state["held_at"]
        self.armed = state["armed"]
        self.ratio = state["ratio"]


class SizeHoldHook:
    """The hold in a run: every ``every`` steps until it holds, a check (the prior's target the
    first time), and once held the representation's density parameters stop training.

    Args:
        method: the run's Latent-NeRF method (its prior, config and white background).
        representation: a representation with ``density_parameters``.
        prompt: the run's prompt. seed: the run's seed (the target samples' noise).
    """

    name = "size_hold"

    def __init__(self, method, representation, prompt: str, seed: int) -> None:
        self.method, self.representation = method, representation
        self.prompt, self.seed = prompt, seed
        self.config: SizeHoldConfig = method.config.hold
        self.hold = SizeHold(self.config)

    def after_step(self, step: int, record: dict) -> bool:
        """Check after ``step`` steps when one is due; the ratio goes into ``record`` (and the
        line is logged: the ratio's curve and the hold's step)."""
        if self.hold.held_at is not None or step % self.config.every:
            return False
        record["size_ratio"] = self.check(step)
        return True

    def check(self, step: int) -> float:
        if self.hold.target is None:
            self.sample_target()
        ratio = self.hold.update(render_area(self.method, self.representation), step)
        self._freeze_if_held()
        return ratio

    def sample_target(self) -> None:
        """The prior's area (seconds; at the first check, or earlier by whoever wants it)."""
        cfg = self.config
        self.hold.target = prior_area(
            self.method.prior,
            self.prompt,
            cfg.samples_per_view,
            cfg.ddim_steps,
            self.seed,
            cfg.guidance,
        )

    def _freeze_if_held(self) -> None:
        if self.hold.held_at is not None:
            for p in self.representation.density_parameters():
                p.requires_grad_(False)

    def state_dict(self) -> dict:
        return self.hold.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.hold.load_state_dict(state)
        self._freeze_if_held()
