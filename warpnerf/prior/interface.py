"""The prior interface of score distillation, and its loader for diffusers SD-layout folders.

A prior gives score distillation: ``encode_text(prompts) -> [B, L, D]`` (cached per prompt) and
``encode_unconditional() -> [1, L, D]`` (the empty prompt, the guidance branch);
``encode_image(rgb [B, H, W, 3] in [0, 1]) -> [B, C, h, w]`` (differentiable: VAE posterior mean
times the scaling factor) and ``decode_latents`` (its inverse); ``predict_noise(x_t, t [B] int,
text_embeddings) -> eps`` (always epsilon: v becomes ``sqrt(abar) v + sqrt(1 - abar) x_t``; run
under ``torch.no_grad`` because score distillation omits the U-Net Jacobian);
``alphas_cumprod [T]`` (float32, T = 1000 here: the table of ``scheduler``, the prior's diffusers
DDIM scheduler, which sampling copies), ``latent_channels``, ``latent_scale`` (image side
/ latent side), ``image_size`` (the side it was trained at) and ``guidance_scale`` (recommended
CFG scale for sampling: ``guidance_scale`` of ``warpnerf_prior.json`` for the embedded prior, 7.5
for a Stable Diffusion folder).

``load_prior(path=None)`` loads a folder in the diffusers Stable Diffusion layout (see the prior
contract); ``None`` is the embedded prior at ``warpnerf/prior/embedded/``. Its UNet runs on the
device's fast path (``warpnerf.prior.fast``: a frozen TorchScript trace on the CPU, whose
outputs equal eager's), served from an on-disk cache on the CPU (``warpnerf.prior.cached``:
no diffusers import on a warm cache); ``fast=False`` calls the module eagerly, the exact float32
path.

A closed-vocabulary tokenizer (its unknown token is not also its bos/eos/pad token, as in the
embedded prior's word-level one) makes ``encode_text`` reject the empty prompt (use
``encode_unconditional``) and prompts with unknown words; SD's byte-level BPE tokenizer accepts
every prompt.

``predict_noise_cfg(x_t, t, cond, scale)`` is classifier-free guidance in one batched call.
Conversions use the public float32 ``alphas_cumprod`` values (in float64 arithmetic), so noising
with ``prior.alphas_cumprod`` and predicting are consistent to rounding. Parameters are frozen,
modules in eval mode; inputs must be on the prior's device; outputs have the input's dtype.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from warpnerf._checks import check_tensor, cut
from warpnerf.prior.fast import make_runner, resolve_mode
from warpnerf.prior.schedule import PREDICTION_TYPES, ddim_scheduler, epsilon_from_prediction

if TYPE_CHECKING:
    from diffusers import DPMSolverMultistepScheduler

#: Where the embedded prior lives (package data), once trained.
EMBEDDED_DIR = Path(__file__).resolve().with_name("embedded")
#: The recommended classifier-free-guidance scale for Stable Diffusion folders (sampling).
SD_GUIDANCE_SCALE = 7.5
FLOAT_DTYPES = (torch.float16, torch.bfloat16, torch.float32, torch.float64)
_WEIGHTS = {
    "vae": ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin"),
    "unet": ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin"),
    "text_encoder": ("model.safetensors", "pytorch_model.bin"),
}


class Prior:
    """Base of every prior: argument checks and guided noise prediction (module docstring).

    Subclasses set ``scheduler`` (``schedule.ddim_scheduler``), ``alphas_cumprod`` (its table on
    the prior's device), ``latent_channels``, ``latent_scale``, ``image_size``,
    ``guidance_scale``, ``device``, ``dtype`` and implement the five methods that raise here.
    """

    scheduler: DPMSolverMultistepScheduler
    alphas_cumprod: torch.Tensor
    latent_channels: int
    latent_scale: int
    image_size: int
    guidance_scale: float
    device: torch.device
    dtype: torch.dtype

    @property
    def latent_size(self) -> int:
        """Latent side at the prior's own image size."""
        return self.image_size // self.latent_scale

    @property
    def num_train_timesteps(self) -> int:
        return int(self.alphas_cumprod.numel())

    def encode_text(self, prompts: Sequence[str]) -> torch.Tensor:
        raise NotImplementedError

    def memo(self, key: dict, compute: Callable[[], float]) -> float:
        """``compute()``, a number that depends only on this prior and ``key`` (JSON-able, with
        whatever versions the number depends on); the cached prior keeps it on disk."""
        return float(compute())

    def encode_unconditional(self) -> torch.Tensor:
        raise NotImplementedError

    def encode_image(self, rgb: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def decode_latents(self, latents: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def predict_noise(
        self, noisy_latents: torch.Tensor, t: torch.Tensor, text_embeddings: torch.Tensor
    ) -> torch.Tensor:
        raise NotImplementedError

    def predict_noise_cfg(
        self, noisy_latents: torch.Tensor, t: torch.Tensor, text_embeddings: torch.Tensor, scale
    ) -> torch.Tensor:
        """Classifier-free guidance ``eps_u + scale (eps_c - eps_u)`` in ONE batched call.

        Args:
            noisy_latents: [B, C, h, w]. t: [B] int. text_embeddings: [B, L, D] (conditional).
            scale: guidance scale >= 0 (1 is the plain conditional prediction).

        Returns:
            [B, C, h, w] guided epsilon (no grad).
        """
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale >= 0:
            raise ValueError(f"guidance scale must be a number >= 0, got {scale!r}")
        b = noisy_latents.shape[0]
        uncond = self.encode_unconditional().to(text_embeddings.dtype).expand(b, -1, -1)
        t = t.expand(b) if isinstance(t, torch.Tensor) and t.dim() == 0 else t
        eps = self.predict_noise(
            torch.cat([noisy_latents] * 2), torch.cat([t] * 2), torch.cat([uncond, text_embeddings])
        )
        eps_u, eps_c = eps.chunk(2)
        return eps_u + scale * (eps_c - eps_u)

    def _check_rgb(self, rgb: torch.Tensor) -> torch.Tensor:
        check_tensor("rgb", rgb, shape=(None, None, None, 3), dtypes=FLOAT_DTYPES, finite=True)
        self._check_device("rgb", rgb)
        b, h, w, _ = rgb.shape
        if b == 0 or h == 0 or w == 0 or h % self.latent_scale or w % self.latent_scale:
            raise ValueError(
                f"rgb must have shape [B>=1, H, W, 3] with H and W positive multiples of "
                f"latent_scale={self.latent_scale}, got {list(rgb.shape)}"
            )
        return rgb

    def _check_latents(self, name: str, latents: torch.Tensor) -> torch.Tensor:
        shape = (None, self.latent_channels, None, None)
        check_tensor(name, latents, shape=shape, dtypes=FLOAT_DTYPES, finite=True)
        self._check_device(name, latents)
        if latents.shape[0] == 0:
            raise ValueError(f"{name} must hold at least one latent, got {list(latents.shape)}")
        return latents

    def _check_timesteps(self, t: torch.Tensor, batch: int) -> torch.Tensor:
        if not isinstance(t, torch.Tensor) or t.dtype.is_floating_point or t.dtype == torch.bool:
            raise TypeError(f"t must be an integer tensor of shape [{batch}], got {t!r}")
        self._check_device("t", t)
        check_tensor("t", t.expand(batch) if t.dim() == 0 else t, shape=(batch,))
        high = self.num_train_timesteps - 1
        if bool(((t < 0) | (t > high)).any()):
            raise ValueError(f"t must be in [0, {high}], got {t.tolist()}")
        return t.expand(batch).long()

    # The VAE's affine maps, shared by every prior that runs a diffusers VAE (its own module or
    # a trace of it): [B, H, W, 3] in [0, 1] <-> its input in [-1, 1], scaled <-> raw latents.
    def _vae_input(self, rgb: torch.Tensor) -> torch.Tensor:
        return rgb.to(self.dtype).permute(0, 3, 1, 2) * 2.0 - 1.0

    def _scaled(self, mean: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return ((mean - self.shift_factor) * self.scaling_factor).to(like.dtype)

    def _unscaled(self, latents: torch.Tensor) -> torch.Tensor:
        return latents.to(self.dtype) / self.scaling_factor + self.shift_factor

    @staticmethod
    def _vae_output(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        return ((x + 1.0) / 2.0).clamp(0.0, 1.0).permute(0, 2, 3, 1).to(like.dtype)

    def _check_noise_inputs(self, noisy_latents, t, text_embeddings) -> tuple:
        """``predict_noise``'s arguments checked (a prior with ``embedding_dim``): (latents, t as
        [B] int64)."""
        x = self._check_latents("noisy_latents", noisy_latents)
        b = x.shape[0]
        t = self._check_timesteps(t, b)
        check_tensor("text_embeddings", text_embeddings, shape=(b, None, self.embedding_dim))
        self._check_device("text_embeddings", text_embeddings)
        return x, t

    def _check_device(self, name: str, value: torch.Tensor) -> None:
        if value.device != self.device:
            raise ValueError(
                f"{name} must be on the prior's device {self.device}, got {value.device}"
            )


def check_prompts(prompts) -> list[str]:
    """A non-empty list (or tuple) of strings, else TypeError."""
    ok = isinstance(prompts, (list, tuple)) and prompts and all(isinstance(p, str) for p in prompts)
    if not ok:
        raise TypeError(f"prompts must be a non-empty list of strings, got {prompts!r}")
    return list(prompts)


def load_prior(
    path: str | Path | None = None,
    device: torch.device | str = "cpu",
    dtype: torch.dtype = torch.float32,
    fast: bool | str = True,
) -> Prior:
    """Load a prior folder (diffusers Stable Diffusion layout); ``None`` is the embedded prior.

    Args:
        path: the folder, or ``None`` for ``warpnerf/prior/embedded/``.
        device: where the modules run.
        dtype: their dtype (float32; float16 / bfloat16 for speed; float64 for exact checks).
        fast: how ``predict_noise`` calls the UNet (``warpnerf.prior.fast``): True: the
            device's fast path (a frozen TorchScript trace on the CPU, float16 CUDA graphs on
            CUDA); False: the module eagerly, the exact float32 path; or a mode by name.

    Raises:
        FileNotFoundError: the embedded prior is not there yet (says how to train it), or the
            folder / one of its required files is missing (named).
        ValueError: a malformed folder (names the file and what is wrong).
    """
    if path is None:
        if not (EMBEDDED_DIR / "model_index.json").is_file():
            raise FileNotFoundError(
                f"the embedded prior is missing: {EMBEDDED_DIR} has no model_index.json; train "
                f"it with `warpnerf train-prior --out {EMBEDDED_DIR}` or pass a prior folder"
            )
        path = EMBEDDED_DIR
    if dtype not in FLOAT_DTYPES:
        raise TypeError(f"dtype must be one of {FLOAT_DTYPES}, got {dtype}")
    device = torch.device(device)
    mode = resolve_mode(fast, device)
    if mode == "frozen" and device.type == "cpu" and dtype == torch.float32:
        from warpnerf.prior.cached import CachedPrior, cache_folder

        check_prior_folder(Path(path))
        cache = cache_folder(Path(path))
        if cache is not None:
            return CachedPrior(Path(path), cache, device)
    return DiffusersPrior(Path(path), device, dtype, mode)


def read_json(folder: Path, relative: str) -> dict:
    """A JSON object inside a prior folder; errors name the folder and the file."""
    file = folder / relative
    if not file.is_file():
        raise FileNotFoundError(f"prior folder {folder} has no {relative}")
    try:
        data = json.loads(file.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"prior folder {folder}: {relative} is not valid JSON ({err})") from None
    if not isinstance(data, dict):
        raise ValueError(f"prior folder {folder}: {relative} must hold a JSON object")
    return data


def check_prior_folder(folder: Path) -> None:
    """Check that every part the loader needs is there (raises naming the first missing one)."""
    if not folder.is_dir():
        raise FileNotFoundError(f"prior folder {folder} does not exist (or is not a folder)")
    read_json(folder, "model_index.json")
    for part, names in _WEIGHTS.items():
        read_json(folder, f"{part}/config.json")
        if not any((folder / part / name).is_file() for name in names):
            raise FileNotFoundError(
                f"prior folder {folder} has no {part} weights ({part}/{names[0]})"
            )
    tokenizer = folder / "tokenizer"
    if not (tokenizer / "tokenizer.json").is_file() and not (
        (tokenizer / "vocab.json").is_file() and (tokenizer / "merges.txt").is_file()
    ):
        raise FileNotFoundError(
            f"prior folder {folder} has no tokenizer/tokenizer.json "
            "(nor tokenizer/vocab.json + tokenizer/merges.txt)"
        )
    read_json(folder, "tokenizer/tokenizer_config.json")
    read_json(folder, "scheduler/scheduler_config.json")


def _load_part(folder: Path, part: str, load):
    """Run a from_pretrained call; its errors become one ValueError naming the part."""
    try:
        return load(str(folder / part))
    except (OSError, ValueError, KeyError, TypeError, RuntimeError) as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise ValueError(f"prior folder {folder}: could not load {part}/ ({first})") from None


class DiffusersPrior(Prior):
    """A prior folder in the diffusers Stable Diffusion layout (embedded prior or SD v1/v2).

    Use ``load_prior``; the module docstring lists what each method returns. Attributes beyond
    ``Prior``'s: ``folder``, ``tokenizer``, ``text_encoder``, ``vae``, ``unet``,
    ``unet_runner`` (how ``predict_noise`` calls the UNet: ``mode``, from ``load_prior``'s
    ``fast``),
    ``prediction_type``, ``record`` (``warpnerf_prior.json``, empty for SD folders),
    ``closed_vocabulary`` and ``known_words``.
    """

    def __init__(
        self, folder: Path, device: torch.device, dtype: torch.dtype, mode: str = "eager"
    ) -> None:
        from diffusers import AutoencoderKL, UNet2DConditionModel
        from transformers import AutoTokenizer, CLIPTextModel
        from transformers.utils import logging as transformers_logging

        check_prior_folder(folder)
        self.folder, self.device, self.dtype = folder, device, dtype
        config = read_json(folder, "scheduler/scheduler_config.json")
        where = f"prior folder {folder}: scheduler/scheduler_config.json"
        self.prediction_type = config.get("prediction_type", "epsilon")
        if self.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"{where}: unknown prediction_type {self.prediction_type!r}")
        self.scheduler = ddim_scheduler(config, where)
        self.alphas_cumprod = self.scheduler.alphas_cumprod.to(device=device, dtype=torch.float32)
        self._abar64 = self.alphas_cumprod.double()  # the public float32 values, exactly
        has_record = (folder / "warpnerf_prior.json").is_file()
        self.record = read_json(folder, "warpnerf_prior.json") if has_record else {}
        transformers_logging.disable_progress_bar()  # no "Loading weights" bar on every load
        self.tokenizer = _load_part(folder, "tokenizer", AutoTokenizer.from_pretrained)
        self.text_encoder = _load_part(folder, "text_encoder", CLIPTextModel.from_pretrained)
        kwargs = {"torch_dtype": dtype, "low_cpu_mem_usage": False}
        self.vae = _load_part(folder, "vae", partial(AutoencoderKL.from_pretrained, **kwargs))
        unet = partial(UNet2DConditionModel.from_pretrained, **kwargs)
        self.unet = _load_part(folder, "unet", unet)
        self.text_encoder.to(dtype)
        for module in (self.text_encoder, self.vae, self.unet):
            module.requires_grad_(False).eval().to(device)
        self._configure(folder)
        self._cache: dict[str | None, torch.Tensor] = {}
        self.unet_runner = make_runner(self.unet, mode)

    def _configure(self, folder: Path) -> None:
        vae, unet, text = self.vae.config, self.unet.config, self.text_encoder.config
        if not vae.latent_channels == unet.in_channels == unet.out_channels:
            raise ValueError(
                f"prior folder {folder}: vae latent_channels={vae.latent_channels} but unet has "
                f"in_channels={unet.in_channels}, out_channels={unet.out_channels}"
            )
        if text.hidden_size != unet.cross_attention_dim:
            raise ValueError(
                f"prior folder {folder}: text_encoder hidden_size={text.hidden_size} but unet "
                f"cross_attention_dim={unet.cross_attention_dim}"
            )
        self.latent_channels = int(vae.latent_channels)
        self.latent_scale = 2 ** (len(vae.block_out_channels) - 1)
        side = unet.sample_size
        self.image_size = int(side if isinstance(side, int) else side[0]) * self.latent_scale
        self.scaling_factor = float(vae.scaling_factor)
        self.shift_factor = float(getattr(vae, "shift_factor", None) or 0.0)
        self.max_length = min(int(self.tokenizer.model_max_length), text.max_position_embeddings)
        self.embedding_dim = int(text.hidden_size)
        scale = self.record.get("guidance_scale", SD_GUIDANCE_SCALE)
        if isinstance(scale, bool) or not isinstance(scale, (int, float)):
            raise ValueError(f"prior folder {folder}: warpnerf_prior.json needs a guidance_scale")
        self.guidance_scale = float(scale)
        tok = self.tokenizer
        specials = {tok.bos_token_id, tok.eos_token_id, tok.pad_token_id}
        self.closed_vocabulary = tok.unk_token_id is not None and tok.unk_token_id not in specials
        self.known_words = sorted(set(tok.get_vocab()) - set(tok.all_special_tokens))

    def __repr__(self) -> str:
        return (
            f"DiffusersPrior({str(self.folder)!r}, {self.latent_channels}x{self.latent_size}"
            f"x{self.latent_size} latents, {self.prediction_type}, {self.device}, {self.dtype})"
        )

    def known_prompts(self) -> tuple[str, ...]:
        """Catalogue prompts whose every word the tokenizer knows (all, if open vocabulary)."""
        from warpnerf.catalogue import load_catalogue

        prompts = self.record.get("prompts")
        if isinstance(prompts, list) and all(isinstance(p, str) for p in prompts):
            return tuple(prompts)
        return tuple(p for p in load_catalogue().prompts if not self._unknown_words(p))

    def _unknown_words(self, prompt: str) -> list[str]:
        if not self.closed_vocabulary:
            return []
        enc = self.tokenizer(prompt, add_special_tokens=False, return_offsets_mapping=True)
        unk = self.tokenizer.unk_token_id
        pairs = zip(enc["input_ids"], enc["offset_mapping"], strict=True)
        return [prompt[a:b] for i, (a, b) in pairs if i == unk]

    def _vocabulary_error(self, why: str) -> ValueError:
        prompts = "; ".join(repr(p) for p in self.known_prompts())
        words = " ".join(w if w.isalnum() else repr(w) for w in self.known_words)
        return ValueError(
            f"{why}; known prompts: {prompts} (each optionally followed by "
            f"', <front|side|back|top> view'); known words: {words}"
        )

    def _embed(self, prompts: list[str]) -> torch.Tensor:
        tokens = self.tokenizer(
            prompts, padding="max_length", max_length=self.max_length, truncation=True
        )
        ids = torch.tensor(tokens.input_ids, device=self.device)
        with torch.no_grad():
            return self.text_encoder(ids).last_hidden_state

    def encode_text(self, prompts: Sequence[str]) -> torch.Tensor:
        """[B, L, D] text embeddings (``last_hidden_state``), cached per prompt string.

        Raises:
            ValueError: not a non-empty list of strings; with a closed vocabulary, an empty
                prompt or one with unknown words (one line listing the known prompts/words).
        """
        check_prompts(prompts)
        new = [p for p in dict.fromkeys(prompts) if p not in self._cache]
        for p in new if self.closed_vocabulary else ():
            if not p.strip():
                raise self._vocabulary_error(
                    "the empty prompt is the unconditional branch: use encode_unconditional()"
                )
            unknown = self._unknown_words(p)
            if unknown:
                raise self._vocabulary_error(
                    f"prompt {cut(p)!r} has words the prior does not know: "
                    f"{cut(', '.join(unknown))}"
                )
            if len(self.tokenizer(p).input_ids) > self.max_length:
                raise ValueError(f"prompt {cut(p)!r} is longer than {self.max_length} tokens")
        if new:
            self._cache.update(zip(new, self._embed(new), strict=True))
        return torch.stack([self._cache[p] for p in prompts])

    def encode_unconditional(self) -> torch.Tensor:
        """[1, L, D] embedding of the empty prompt "" (cached)."""
        if None not in self._cache:
            self._cache[None] = self._embed([""])[0]
        return self._cache[None][None]

    def encode_image(self, rgb: torch.Tensor) -> torch.Tensor:
        """[B, H, W, 3] in [0, 1] -> [B, C, H/s, W/s] scaled posterior-mean latents.

        Differentiable with respect to ``rgb`` (the VAE weights are frozen).
        """
        rgb = self._check_rgb(rgb)
        return self._scaled(self.vae.encode(self._vae_input(rgb)).latent_dist.mean, rgb)

    def decode_latents(self, latents: torch.Tensor) -> torch.Tensor:
        """[B, C, h, w] scaled latents -> [B, h*s, w*s, 3] RGB in [0, 1] (grad mode as called)."""
        latents = self._check_latents("latents", latents)
        return self._vae_output(self.vae.decode(self._unscaled(latents)).sample, latents)

    def predict_noise(
        self, noisy_latents: torch.Tensor, t: torch.Tensor, text_embeddings: torch.Tensor
    ) -> torch.Tensor:
        """epsilon-hat [B, C, h, w] of x_t at integer steps t [B] (no grad; v / x0 converted)."""
        x, t = self._check_noise_inputs(noisy_latents, t, text_embeddings)
        with torch.no_grad():
            out = self.unet_runner(x.to(self.dtype), t, text_embeddings.to(self.dtype))
            abar = self._abar64[t].view(-1, 1, 1, 1)
            return epsilon_from_prediction(out, x, abar, self.prediction_type)
