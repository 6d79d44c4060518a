"""``vsd``: Variational Score Distillation (ProlificDreamer, Wang et al. 2023)."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import torch

from warpnerf._checks import check_float, check_int, check_tensor
from warpnerf.distillation.base import (
    Distillation,
    add_noise,
    check_common_options,
    encode_negative,
    finished,
    guidance,
    prepare,
    unconditional,
)
from warpnerf.prior.finetune import (
    COPY_STRATEGIES,
    load_trainable_state,
    trainable_state,
    trainable_unet_copy,
)
from warpnerf.prior.interface import Prior
from warpnerf.prior.schedule import PREDICTION_TYPES, epsilon_from_prediction
from warpnerf.sds import PerpNeg, SDSResult, _check_sds_inputs, _generator_device

if TYPE_CHECKING:
    from warpnerf.cameras import Cameras

#: phi's camera features: the flattened 4x4 camera-to-world matrix (ProlificDreamer's choice).
CAMERA_DIM = 16


@dataclass(frozen=True)
class VSDOptions:
    """Options of ``vsd``."""

    kind: ClassVar[str] = "vsd"

    negative_prompt: str | None = None
    """A prompt replacing the prior's unconditional branch; None or "": the empty one."""
    copy: str = "full"
    """phi's copy of the U-Net: "full" (the embedded prior) or "lora" (Stable Diffusion)."""
    lora_rank: int = 4
    """The adapters' rank with ``copy="lora"``."""
    lr: float = 1e-4
    """phi's AdamW learning rate (ProlificDreamer's 1e-4)."""
    weight_decay: float = 0.0
    """phi's AdamW weight decay (0: decay would pull a full copy's pretrained weights to 0)."""
    camera_dropout: float = 0.1
    """Probability that an update row trains phi without its camera (zero features)."""
    seed: int = 0
    """Seeds phi's initial camera-MLP and adapter weights."""
    update_every: int = 1
    """phi takes its AdamW step at every this many run steps (1: each step, as ProlificDreamer;
    k: about 1/k of the update's cost, with phi fitted to fewer of the renders)."""

    def __post_init__(self) -> None:
        check_common_options(self)
        if self.copy not in COPY_STRATEGIES:
            raise ValueError(f"copy must be one of {COPY_STRATEGIES}, got {self.copy!r}")
        check_int("lora_rank", self.lora_rank, low=1)
        check_float("lr", self.lr, positive=True)
        check_float("weight_decay", self.weight_decay, low=0.0)
        check_float("camera_dropout", self.camera_dropout, low=0.0, high=1.0)
        check_int("seed", self.seed, low=0)
        check_int("update_every", self.update_every, low=1)


def camera_features(
    cameras: Cameras | torch.Tensor | None, batch: int, device: torch.device
) -> torch.Tensor:
    """[B, CAMERA_DIM] float32 features: a ``Cameras``' flattened camera-to-world matrices, a
    [B, CAMERA_DIM] tensor as it is, or zeros for ``None`` (no camera)."""
    if cameras is None:
        return torch.zeros(batch, CAMERA_DIM, device=device)
    if isinstance(cameras, torch.Tensor):
        check_tensor("cameras", cameras, shape=(batch, CAMERA_DIM), finite=True)
        return cameras.detach().to(device=device, dtype=torch.float32)
    if not hasattr(cameras, "camera_to_world") or len(cameras) != batch:
        raise TypeError(
            f"cameras must be {batch} Cameras, a [{batch}, {CAMERA_DIM}] tensor or None"
        )
    return cameras.camera_to_world().reshape(batch, -1).to(device=device, dtype=torch.float32)


def prediction_target(
    prediction_type: str, z: torch.Tensor, noise: torch.Tensor, abar_t: torch.Tensor
) -> torch.Tensor:
    """What a ``prediction_type`` network is trained to output for x_t = sqrt(a) z + sqrt(1-a) eps:
    eps, v = sqrt(a) eps - sqrt(1 - a) z, or z (``abar_t`` [B] float64)."""
    a = abar_t.view(-1, 1, 1, 1)
    if prediction_type == "epsilon":
        return noise
    if prediction_type == "v_prediction":
        return (a.sqrt() * noise.double() - (1.0 - a).sqrt() * z.double()).to(z.dtype)
    if prediction_type == "sample":
        return z
    raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")


class VariationalScoreDistillation(Distillation):
    """``vsd``: the scene as a distribution of renders q, matched to the prior by particle VSD.

    ProlificDreamer minimises KL(q_t(x | c, y) || p_t(x | y)) over the renders' distribution, not
    a single image: its Wasserstein gradient flow moves each render along the difference of the
    two scores. The prior's score is the guided eps; q's is that of phi, a diffusion model fitted
    to the renders as training runs (a camera-conditioned trainable copy of the prior's U-Net,
    ``warpnerf.prior.finetune``):

        grad = w(t) (eps_guided(x_t, t, y) - eps_phi(x_t, t, y, c))

    SDS is the special case eps_phi = eps (q a point mass), hence its over-saturation. ``update``
    takes phi's step: the standard diffusion loss ||phi(x_t, t, y, c) - target||^2 (target in
    the prior's prediction type) on the detached renders at t ~ U{0..T-1}, cameras dropped with
    ``camera_dropout``, in phi's own AdamW. phi starts as the prior, so the first gradient is
    w (eps_guided - eps_c). ProlificDreamer trains at t in [0.02, 0.98], then [0.02, 0.5] after
    5000 steps (the trainer's schedule). Perp-Neg guides eps_guided; phi's term is q's own
    score, which no negative changes. Cost: one prior call of 2B rows (+ Perp-Neg rows) and one
    phi call of B rows; ``update``: one phi forward and backward of B rows.

    Needs a prior with a diffusers U-Net (``prior.unet``, ``prior.prediction_type``), as
    ``load_prior`` gives; the oracle prior has none.
    """

    name = "vsd"
    options_type = VSDOptions
    trainable = True

    def __init__(self, prior: Prior, options: VSDOptions | None = None, **common) -> None:
        super().__init__(prior, options, **common)
        o = self.options
        unet = getattr(prior, "unet", None)
        self.prediction_type = getattr(prior, "prediction_type", None)
        if not isinstance(unet, torch.nn.Module) or self.prediction_type not in PREDICTION_TYPES:
            raise TypeError(
                "vsd needs a prior with a diffusers U-Net (prior.unet) and prior.prediction_type, "
                f"as load_prior() gives; got {type(prior).__name__}"
            )
        generator = torch.Generator().manual_seed(o.seed)
        self.phi = trainable_unet_copy(unet, CAMERA_DIM, o.copy, o.lora_rank, generator)
        self.optimizer = torch.optim.AdamW(self.parameters(), lr=o.lr, weight_decay=o.weight_decay)
        self.negative_embedding = encode_negative(prior, o.negative_prompt)

    def parameters(self) -> list[torch.nn.Parameter]:
        return [p for p in self.phi.parameters() if p.requires_grad]

    def updates_at(self, step: int) -> bool:
        return step % self.options.update_every == 0

    def phi_output(
        self,
        noisy: torch.Tensor,
        t: torch.Tensor,
        text_embeddings: torch.Tensor,
        features: torch.Tensor,
    ) -> torch.Tensor:
        """phi's raw output [B, C, h, w] (the prior's prediction type), grad mode as called."""
        dtype = self.phi.conv_in.weight.dtype
        out = self.phi(
            noisy.to(dtype),
            t,
            encoder_hidden_states=text_embeddings.detach().to(dtype),
            class_labels=features,
        ).sample
        return out.to(noisy.dtype)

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
        inputs = prepare(self, latents, text_embeddings, t, noise, generator, negative)
        abar_t = inputs.abar[t]
        noisy = add_noise(inputs.z, inputs.noise, abar_t)
        uncond = unconditional(self.prior, text_embeddings, self.negative_embedding)
        g = guidance(self.prior, noisy, t, text_embeddings, uncond, negative)
        eps_guided = g.uncond + self.guidance_scale * g.direction
        features = camera_features(cameras, noisy.shape[0], noisy.device)
        with torch.no_grad():
            out = self.phi_output(noisy, t, text_embeddings, features)
            eps_phi = epsilon_from_prediction(
                out, noisy, abar_t.view(-1, 1, 1, 1), self.prediction_type
            )
        grad = inputs.weights.view(-1, 1, 1, 1) * (eps_guided - eps_phi)
        return finished(grad, inputs, noisy, eps_guided)

    def diffusion_loss(
        self,
        latents: torch.Tensor,
        text_embeddings: torch.Tensor,
        t: torch.Tensor,
        noise: torch.Tensor,
        features: torch.Tensor,
    ) -> torch.Tensor:
        """phi's mean squared error to its target at x_t (a scalar, with grad into phi only).

        Args:
            latents: [B, C, h, w] (detached here). text_embeddings: [B, L, D]. t: [B] int64.
            noise: [B, C, h, w] eps. features: [B, CAMERA_DIM] (``camera_features``).
        """
        z = latents.detach()
        abar_t = self.prior.alphas_cumprod.double()[t]
        noisy = add_noise(z, noise, abar_t)
        target = prediction_target(self.prediction_type, z, noise, abar_t)
        with torch.enable_grad():
            out = self.phi_output(noisy, t, text_embeddings, features)
            return torch.nn.functional.mse_loss(out.float(), target.float())

    def update(
        self,
        latents: torch.Tensor,
        text_embeddings: torch.Tensor,
        t: torch.Tensor | None = None,
        *,
        cameras: Cameras | torch.Tensor | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> float:
        """One AdamW step of phi on the detached ``latents``; returns its loss before the step.

        Args:
            latents: [B, C, h, w]. text_embeddings: [B, L, D] conditional.
            t: [B] int64; ``None``: U{0..T-1} from ``generator``.
            cameras: as ``gradient``. noise: [B, C, h, w] eps (tests); ``None``: drawn.
            generator: draws t, then the noise, then the camera dropout.
        """
        prior, c = self.prior, self.prior.latent_channels
        check_tensor("latents", latents, shape=(None, c, None, None))
        b, source = latents.shape[0], _generator_device("generator", generator)
        if t is None:
            t = torch.randint(
                0, prior.num_train_timesteps, (b,), generator=generator, device=source
            )
            t = t.to(prior.device)
        _check_sds_inputs(prior, latents, text_embeddings, t)
        z = latents.detach()
        if noise is None:
            noise = torch.randn(z.shape, generator=generator, device=source, dtype=z.dtype)
            noise = noise.to(z.device)
        check_tensor("noise", noise, shape=tuple(z.shape), dtypes=(z.dtype,), finite=True)
        features = camera_features(cameras, b, z.device)
        keep = torch.rand(b, generator=generator, device=source) >= self.options.camera_dropout
        features = features * keep.to(features.device, features.dtype)[:, None]
        loss = self.diffusion_loss(z, text_embeddings, t, noise, features)
        if not bool(torch.isfinite(loss)):
            raise FloatingPointError("phi's diffusion loss is NaN or inf")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return float(loss.detach())

    def state_dict(self) -> dict:
        """{"phi": its trainable tensors by name, "optimizer": the AdamW state}: a snapshot (the
        optimizer's own state_dict shares its live moment tensors, which later steps change)."""
        optimizer = copy.deepcopy(self.optimizer.state_dict())
        return {"phi": trainable_state(self.phi), "optimizer": optimizer}

    def load_state_dict(self, state: dict) -> None:
        if not isinstance(state, dict) or set(state) != {"phi", "optimizer"}:
            got = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"vsd state must have keys ['optimizer', 'phi'], got {got}")
        load_trainable_state(self.phi, state["phi"])
        self.optimizer.load_state_dict(state["optimizer"])
