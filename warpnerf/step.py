"""One score-distillation step as a function: cameras in, losses out.

``sds_step`` renders the step's cameras through the method (DreamFusion: shaded RGB, VAE
encode; Latent-NeRF: the latent head), draws t from the step's range, takes the distillation
variant's gradient with classifier-free guidance (and Perp-Neg, ``Guide``), steps a trainable
variant (VSD's phi), and returns the detached-target loss (divided by the batch) with the
regularisers' weighted losses. Backward, the optimizer, the
learning-rate schedule and the sampler's update are the loop's (``warpnerf.loop``).

All randomness comes from the run's generator, in this order: the method's draws (shading and
light), the sampler's (nerfacto's jitter, during the render), t, the noise, then a trainable
variant's.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from warpnerf import sds
from warpnerf.cameras import Cameras


class Guide:
    """The prompt's text embeddings per view word and the score distillation they guide.

    Args:
        prior: the run's prior. prompt: the prompt (the view word is appended per camera).
        distillation: the variant (``warpnerf.distillation``: SDS, VSD, CSD, NFSD, ISM) with
            its guidance scale and w(t). perp_neg: view-negative Perp-Neg weight (0: none).
    """

    def __init__(self, prior, prompt: str, distillation, perp_neg: float = 0.0) -> None:
        self.prior, self.prompt = prior, prompt
        self.distillation, self.perp_neg = distillation, perp_neg
        self._embeddings: dict[str, torch.Tensor] = {}
        self.embedding("front")  # a prompt the prior cannot know fails here, before any work

    def embedding(self, word: str) -> torch.Tensor:
        """[1, L, D] text embedding of "<prompt>, <word> view" (cached per view word)."""
        if word not in self._embeddings:
            with torch.no_grad():
                text = f"{self.prompt}, {word} view"
                self._embeddings[word] = self.prior.encode_text([text]).float()
        return self._embeddings[word]

    def negatives(self, words: list[str]) -> sds.PerpNeg | None:
        """Perp-Neg's negatives: front views take the back view's prompt, back views the
        front's (``sds.OPPOSITE_VIEW``); None without Perp-Neg."""
        if not self.perp_neg:
            return None
        opposite = [sds.OPPOSITE_VIEW.get(w) for w in words]
        rows = [self.embedding(o or w) for o, w in zip(opposite, words, strict=True)]
        mask = torch.tensor([o is not None for o in opposite])
        return sds.PerpNeg(torch.cat(rows), mask, self.perp_neg)

    def gradient(self, latents, words: list[str], t, generator, cameras=None) -> sds.SDSResult:
        """The distillation gradient of ``latents`` [B, C, h, w] for cameras with view
        ``words`` (``cameras``: for the variants conditioned on them, VSD)."""
        text = torch.cat([self.embedding(w) for w in words])
        return self.distillation.gradient(
            latents,
            text,
            t,
            generator=generator,
            negative=self.negatives(words),
            cameras=cameras,
        )

    def update(self, latents, words: list[str], cameras, generator, step: int) -> float | None:
        """At run step ``step``, one step of a trainable variant on the detached ``latents``
        (VSD's phi, at the steps its options pick); its loss, or None when there is none."""
        if not self.distillation.updates_at(step):
            return None
        text = torch.cat([self.embedding(w) for w in words])
        return self.distillation.update(
            latents.detach(), text, cameras=cameras, generator=generator
        )


class StepResult(NamedTuple):
    """What a step computed: named losses (summed in order by the loop) and its log fields."""

    losses: dict[str, torch.Tensor]
    record: dict


def sds_step(
    method,
    representation,
    guide: Guide,
    cameras: Cameras,
    t_range: tuple[float, float],
    generator: torch.Generator,
    *,
    step: int,
    steps: int,
    regularisers=(),
) -> StepResult:
    """One step's losses (module docstring).

    Args:
        method: a ``Method``. representation: a ``Representation``. guide: the run's ``Guide``.
        cameras: the step's B cameras. t_range: (t_min, t_max) fractions of the prior's steps.
        generator: the run's generator. step, steps: the step's index and the run's length.
        regularisers: ``warpnerf.regularisers`` objects, evaluated on the step's render.

    Returns:
        StepResult: ``losses`` ``sds`` then each regulariser that applies; ``record`` with the
        gradient's norm, t, the shading, view words, mean opacity and sample count.
    """
    out = method.latents(representation, cameras, step, steps, generator)
    words = cameras.view_words()
    b, prior = len(cameras), guide.prior
    t = sds.sample_timesteps(
        b, t_range[0], t_range[1], prior.num_train_timesteps, generator, device=prior.device
    )
    result = guide.gradient(out.latents, words, t, generator, cameras)
    losses = {"sds": sds.sds_loss(out.latents, result.grad) / b}
    phi_loss = guide.update(out.latents, words, cameras, generator, step)
    for regulariser in regularisers:
        value = regulariser(out.render, step, steps)
        if value is not None:
            losses[regulariser.name] = value
    record = {
        "loss_sds": float(losses["sds"].detach()),
        "grad_norm": float(result.grad.norm() / math.sqrt(b)),
        "t": t.tolist(),
        "shading": out.shading,
        "view": words,
        "opacity": float(out.render.opacity.detach().mean()),
        "opacity_min": float(out.render.opacity.detach().min()),
        "samples": out.render.n_samples,
    }
    if phi_loss is not None:
        record["loss_phi"] = phi_loss
    return StepResult(losses, record)
