"""A prior served from its on-disk cache: no diffusers or transformers import on a warm cache.

Importing diffusers (which imports transformers and ``torch._dynamo``) and building the four
modules of a prior folder take about 6 s of a ``generate``'s start (docs/generation.md). A
run needs few of their results: the embeddings of a handful of prompts, the UNet at one or two
input shapes, the VAE at one or two. ``CachedPrior`` keeps those under
``<cache>/prior/<digest>/``, the digest covering every file of the folder and the versions of
torch, diffusers and transformers:

- ``meta.pt``: the scalars and the noise table of the ``Prior`` interface;
- ``text.pt``: the embedding of every prompt encoded so far, and the unconditional one;
- ``memo.pt``: numbers computed from the prior alone (``Prior.memo``: the size hold's target);
- ``unet-<signature>.pt``: frozen TorchScript traces of the UNet (as ``fast.FrozenUNet``);
- ``vae-encode-<signature>.pt`` / ``vae-decode-<signature>.pt``: TorchScript traces of the
  VAE's encoder mean and decoder, not frozen (the encoder is differentiated through).

A signature is the inputs' shapes but for the batch, and their dtypes. Anything the cache lacks
(a new prompt, a new shape, a call under autocast, or any attribute of ``DiffusersPrior`` not
served here, such as ``unet`` or ``scheduler``) loads the ``DiffusersPrior`` once, answers from
it and caches what it can. Traces run the same ATen kernels as the modules, so their outputs
equal the eager modules' (tested). Writes are atomic (a temporary file, then a rename); an
unreadable entry is made again.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import os
import pickle
import warnings
from collections.abc import Sequence
from pathlib import Path

import torch

from warpnerf.prior import fast
from warpnerf.prior.interface import DiffusersPrior, Prior, check_prompts
from warpnerf.prior.schedule import epsilon_from_prediction

#: The attributes of ``DiffusersPrior`` that ``meta.pt`` keeps.
META_FIELDS = (
    "prediction_type", "latent_channels", "latent_scale", "image_size", "scaling_factor",
    "shift_factor", "max_length", "embedding_dim", "guidance_scale", "closed_vocabulary",
    "known_words", "record",
)  # fmt: skip


def folder_digest(folder: Path) -> str:
    """sha256 (32 hex digits) of every file under ``folder`` (names and bytes) and of the
    torch, diffusers and transformers versions that read them."""
    digest = hashlib.sha256()
    versions = [torch.__version__]
    for package in ("diffusers", "transformers"):
        try:
            versions.append(importlib.metadata.version(package))
        except importlib.metadata.PackageNotFoundError:
            versions.append(None)
    digest.update(json.dumps(versions).encode())
    for file in sorted(p for p in folder.rglob("*") if p.is_file()):
        digest.update(str(file.relative_to(folder)).encode())
        digest.update(file.read_bytes())
    return digest.hexdigest()[:32]


def cache_folder(folder: Path) -> Path | None:
    """``<cache>/prior/<digest>`` for a prior folder, or None when caching is off."""
    root = fast.cache_root()
    return None if root is None else root / "prior" / folder_digest(folder)


def _save(obj, path: Path, save=torch.save) -> None:
    """Write atomically; a read-only cache is not an error (the next process recomputes)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        save(obj, str(tmp))
        os.replace(tmp, path)
    except OSError:
        pass


def _load(path: Path, load=None):
    """A cache entry (``torch.load``, tensors only, or ``load``), or None when it is missing or
    unreadable."""
    load = load or functools.partial(torch.load, weights_only=True)
    if not path.is_file():
        return None
    try:
        return load(str(path))
    except (RuntimeError, OSError, ValueError, EOFError, pickle.UnpicklingError):
        return None


class _EncodeMean(torch.nn.Module):
    """The VAE's posterior mean of images in [-1, 1] (what ``encode_image`` scales)."""

    def __init__(self, vae: torch.nn.Module) -> None:
        super().__init__()
        self.vae = vae

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.vae.encode(x).latent_dist.mean


class _Decode(torch.nn.Module):
    """The VAE's decoder of unscaled latents (what ``decode_latents`` maps to [0, 1])."""

    def __init__(self, vae: torch.nn.Module) -> None:
        super().__init__()
        self.vae = vae

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        return self.vae.decode(z).sample


class CachedPrior(Prior):
    """A ``DiffusersPrior`` folder answered from its cache where it can (module docstring).

    Use ``load_prior`` (the CPU's default, float32). ``full`` is the ``DiffusersPrior``, loaded
    on the first miss (``None`` until then).
    """

    def __init__(self, folder: Path, cache: Path, device: torch.device) -> None:
        self.folder, self.cache, self.device, self.dtype = folder, cache, device, torch.float32
        self.full: DiffusersPrior | None = None
        meta = _load(cache / "meta.pt")
        if meta is None or ({*META_FIELDS, "alphas_cumprod"} - set(meta)):
            full = self._full()
            meta = {name: getattr(full, name) for name in META_FIELDS}
            meta["alphas_cumprod"] = full.alphas_cumprod.cpu()
            _save(meta, cache / "meta.pt")
        for name in META_FIELDS:
            setattr(self, name, meta[name])
        self.alphas_cumprod = meta["alphas_cumprod"].to(device)
        self._abar64 = self.alphas_cumprod.double()
        self._text = _load(cache / "text.pt") or {"prompts": {}, "unconditional": None}
        self._traces: dict[str, torch.jit.ScriptModule | None] = {}

    def _full(self) -> DiffusersPrior:
        if self.full is None:
            self.full = DiffusersPrior(self.folder, self.device, torch.float32, "frozen")
        return self.full

    def __getattr__(self, name: str):
        # Only reached for what this class does not set: the full prior's modules and tools.
        if name.startswith("_") or name in ("full", "folder", "cache", "device"):
            raise AttributeError(name)
        return getattr(self._full(), name)

    def __repr__(self) -> str:
        return f"CachedPrior({str(self.folder)!r}, cache {str(self.cache)!r})"

    # ------------------------------------------------------------------ text

    def encode_text(self, prompts: Sequence[str]) -> torch.Tensor:
        """[B, L, D] embeddings; prompts the cache lacks are encoded (and checked) by the full
        prior, then kept."""
        prompts = check_prompts(prompts)
        table = self._text["prompts"]
        new = [p for p in dict.fromkeys(prompts) if p not in table]
        if new:
            table.update(zip(new, self._full().encode_text(new).cpu(), strict=True))
            _save(self._text, self.cache / "text.pt")
        return torch.stack([table[p] for p in prompts]).to(self.device)

    def encode_unconditional(self) -> torch.Tensor:
        if self._text["unconditional"] is None:
            self._text["unconditional"] = self._full().encode_unconditional().cpu()
            _save(self._text, self.cache / "text.pt")
        return self._text["unconditional"].to(self.device)

    def memo(self, key: dict, compute) -> float:
        """``compute()``, kept in ``memo.pt`` under ``key`` (``Prior.memo``)."""
        name = json.dumps(key, sort_keys=True)
        table = _load(self.cache / "memo.pt") or {}
        if name not in table:
            table[name] = float(compute())
            _save(table, self.cache / "memo.pt")
        return table[name]

    # ------------------------------------------------------------------ traces

    def _trace(self, kind: str, example: tuple[torch.Tensor, ...]):
        """The cached trace of ``kind`` ("unet", "vae-encode", "vae-decode") at the examples'
        signature, made from the full prior's module on a miss; None if tracing fails."""
        # The batch size is free: the traces take any (tested), as FrozenUNet's do.
        signature = [kind, *((tuple(x.shape[1:]), str(x.dtype)) for x in example)]
        name = f"{kind}-{hashlib.sha256(repr(signature).encode()).hexdigest()[:16]}.pt"
        if name in self._traces:
            return self._traces[name]
        path = self.cache / name
        module = _load(path, functools.partial(torch.jit.load, map_location=self.device))
        if module is None:
            module = self._make_trace(kind, example)
            if module is not None:
                _save(module, path, torch.jit.save)
        self._traces[name] = module
        return module

    def _make_trace(self, kind: str, example: tuple[torch.Tensor, ...]):
        full = self._full()
        try:
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)
                if kind == "unet":
                    return fast.FrozenUNet(full.unet)._trace(*example)
                wrapper = _EncodeMean if kind == "vae-encode" else _Decode
                return torch.jit.trace(wrapper(full.vae).eval(), example, check_trace=False)
        except Exception as err:  # noqa: BLE001 (TorchScript is deprecated: degrade, not fail)
            first = (str(err).strip().splitlines() or [""])[0]
            warnings.warn(
                f"tracing the prior's {kind} failed ({type(err).__name__}: {first}); it runs "
                "eagerly",
                RuntimeWarning,
                stacklevel=4,
            )
            return None

    @staticmethod
    def _autocast(device: torch.device) -> bool:
        return torch.is_autocast_enabled(device.type)

    # ------------------------------------------------------------------ images

    def encode_image(self, rgb: torch.Tensor) -> torch.Tensor:
        """As ``DiffusersPrior.encode_image`` (differentiable), through the encoder's trace."""
        rgb = self._check_rgb(rgb)
        x = self._vae_input(rgb)
        module = None if self._autocast(x.device) else self._trace("vae-encode", (x.detach(),))
        if module is None:
            return self._full().encode_image(rgb)
        with torch.jit.optimized_execution(False):  # the profiling executor's first calls are slow
            return self._scaled(module(x), rgb)

    def decode_latents(self, latents: torch.Tensor) -> torch.Tensor:
        """As ``DiffusersPrior.decode_latents``, through the decoder's trace."""
        latents = self._check_latents("latents", latents)
        z = self._unscaled(latents)
        module = None if self._autocast(z.device) else self._trace("vae-decode", (z.detach(),))
        if module is None:
            return self._full().decode_latents(latents)
        with torch.jit.optimized_execution(False):
            return self._vae_output(module(z), latents)

    def predict_noise(
        self, noisy_latents: torch.Tensor, t: torch.Tensor, text_embeddings: torch.Tensor
    ) -> torch.Tensor:
        """As ``DiffusersPrior.predict_noise``, through the UNet's frozen trace."""
        x, t = self._check_noise_inputs(noisy_latents, t, text_embeddings)
        with torch.no_grad():
            inputs = (x.float(), t, text_embeddings.float())
            module = self._trace("unet", inputs)
            if module is None:
                return self._full().predict_noise(noisy_latents, t, text_embeddings)
            out = fast._run_trace(module, *inputs)
            abar = self._abar64[t].view(-1, 1, 1, 1)
            return epsilon_from_prediction(out, x, abar, self.prediction_type).to(x.dtype)
