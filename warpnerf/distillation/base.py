"""The ``Distillation`` protocol and the pieces its variants share.

A variant is bound to one prior at construction (its negative prompt is encoded there, and VSD
copies the prior's U-Net), takes a frozen options dataclass, and returns ``sds.SDSResult`` from
``gradient``. The shared pieces reproduce ``sds.sds_gradient``'s conventions exactly: the noise
is drawn as it draws it (so one seed gives every variant the same eps), ``x_t`` and ``w(t)`` use
float64 arithmetic on the public float32 schedule with one rounding to the latents' dtype, every
prior pass runs under ``torch.no_grad``, and a non-finite prediction raises FloatingPointError.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import asdict
from typing import TYPE_CHECKING, ClassVar, NamedTuple

import torch

from warpnerf._checks import check_float, check_int, check_tensor
from warpnerf.prior.interface import Prior
from warpnerf.sds import WEIGHTINGS, PerpNeg, SDSResult, _check_sds_inputs, _generator_device

if TYPE_CHECKING:
    from warpnerf.cameras import Cameras


class Distillation(ABC):
    """One score-distillation variant, bound to ``prior`` (the package docstring has the math).

    Subclasses set ``name`` (the ``--distillation`` name), ``options_type`` (a frozen dataclass
    whose every field has a default) and implement ``gradient``; trainable ones (``trainable``)
    also implement ``parameters``, ``update``, ``state_dict`` and ``load_state_dict``.

    Args:
        prior: the prior every call uses.
        options: an ``options_type`` instance; ``None``: its defaults.
        guidance_scale: CFG scale s >= 0 (a run passes its method's ``guidance``).
        weighting: w(t), a name of ``sds.WEIGHTINGS`` (a run passes its schedule's).
    """

    name: ClassVar[str] = ""
    options_type: ClassVar[type] = type(None)
    #: Whether ``update`` trains something (VSD's phi) that the trainer must step and checkpoint.
    trainable: ClassVar[bool] = False
    #: The t fractions (t_min, t_max) its paper trains with; ``None``: the trainer's own.
    t_range: ClassVar[tuple[float, float] | None] = None

    def __init__(
        self, prior: Prior, options=None, *, guidance_scale: float = 7.5, weighting: str = "sds"
    ) -> None:
        if not isinstance(prior, Prior):
            raise TypeError(f"prior must be a warpnerf Prior, got {type(prior).__name__}")
        options = self.options_type() if options is None else options
        if not isinstance(options, self.options_type):
            raise TypeError(
                f"options must be a {self.options_type.__name__}, got {type(options).__name__}"
            )
        self.prior, self.options = prior, options
        self.guidance_scale = check_float("guidance_scale", guidance_scale, low=0.0)
        if weighting not in WEIGHTINGS:
            raise ValueError(f"weighting must be one of {tuple(WEIGHTINGS)}, got {weighting!r}")
        self.weighting_name, self.weighting = weighting, WEIGHTINGS[weighting]

    @abstractmethod
    def gradient(
        self,
        latents: torch.Tensor,
        text_embeddings: torch.Tensor,
        t: torch.Tensor,
        *,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        negative: PerpNeg | None = None,
        cameras: Cameras | torch.Tensor | None = None,
    ) -> SDSResult:
        """The variant's detached gradient of ``latents`` (no grad reaches the prior).

        Args:
            latents: [B, C, h, w] float on ``prior.device`` (C = ``prior.latent_channels``).
            text_embeddings: [B, L, D] conditional embeddings (``prior.encode_text``).
            t: [B] int64 timesteps in [0, T - 1] (``sds.sample_timesteps``).
            noise: [B, C, h, w] eps to use (tests); ``None``: drawn from ``generator``.
            generator: the run's generator, the only source of randomness (not with ``noise``).
            negative: Perp-Neg view negatives (``sds.PerpNeg``); ``None``: plain guidance.
            cameras: the views, a ``warpnerf.cameras.Cameras`` or [B, 16] camera features; only
                VSD reads them (its phi is camera-conditioned), the others ignore them.

        Returns:
            ``SDSResult``: ``grad`` [B, C, h, w] the variant's gradient; ``noise`` the drawn eps;
            ``noisy`` the x_t the prior saw; ``eps_guided`` its guided prediction there;
            ``weights`` [B] w(t). Only for ``sds`` is ``grad = weights (eps_guided - noise)``.

        Raises:
            TypeError / ValueError: bad arguments (named). FloatingPointError: a non-finite
                prediction.
        """

    def parameters(self) -> list[torch.nn.Parameter]:
        """The trainable parameters (none unless ``trainable``)."""
        return []

    def updates_at(self, step: int) -> bool:
        """Whether the trainer calls ``update`` at run step ``step`` (trainable variants: every
        step unless their options say otherwise)."""
        return self.trainable

    def update(
        self,
        latents: torch.Tensor,
        text_embeddings: torch.Tensor,
        t: torch.Tensor | None = None,
        *,
        cameras=None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> float | None:
        """One training step of the variant's own model on the detached ``latents``.

        Returns its loss, or ``None`` for variants that train nothing (this default).
        """
        return None

    def state_dict(self) -> dict:
        """What a checkpoint must carry to resume the variant exactly ({} if stateless)."""
        return {}

    def load_state_dict(self, state: dict) -> None:
        """Restore ``state_dict``'s result. Raises ValueError for a stateless variant's non-empty
        state (a checkpoint of another variant)."""
        if state:
            raise ValueError(f"{self.name} has no state, got keys {sorted(state)}")

    def to_config(self) -> dict:
        """``{"name": ..., "guidance_scale", "weighting", <options>}``, JSON-able
        (``distillation_from_config`` inverts it)."""
        common = {"guidance_scale": self.guidance_scale, "weighting": self.weighting_name}
        return {"name": self.name, **common, **asdict(self.options)}


# ------------------------------------------------------------------------- options checks


def check_common_options(options) -> None:
    """Validate the field every variant has: negative_prompt."""
    negative = options.negative_prompt
    if negative is not None and not isinstance(negative, str):
        raise TypeError(f"negative_prompt must be a string or None, got {type(negative).__name__}")


def scaled_steps(name: str, value: int, num_train_timesteps: int) -> int:
    """``value`` steps of a 1000-step schedule as steps of the prior's T (at least 1)."""
    check_int(name, value, low=1, high=1000)
    return max(1, round(value * num_train_timesteps / 1000))


# ------------------------------------------------------------------------ shared pieces


def encode_negative(prior: Prior, prompt: str | None) -> torch.Tensor | None:
    """[1, L, D] embedding of a negative prompt; ``None`` for None or "" (the unconditional)."""
    if prompt is None or not prompt.strip():
        return None
    with torch.no_grad():
        return prior.encode_text([prompt]).detach()


def unconditional(
    prior: Prior, like: torch.Tensor, replacement: torch.Tensor | None = None
) -> torch.Tensor:
    """[B, L, D] the unconditional branch's embedding (or ``replacement``), ``like``'s dtype."""
    rows = prior.encode_unconditional() if replacement is None else replacement
    return rows.to(device=like.device, dtype=like.dtype).expand(like.shape[0], -1, -1)


class Inputs(NamedTuple):
    """Checked inputs: z [B, C, h, w] detached latents, eps [B, C, h, w], w [B] w(t), abar [T]
    float64."""

    z: torch.Tensor
    noise: torch.Tensor
    weights: torch.Tensor
    abar: torch.Tensor


def prepare(d: Distillation, latents, text_embeddings, t, noise, generator, negative) -> Inputs:
    """Check a ``gradient`` call's arguments, draw the noise, evaluate w(t) (as sds_gradient)."""
    prior = d.prior
    b = _check_sds_inputs(prior, latents, text_embeddings, t)
    if negative is not None and not isinstance(negative, PerpNeg):
        raise TypeError(f"negative must be a PerpNeg or None, got {type(negative).__name__}")
    z = latents.detach()
    if noise is None:
        source = _generator_device("generator", generator)
        noise = torch.randn(z.shape, generator=generator, device=source, dtype=z.dtype).to(z.device)
    elif generator is not None:
        raise ValueError("pass noise or generator, not both (generator only draws the noise)")
    else:
        check_tensor("noise", noise, shape=tuple(z.shape), dtypes=(z.dtype,), finite=True)
        if noise.device != z.device:
            raise ValueError(f"noise must be on the latents' device {z.device}, got {noise.device}")
        noise = noise.detach()
    abar = prior.alphas_cumprod.double()
    weights = d.weighting(abar, t)
    check_tensor("weighting(alphas_cumprod, t)", weights, shape=(b,), finite=True)
    return Inputs(z, noise, weights.to(z.dtype), abar)


def add_noise(z: torch.Tensor, noise: torch.Tensor, abar_t: torch.Tensor) -> torch.Tensor:
    """x_t = sqrt(abar_t) z + sqrt(1 - abar_t) eps with abar_t [B] float64 (sds_gradient's)."""
    a = abar_t.view(-1, 1, 1, 1)
    return a.sqrt().to(z.dtype) * z + (1.0 - a).sqrt().to(z.dtype) * noise


def predict(
    prior: Prior, parts: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]
) -> list[torch.Tensor]:
    """eps for each (x [n, C, h, w], t [n], embeddings [n, L, D]) part in ONE batched call.

    Empty parts (n = 0) get empty results. Raises FloatingPointError on NaN or inf.
    """
    sizes = [x.shape[0] for x, _, _ in parts]
    x, t, emb = (torch.cat([p[i] for p in parts]) for i in range(3))
    with torch.no_grad():
        eps = prior.predict_noise(x, t, emb).to(parts[0][0].dtype)
    if not bool(torch.isfinite(eps).all()):
        raise FloatingPointError("the prior's noise prediction has NaN or inf")
    return list(eps.split(sizes))


class Guidance(NamedTuple):
    """The guidance branches at x_t: ``uncond`` and ``cond`` eps [B, C, h, w], ``direction`` the
    guidance direction eps_c - eps_u (with Perp-Neg: minus w times the negative's perpendicular
    part), ``extra`` the eps of the extra rows (``guidance``'s ``extra``)."""

    uncond: torch.Tensor
    cond: torch.Tensor
    direction: torch.Tensor
    extra: torch.Tensor


def guidance(
    prior: Prior,
    noisy: torch.Tensor,
    t: torch.Tensor,
    text: torch.Tensor,
    uncond: torch.Tensor,
    negative: PerpNeg | None,
    extra: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> Guidance:
    """The unconditional, conditional, Perp-Neg and ``extra`` passes in one batched call.

    Args:
        noisy: [B, C, h, w] x_t. t: [B]. text: [B, L, D] conditional. uncond: [B, L, D].
        negative: Perp-Neg negatives (rows where ``mask``), as ``sds.perp_neg_noise``.
        extra: (rows [n] int64, embeddings [n, L, D]): more predictions at those rows of x_t.
    """
    b = noisy.shape[0]
    parts = [(noisy, t, uncond), (noisy, t, text)]
    rows = torch.zeros(0, dtype=torch.long, device=noisy.device)
    weight = 0.0
    if negative is not None:
        check_tensor("negative.embeddings", negative.embeddings, shape=tuple(text.shape))
        check_tensor("negative.mask", negative.mask, shape=(b,), dtypes=(torch.bool,))
        weight = check_float("negative.weight", negative.weight, low=0.0)
        rows = negative.mask.to(noisy.device).nonzero().flatten()
        neg = negative.embeddings.to(device=text.device, dtype=text.dtype)
        parts.append((noisy[rows], t[rows], neg[rows]))
    extra_rows, extra_emb = extra if extra is not None else (rows[:0], text[:0])
    parts.append((noisy[extra_rows], t[extra_rows], extra_emb.to(text.dtype)))
    eps_u, eps_c, *rest = predict(prior, parts)
    eps_n = rest[0] if negative is not None else None
    direction = eps_c - eps_u
    if len(rows) and weight:
        direction[rows] = perp_neg_direction(direction[rows], eps_n - eps_u[rows], weight)
    return Guidance(eps_u, eps_c, direction, rest[-1])


def perp_neg_direction(d_c: torch.Tensor, d_n: torch.Tensor, weight: float) -> torch.Tensor:
    """``d_c - weight (d_n - (<d_n, d_c> / |d_c|^2) d_c)`` per row (Perp-Neg, sds docstring)."""
    dims = tuple(range(1, d_c.dim()))
    tiny = torch.finfo(d_c.dtype).tiny
    along = (d_n * d_c).sum(dims, keepdim=True) / (d_c * d_c).sum(dims, keepdim=True).clamp(
        min=tiny
    )
    return d_c - weight * (d_n - along * d_c)


def finished(
    grad: torch.Tensor, inputs: Inputs, noisy: torch.Tensor, eps_guided: torch.Tensor
) -> SDSResult:
    """The result, after checking the gradient is finite."""
    if not bool(torch.isfinite(grad).all()):
        raise FloatingPointError("the distillation gradient has NaN or inf")
    return SDSResult(grad, inputs.noise, noisy, eps_guided, inputs.weights)
