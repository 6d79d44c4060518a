"""Latent-NeRF's size hold: the geometry stops growing when the object is as big as the
prior draws it.

Over the white image's latent a Latent-NeRF object keeps growing (the ratchet of
``methods.encoded_background``): the torus ends a third too thick at the benchmark's cameras,
the cylinder and the cube past their peaks. The encoded background stops the growth but
costs the cone (0.733 against 0.849 over white, three seeds), and switching to it part-way
makes the sphere collapse (0.958 -> 0.750). The prior knows the size at which to stop: its own
samples of the prompt have it.

- **Target** (``prior_area``, once per run, lazily at the first check): the mean
  ``image_areas`` of ``samples_per_view`` (8) DDIM samples of "<prompt>, <view> view" for each
  view word, seeded by the run's seed (their own generator: the run's randomness is untouched),
  at ``guidance`` 1: the conditional alone, whose objects have the ground truth's size.
  Classifier-free guidance draws them bigger (the cube 1.26x the ground truth's area at the
  prior's 7.5, the cone 1.14x, the castle 1.29x), and against that target the cube never held
  and grew past its peak.
- **The render's area** (``render_area``, every ``every`` steps until the hold, no gradient):
  the latent render over the white latent at ``check_cameras`` (8 fixed cameras from the
  training box), decoded by the VAE, so measured as the prior's samples are.
- **The hold** (``SizeHold.update``): at the first check from step ``warmup`` (200) on where
  the render's area has grown to ``ratio`` (0.96) of the target from below it, the field's
  density parameters stop training (``TensoRFField.density_parameters``); the appearance, hence
  the colours, train on to the end. "From below": the starting blob is bigger than a small
  object (the blue jay's is 1.14x the prior's bird at step 25), and a hold there would keep the
  blob (IoU 0.559). "From step 200": the young blob of a small object passes the prior's area
  before it has a shape (the frog's at step 100). A run that never grows to that size is the
  unheld run, step for step.

The hold's state (target, step of the hold, last ratio) is in the trainer's checkpoint.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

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
    """Classifier-free guidance of those samples; None: the prior's recommended scale (7.5 for
    the embedded prior; session 9's and 10's target). Guidance inflates what the prior draws:
    the cube's samples have 1.26x the ground truth's area at 7.5, 1.22x at 5, 1.11x at 2 and
    1.01x at 1 (the conditional alone), the cone's 1.14x at 7.5 (docs/results.md, section 12)."""
    ratio: float = 0.96
    """Hold when the render's area reaches this fraction of the prior's. Against the unguided
    target, 0.95-0.98 held every primitive near its IoU's peak in 1200-step runs over three
    seeds, 0.93 held the cone before its tip and 1.0 the cylinder after its peak (docs/results.md,
    section 12). Against session 10's guided target it was 0.9."""
    warmup: int = 200
    """No hold before this step (the checks still run, and still arm it). The young blob's
    area passes the prior's before it has a shape: without it the frog held at step 100
    (0.720, 0.769 at 200), and at 0.9 the sphere at 100 (0.862, 0.940 at 200)."""

    def __post_init__(self) -> None:
        _checks.check_int("every", self.every, low=1)
        _checks.check_int("samples_per_view", self.samples_per_view, low=1, high=256)
        _checks.check_int("ddim_steps", self.ddim_steps, low=1, high=1000)
        _checks.check_float("ratio", self.ratio, positive=True, high=10.0)
        if self.guidance is not None:
            _checks.check_float("guidance", self.guidance, low=0.0, high=100.0)
        _checks.check_int("warmup", self.warmup, low=0)

    def to_dict(self) -> dict:
        return asdict(self)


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

    texts = [prompt_with_view(prompt, v) for v in VIEW_WORDS for _ in range(samples_per_view)]
    samples = sample_prompts(prior, texts, seed=seed, guidance=guidance, steps=ddim_steps)
    return float(image_areas(samples).mean())


def render_area(trainer) -> float:
    """Mean ``image_areas`` of a Latent-NeRF trainer's render over its white latent at the
    check cameras, decoded by the VAE (no gradient)."""
    from warpnerf import methods

    cfg = trainer.config
    with torch.no_grad():
        latents, _ = methods.latent_nerf_latents(
            trainer.field,
            trainer.grid,
            check_cameras(),
            trainer.prior,
            background=trainer.background,
            render=cfg.render,
            opacity_gain=cfg.latent_opacity_gain,
        )
        return float(image_areas(trainer.prior.decode_latents(latents)).mean())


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
