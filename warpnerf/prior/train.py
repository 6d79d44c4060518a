"""Training of the embedded prior: ``train_prior(out)`` / ``warpnerf train-prior --out DIR``.

Stages (each resumable; a run killed at any moment continues with ``resume=True`` from its
last checkpoint and ends at the same weights as an uninterrupted run):

1. dataset: the train split (``views_per_scene`` per scene) and a held-out split (another
   camera stream) of catalogue renders (``warpnerf.prior.dataset``).
2. vae: AutoencoderKL on the train images, L1 + L2 (object pixels weighted ``vae_fg_weight``)
   + ``vae_kl_weight`` * KL, AdamW with warmup + cosine.
3. encode: posterior means of all train images, once; the latent ``scaling_factor`` =
   1 / std of those means goes into the VAE config; cached scaled latents (fp16).
4. unet: UNet + text encoder jointly, v-prediction MSE (low-noise steps capped by Min-SNR,
   ``unet_snr_gamma``), the prompt replaced by "" for
   ``p_uncond`` of the samples, AdamW warmup + cosine, gradient clipping, EMA of the UNet and
   text-encoder weights (the EMA pair is what ships: an EMA UNet beside a raw text encoder
   would see embeddings it was never trained on). bf16 autocast (where the CPU has bf16 units:
   ``warpnerf.precision``) and diffusers' classic attention processor (its small-sequence backward
   beats SDPA's on this CPU) while training.
5. export: the diffusers folder (``warpnerf.prior.models.save_prior``), ``losses.csv``,
   ``warpnerf_prior.json``; then a quick guidance check (DDIM samples classified by their
   nearest held-out render) that picks the recommended guidance.

Randomness: every optimizer step draws from its own generator seeded by (seed, stage, step),
so resuming needs no RNG state. Steps left as ``None`` are planned from the time budget
(``hours``) by timing a few steps of a copy of the real model, and frozen in ``state.json``;
the UNet stage also stops at the budget's deadline. The prior folder ``out`` holds only the
contract's files; dataset, latents, checkpoints and state live in ``work`` (default: the
sibling folder ``<out>.work``).
"""

from __future__ import annotations

import copy
import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import diffusers
import numpy as np
import torch
import transformers
from diffusers.models.attention_processor import AttnProcessor
from tqdm.auto import tqdm

from warpnerf import _checks
from warpnerf.catalogue import VIEW_WORDS, load_catalogue, prompt_with_view
from warpnerf.precision import autocast_bf16
from warpnerf.prior import models as M
from warpnerf.prior.dataset import build_split, load_split

STAGES = ("dataset", "vae", "encode", "unet", "export")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that determines a run (stored in state.json and warpnerf_prior.json)."""

    seed: int = 0
    """Seed of cameras, initialisation and every step's batch and noise."""
    hours: float = 3.0
    """Wall-clock budget of the whole run; steps left unset are planned to fit it."""
    sizes: M.PriorSizes = field(default_factory=M.PriorSizes)
    """The prior's architecture."""
    views_per_scene: int = 4096
    """Views per catalogue scene in the train split (``warpnerf.prior.dataset``)."""
    heldout_views_per_scene: int = 256
    """Views per scene in the held-out split (another camera stream)."""
    vae_steps: int | None = None
    """VAE optimizer steps (none: planned, ``vae_share`` of the budget)."""
    vae_share: float = 0.25
    """Share of the budget planned for the VAE."""
    vae_max_steps: int = 6000
    """Most VAE steps a plan may give."""
    vae_batch: int = 32
    """VAE batch size."""
    vae_lr: float = 5e-4
    """VAE AdamW learning rate (after warm-up, cosine decay)."""
    vae_kl_weight: float = 1e-6
    """Weight of the VAE's KL term."""
    vae_fg_weight: float = 4.0
    """Loss weight of the VAE's object pixels (those that are not background white)."""
    unet_steps: int | None = None
    """UNet optimizer steps (none: planned from what is left of the budget)."""
    unet_batch: int = 64
    """UNet batch size."""
    unet_lr: float = 5e-4
    """UNet and text-encoder AdamW learning rate (after warm-up, cosine decay)."""
    unet_snr_gamma: float | None = 5.0
    """Min-SNR cap (Hang et al. 2023) of the v-loss, weight ``min(1, gamma / SNR(t))``, so the
    low-noise steps stop outweighing the mid-noise ones where shape and view are decided
    (none, or 0 on the command line: plain v-prediction MSE, as the first shipped prior was
    trained)."""
    warmup: int = 500
    """Linear learning-rate warm-up steps of both models."""
    weight_decay: float = 0.01
    """AdamW weight decay."""
    grad_clip: float = 1.0
    """Gradient norm clip."""
    ema_decay: float = 0.999
    """EMA decay of the UNet and text-encoder weights (the EMA pair ships)."""
    p_uncond: float = 0.18
    """Share of samples whose prompt is replaced by "" (the unconditional branch)."""
    bf16: bool = True
    """bf16 autocast while training, on CPUs with bf16 units (``warpnerf.precision``)."""
    channels_last: bool = False
    """Channels-last tensors while training (measured slower for both models here)."""
    threads: int = 2
    """Torch threads during the run (restored afterwards)."""
    log_every: int = 50
    """Steps between loss lines."""
    checkpoint_every: int = 250
    """Steps between checkpoints."""
    eval_scales: tuple[float, ...] = (3.0, 5.0, 7.5, 10.0)
    """Guidance scales of the guidance check."""
    eval_ddim_steps: int = 50
    """DDIM steps of the guidance check's samples."""
    reserve_s: float = 300.0
    """Seconds of the budget kept after the UNet for export and the guidance check."""
    plan_margin: float = 1.1
    """Planned s/step = timed s/step x this (EMA, logs and checkpoints cost extra)."""

    def __post_init__(self) -> None:
        _checks.check_int("seed", self.seed, low=0)
        _checks.check_float("hours", self.hours, positive=True)
        for name in ("vae_steps", "unet_steps"):
            if getattr(self, name) is not None:
                _checks.check_int(name, getattr(self, name), low=1)
        for name in ("views_per_scene", "heldout_views_per_scene", "vae_max_steps"):
            _checks.check_int(name, getattr(self, name), low=1)
        for name in ("vae_batch", "unet_batch", "threads", "log_every", "checkpoint_every"):
            _checks.check_int(name, getattr(self, name), low=1)
        _checks.check_int("warmup", self.warmup, low=0)
        _checks.check_int("eval_ddim_steps", self.eval_ddim_steps, low=1)
        for name in ("vae_share", "p_uncond"):
            _checks.check_float(name, getattr(self, name), low=0.0, high=1.0)
        _checks.check_float("ema_decay", self.ema_decay, low=0.0, high=1.0)
        for name in ("vae_lr", "unet_lr", "grad_clip", "plan_margin"):
            _checks.check_float(name, getattr(self, name), positive=True)
        for name in ("vae_kl_weight", "vae_fg_weight", "weight_decay", "reserve_s"):
            _checks.check_float(name, getattr(self, name), low=0.0)
        if self.unet_snr_gamma is not None:
            if not (isinstance(self.unet_snr_gamma, (int, float)) and self.unet_snr_gamma > 0):
                raise ValueError(
                    "unet_snr_gamma must be > 0, or 0 / none for the plain v-loss, "
                    f"got {self.unet_snr_gamma}"
                )
        if not self.eval_scales:
            raise ValueError("eval_scales must hold at least one guidance scale")
        for scale in self.eval_scales:
            _checks.check_float("eval_scales", scale, positive=True)


def tiny_config(seed: int = 0) -> TrainConfig:
    """A seconds-long smoke configuration (tests): tiny models, 8 views per scene."""
    return TrainConfig(
        seed=seed,
        sizes=M.TINY,
        views_per_scene=8,
        heldout_views_per_scene=2,
        vae_steps=6,
        vae_batch=4,
        unet_steps=8,
        unet_batch=8,
        warmup=2,
        log_every=2,
        checkpoint_every=3,
        eval_scales=(5.0,),
        eval_ddim_steps=2,
        reserve_s=0.0,
        threads=1,
    )


class _Killed(Exception):
    """Raised by ``stop_after_steps``: the run stops as if killed (no checkpoint)."""


class _Run:
    """Folders, frozen config, plan, stage bookkeeping and the cross-session clock."""

    def __init__(self, out: Path, work: Path, config: TrainConfig, resume: bool, **opts):
        self.out, self.work, self.config = out, work, config
        self.progress, self.stop_after = opts["progress"], opts["stop_after_steps"]
        self.steps_run = 0
        self.path = work / "state.json"
        wanted = json.loads(json.dumps(asdict(config)))
        if self.path.exists():
            if not resume:
                raise ValueError(f"{work} holds a run already: pass resume=True (--resume)")
            self.state = json.loads(self.path.read_text())
            if self.state["config"] != wanted:
                raise ValueError(f"{work}: the run there was started with another config")
        else:
            if out.exists() and any(out.iterdir()):
                raise ValueError(f"{out} exists and is not empty: choose another --out")
            self.state = {"config": wanted, "plan": {}, "done": {}, "elapsed_s": 0.0}
        work.mkdir(parents=True, exist_ok=True)
        self.session_start, self.elapsed_at_start = time.monotonic(), self.state["elapsed_s"]

    def elapsed(self) -> float:
        return self.elapsed_at_start + time.monotonic() - self.session_start

    def save(self) -> None:
        self.state["elapsed_s"] = self.elapsed()
        _atomic_write_text(self.path, json.dumps(self.state, indent=2) + "\n")

    def remaining(self) -> float:
        return self.config.hours * 3600.0 - self.elapsed()

    def tick(self) -> None:
        """Count one optimizer step; emulate a kill once ``stop_after_steps`` is reached."""
        self.steps_run += 1
        if self.stop_after is not None and self.steps_run >= self.stop_after:
            raise _Killed

    def step_generator(self, stage: str, step: int) -> torch.Generator:
        seq = np.random.SeedSequence([self.config.seed, STAGES.index(stage), step])
        return torch.Generator().manual_seed(int(seq.generate_state(1, np.uint64)[0] >> 1))


def lr_at(step: int, total: int, peak: float, warmup: int) -> float:
    """Linear warmup to ``peak`` over ``warmup`` steps, then cosine down to 0.1 * peak."""
    if step < warmup:
        return peak * (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return peak * (0.1 + 0.45 * (1.0 + math.cos(math.pi * min(1.0, progress))))


def v_loss_weights(abar: torch.Tensor, gamma: float | None) -> torch.Tensor:
    """Per-sample weights of the v-prediction MSE at noise levels ``abar`` = alpha-bar(t):
    ``min(1, gamma / SNR)`` with SNR = abar / (1 - abar) (ones when ``gamma`` is None)."""
    if gamma is None:
        return torch.ones_like(abar)
    snr = abar / (1.0 - abar)
    return (gamma / snr).clamp(max=1.0)


class Ema:
    """Exponential moving average of parameters (decay warmed up as (1+n)/(10+n))."""

    def __init__(self, params: list[torch.nn.Parameter], decay: float):
        self.params, self.decay = params, decay
        self.shadow = [p.detach().clone() for p in params]
        self.updates = 0

    @torch.no_grad()
    def update(self) -> None:
        self.updates += 1
        d = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        torch._foreach_lerp_(self.shadow, [p.detach() for p in self.params], 1.0 - d)

    @torch.no_grad()
    def copy_to_params(self) -> None:
        for p, s in zip(self.params, self.shadow, strict=True):
            p.copy_(s)

    def state_dict(self) -> dict:
        return {"shadow": self.shadow, "updates": self.updates}

    def load_state_dict(self, state: dict) -> None:
        for s, v in zip(self.shadow, state["shadow"], strict=True):
            s.copy_(v)
        self.updates = state["updates"]


def _atomic_write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _atomic_save(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _checkpoint(path: Path, step: int, objects: dict, log: list, acc: list) -> None:
    state = {name: obj.state_dict() for name, obj in objects.items()}
    _atomic_save({"step": step, "objects": state, "log": log, "acc": acc}, path)


def _train_stage(run: _Run, stage: str, objects: dict, make_step, planned, deadline=None):
    """Plan (once), then run ``make_step(objects, total)(step) -> (loss, lr)``, resumably.

    ``objects`` (name -> state_dict / load_state_dict) is what a checkpoint holds; the
    optimizer must be ``objects["opt"]``. ``planned(seconds_per_step) -> steps`` sizes the
    stage when its configured steps are None: the step is timed on deep copies of
    ``objects``, so the real training state is untouched. Returns (log rows, summary).
    """
    cfg, plan, path = run.config, run.state["plan"], run.work / f"{stage}.ckpt"
    if f"{stage}_steps" not in plan:
        steps = getattr(cfg, f"{stage}_steps")
        if steps is None:
            copies = copy.deepcopy({k: v for k, v in objects.items() if k != "ema"})
            timed = make_step(copies, 10**6)
            times = []
            for k in range(6):
                start = time.perf_counter()
                timed(k)
                times.append(time.perf_counter() - start)
            plan[f"{stage}_s_per_step"] = float(np.median(times[2:]))
            steps = planned(plan[f"{stage}_s_per_step"] * cfg.plan_margin)
        plan[f"{stage}_steps"] = int(steps)
        run.save()
    total, step, log, acc = plan[f"{stage}_steps"], 0, [], [0.0, 0]
    if path.exists():
        ckpt = torch.load(path, weights_only=False)
        for name, obj in objects.items():
            obj.load_state_dict(ckpt["objects"][name])
        step, log, acc = ckpt["step"], ckpt["log"], ckpt["acc"]
    step_fn, stopped = make_step(objects, total), False
    bar = tqdm(total=total, initial=step, desc=stage, disable=not run.progress, unit="step")
    while step < total and not stopped:
        loss, lr = step_fn(step)
        step, acc = step + 1, [acc[0] + loss, acc[1] + 1]
        if step % cfg.log_every == 0 or step == total:
            row = {"stage": stage, "step": step, "loss": acc[0] / acc[1], "lr": lr}
            log.append({**row, "elapsed_s": round(run.elapsed(), 1)})
            acc = [0.0, 0]
            bar.set_postfix(loss=f"{row['loss']:.4f}")
        bar.update(1)
        run.tick()
        stopped = deadline is not None and run.elapsed() > deadline
        if step % cfg.checkpoint_every == 0 or step == total or stopped:
            _checkpoint(path, step, objects, log, acc)
            run.save()
    bar.close()
    return log, {"steps": step, "stopped_at_deadline": stopped}


def _images_to_model(images: torch.Tensor, channels_last: bool) -> torch.Tensor:
    """uint8 [B, H, W, 3] -> float [B, 3, H, W] in [-1, 1]."""
    x = images.permute(0, 3, 1, 2).float().div_(127.5).sub_(1.0)
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x.contiguous()


def _set_lr(optim: torch.optim.Optimizer, lr: float) -> None:
    for group in optim.param_groups:
        group["lr"] = lr


def _vae_stage(run: _Run, images: torch.Tensor):
    """Train the AutoencoderKL; returns (vae in eval mode, log rows, summary)."""
    cfg = run.config
    torch.manual_seed(cfg.seed)
    vae = M.build_vae(cfg.sizes)
    if cfg.channels_last:
        vae = vae.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(vae.parameters(), lr=cfg.vae_lr, weight_decay=0.0, fused=True)

    def make_step(objs: dict, total: int):
        model, optim = objs["vae"], objs["opt"]

        def step_fn(step: int) -> tuple[float, float]:
            g = run.step_generator("vae", step)
            idx = torch.randint(len(images), (cfg.vae_batch,), generator=g)
            x = _images_to_model(images[idx], cfg.channels_last)
            weight = 1.0 + (cfg.vae_fg_weight - 1.0) * (x < 0.99).any(1, keepdim=True).float()
            with autocast_bf16(cfg.bf16, "cpu"):
                post = model.encode(x).latent_dist
                z = post.mean + post.std * torch.randn(post.mean.shape, generator=g)
                err = model.decode(z).sample.float() - x
            loss = (weight * (err.abs() + err.square())).mean()
            loss = loss + cfg.vae_kl_weight * post.kl().float().mean()
            lr = lr_at(step, total, cfg.vae_lr, min(cfg.warmup, total))
            _set_lr(optim, lr)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            optim.step()
            return loss.item(), lr

        return step_fn

    def planned(seconds_per_step: float) -> int:
        budget = cfg.vae_share * max(0.0, run.remaining() - cfg.reserve_s)
        return int(min(cfg.vae_max_steps, max(100, budget / seconds_per_step)))

    log, summary = _train_stage(run, "vae", {"vae": vae, "opt": opt}, make_step, planned)
    return vae.to(memory_format=torch.contiguous_format).eval(), log, summary


@torch.inference_mode()
def _encode(run: _Run, vae, images: torch.Tensor) -> tuple[torch.Tensor, float]:
    """Posterior means of all images -> (scaled fp16 latents [N, 4, h, w], scaling factor)."""
    chunks = []
    for lo in tqdm(range(0, len(images), 256), desc="encode", disable=not run.progress):
        chunks.append(vae.encode(_images_to_model(images[lo : lo + 256], False)).latent_dist.mean)
    latents = torch.cat(chunks)
    scale = float(1.0 / latents.std())
    return (latents * scale).half(), scale


def _unet_stage(run: _Run, latents: torch.Tensor, labels: torch.Tensor, table: torch.Tensor, te):
    """Train UNet + text encoder on cached latents; returns (EMA unet, EMA te, log, summary).

    ``labels`` [N] index rows of ``table`` (token ids of every label; its last row is "").
    """
    cfg = run.config
    torch.manual_seed(cfg.seed + 1)
    unet = M.build_unet(cfg.sizes)
    unet.set_attn_processor(AttnProcessor())  # 1.4x faster than SDPA's CPU backward here
    if cfg.channels_last:
        unet = unet.to(memory_format=torch.channels_last)
    params = list(unet.parameters()) + list(te.parameters())
    opt = torch.optim.AdamW(params, lr=cfg.unet_lr, weight_decay=cfg.weight_decay, fused=True)
    ema = Ema(params, cfg.ema_decay)
    abar = M.build_scheduler().alphas_cumprod.float()

    def make_step(objs: dict, total: int):
        model, text, optim = objs["unet"], objs["text_encoder"], objs["opt"]
        trainable = list(model.parameters()) + list(text.parameters())

        def step_fn(step: int) -> tuple[float, float]:
            g = run.step_generator("unet", step)
            idx = torch.randint(len(latents), (cfg.unet_batch,), generator=g)
            x0, label = latents[idx].float(), labels[idx]
            drop = torch.rand(cfg.unet_batch, generator=g) < cfg.p_uncond
            label = torch.where(drop, len(table) - 1, label)
            t = torch.randint(0, len(abar), (cfg.unet_batch,), generator=g)
            noise = torch.randn(x0.shape, generator=g)
            a, s = abar[t].sqrt().view(-1, 1, 1, 1), (1.0 - abar[t]).sqrt().view(-1, 1, 1, 1)
            x_t, v = a * x0 + s * noise, a * noise - s * x0
            if cfg.channels_last:
                x_t = x_t.contiguous(memory_format=torch.channels_last)
            with autocast_bf16(cfg.bf16, "cpu"):
                context = text(table).last_hidden_state[label]
                pred = model(x_t, t, encoder_hidden_states=context).sample.float()
            weight = v_loss_weights(abar[t], cfg.unet_snr_gamma).view(-1, 1, 1, 1)
            loss = (weight * (pred - v).square()).mean()
            lr = lr_at(step, total, cfg.unet_lr, min(cfg.warmup, total))
            _set_lr(optim, lr)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(trainable, cfg.grad_clip)
            optim.step()
            if "ema" in objs:
                objs["ema"].update()
            return loss.item(), lr

        return step_fn

    def planned(seconds_per_step: float) -> int:
        return int(max(100, (run.remaining() - cfg.reserve_s) / seconds_per_step))

    objects = {"unet": unet, "text_encoder": te, "opt": opt, "ema": ema}
    deadline = cfg.hours * 3600.0 - cfg.reserve_s
    log, summary = _train_stage(run, "unet", objects, make_step, planned, deadline)
    ema.copy_to_params()
    return unet.to(memory_format=torch.contiguous_format).eval(), te.eval(), log, summary


def guidance_check(prior_folder: Path, heldout, scales, *, steps: int = 50, per: int = 2) -> dict:
    """Per guidance scale, how often DDIM samples of the exported prior show the right scene and
    view word, judged by the nearest held-out render (L2 in pixels): a training-free proxy of
    the classifier gate. ``per`` samples per (scene, view word). For z-symmetric scenes only
    top versus not-top counts (front, side and back look alike). Returns {scale: accuracies}.
    """
    from warpnerf.prior.interface import load_prior
    from warpnerf.prior.sample import sample_prompts

    prior = load_prior(prior_folder)
    catalogue = load_catalogue()
    symmetric = np.array([catalogue.scene(i).symmetric for i in heldout.scene_ids])
    top = VIEW_WORDS.index("top")
    ref = torch.from_numpy(heldout.images).flatten(1).float() / 255.0
    cells = [(k, w) for k in range(len(heldout.prompts)) for w in range(len(VIEW_WORDS))]
    prompts = [prompt_with_view(heldout.prompts[k], VIEW_WORDS[w]) for k, w in cells]
    scene = np.repeat([k for k, _ in cells], per)
    view = np.repeat([w for _, w in cells], per)
    results = {}
    for scale in scales:
        images = sample_prompts(prior, list(np.repeat(prompts, per)), 0, scale, steps, 80)
        near = torch.cdist(images.flatten(1), ref).argmin(1).numpy()
        got_view = heldout.view_index[near]
        view_ok = np.where(symmetric[scene], (got_view == top) == (view == top), got_view == view)
        results[str(scale)] = {
            "scene_acc": float(np.mean(heldout.scene_index[near] == scene)),
            "view_acc": float(np.mean(view_ok)),
        }
    return results


def _write_record(run: _Run, logs: list[dict], extra: dict) -> dict:
    """Write losses.csv and warpnerf_prior.json into the prior folder; returns the record."""
    with open(run.out / "losses.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["stage", "step", "loss", "lr", "elapsed_s"])
        writer.writeheader()
        writer.writerows(logs)
    done = run.state["done"]
    final = {
        stage: float(np.mean([r["loss"] for r in logs if r["stage"] == stage][-5:]))
        for stage in ("vae", "unet")
    }
    record = {
        "command": run.state["command"],
        "seed": run.config.seed,
        "config": run.state["config"],
        "plan": run.state["plan"],
        "steps": {k: done[k]["steps"] for k in ("vae", "unet")},
        "stopped_at_deadline": {k: done[k]["stopped_at_deadline"] for k in ("vae", "unet")},
        "final_losses": final,
        "prediction_type": "v_prediction",
        "torch_threads": torch.get_num_threads(),
        "versions": {
            "torch": torch.__version__,
            "diffusers": diffusers.__version__,
            "transformers": transformers.__version__,
        },
        **extra,
        "elapsed_s": round(run.elapsed(), 1),
    }
    _atomic_write_text(run.out / "warpnerf_prior.json", json.dumps(record, indent=2) + "\n")
    return record


def train_prior(
    out: Path,
    *,
    seed: int = 0,
    hours: float = 3.0,
    resume: bool = False,
    tiny: bool = False,
    work: Path | None = None,
    dataset: Path | None = None,
    progress: bool = True,
    stop_after_steps: int | None = None,
    command: str | None = None,
    config: TrainConfig | None = None,
    **overrides,
) -> dict | None:
    """Train the embedded prior from scratch into the folder ``out`` (module docstring).

    Args:
        out: the prior folder to write (must be absent or empty unless resuming).
        seed: the run's seed (cameras, initialisation, every step's batch and noise).
        hours: wall-clock budget; steps left ``None`` are planned to fit it.
        resume: continue the run whose state is in ``work``.
        tiny: the seconds-long smoke configuration (tests).
        work: folder of dataset, latents, checkpoints, state (default ``<out>.work``).
        dataset: folder holding (or to hold) the ``train`` and ``heldout`` splits, to share
            them between runs (default ``work / "dataset"``).
        progress: tqdm bars.
        stop_after_steps: testing aid: stop after this many optimizer steps in this call, as
            if killed (no checkpoint written at that moment); returns None.
        command: the command line to record (default ``sys.argv``).
        config: the whole config (then ``seed``, ``hours``, ``tiny`` and ``overrides`` are
            not read).
        **overrides: any other ``TrainConfig`` field (e.g. ``unet_steps``, ``unet_batch``).

    Returns:
        The training record written to ``warpnerf_prior.json`` (None when stopped early).

    Raises:
        ValueError: ``out`` not empty on a fresh run, a run already in ``work`` without
            ``resume``, or a resumed run with another configuration.
    """
    out = Path(out)
    work = Path(work) if work is not None else out.with_name(out.name + ".work")
    if config is None:
        base = tiny_config(seed) if tiny else TrainConfig(seed=seed)
        config = replace(base, hours=float(hours), **overrides)
    run = _Run(out, work, config, resume, progress=progress, stop_after_steps=stop_after_steps)
    run.state.setdefault("command", command or " ".join(sys.argv))
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _pipeline(run, Path(dataset) if dataset is not None else work / "dataset")
    except _Killed:
        return None
    finally:
        torch.set_num_threads(threads)


def _pipeline(run: _Run, data_dir: Path) -> dict:
    cfg = run.config
    for split, views in (("train", cfg.views_per_scene), ("heldout", cfg.heldout_views_per_scene)):
        build_split(
            data_dir / split,
            split=split,
            seed=cfg.seed,
            views_per_scene=views,
            progress=run.progress,
        )
    data = load_split(data_dir / "train")
    images = torch.from_numpy(data.images)
    vae, vae_log, run.state["done"]["vae"] = _vae_stage(run, images)
    cache = run.work / "latents.pt"
    if not cache.exists():
        latents, scale = _encode(run, vae, images)
        _atomic_save({"latents": latents, "scaling_factor": scale}, cache)
    cached = torch.load(cache, weights_only=True)
    latents, scale = cached["latents"], cached["scaling_factor"]
    vae.register_to_config(scaling_factor=scale)
    words = M.vocabulary(data.prompts)
    tokenizer = M.build_tokenizer(words, cfg.sizes.max_length)
    texts = [prompt_with_view(p, w) for p in data.prompts for w in VIEW_WORDS]
    table = M.tokenize(tokenizer, [*texts, ""])
    torch.manual_seed(cfg.seed + 2)
    te = M.build_text_encoder(cfg.sizes, len(tokenizer))
    labels = torch.from_numpy(data.label_index())
    unet, te, unet_log, run.state["done"]["unet"] = _unet_stage(run, latents, labels, table, te)
    run.save()
    M.save_prior(
        run.out,
        vae=vae,
        text_encoder=te,
        tokenizer=tokenizer,
        unet=unet,
        scheduler=M.build_scheduler(),
    )
    heldout = load_split(data_dir / "heldout")
    logs = vae_log + unet_log
    extra = {
        "dataset": {
            "folder": str(data_dir),
            "train_views": len(data),
            "heldout_views": len(heldout),
            "views_per_scene": cfg.views_per_scene,
        },
        "scaling_factor": scale,
        "vocabulary": words,
        "prompts": list(data.prompts),
        "labels": texts,
    }
    _write_record(run, logs, {**extra, "guidance_scale": 7.5, "guidance_check": None})
    check = guidance_check(run.out, heldout, cfg.eval_scales, steps=cfg.eval_ddim_steps)
    score = {float(s): r["scene_acc"] + r["view_acc"] for s, r in check.items()}
    strong = {s: v for s, v in score.items() if s >= 5.0} or score
    best = max(strong, key=lambda s: (strong[s], -s))
    record = _write_record(run, logs, {**extra, "guidance_scale": best, "guidance_check": check})
    run.state["done"]["export"] = {"elapsed_s": run.elapsed()}
    run.save()
    return record


def build_parser():
    """``train-prior``'s parser: the run's own flags, then every ``TrainConfig`` field as a
    flag (``cli_options``; ``--sizes.*`` for the architecture). Returns (parser, options)."""
    import argparse

    from warpnerf.cli_options import Options

    parser = argparse.ArgumentParser(
        prog="warpnerf train-prior", description="Train the embedded prior (resumable)."
    )
    parser.add_argument("--out", required=True, type=Path, help="prior folder to write")
    parser.add_argument("--resume", action="store_true", help="continue a stopped run")
    parser.add_argument("--tiny", action="store_true", help="seconds-long smoke run")
    parser.add_argument("--work", type=Path, help="work folder (default <out>.work)")
    parser.add_argument("--dataset", type=Path, help="dataset folder to share between runs")
    # --snr-gamma: the flag's name before it was generated from the field
    names = {("unet_snr_gamma",): "--snr-gamma"}
    options = Options({"": [TrainConfig]}, names=names, title="training (TrainConfig)")
    base, tiny = TrainConfig(), tiny_config()
    options.add_to(parser, lambda flag: _default_text(flag, base, tiny))
    return parser, options


def _default_text(flag, base: TrainConfig, tiny: TrainConfig) -> str:
    from warpnerf import configs
    from warpnerf.cli_options import default_text

    values = {"run": configs.get_path(base, flag.path), "tiny": configs.get_path(tiny, flag.path)}
    return default_text(values)


def main(argv: list[str] | None = None) -> int:
    """``warpnerf train-prior --out DIR [--hours 3] [--seed 0] [--resume]`` (``build_parser``)."""
    from warpnerf import configs
    from warpnerf.cli_options import UsageError

    parser, options = build_parser()
    args = parser.parse_args(argv)
    overrides: dict = {}
    try:
        overrides = options.overrides(args, {})
        if overrides.get(("unet_snr_gamma",)) == 0:  # the flag's 0 is the plain v-loss
            overrides[("unet_snr_gamma",)] = None
        base = tiny_config() if args.tiny else TrainConfig()
        config = configs.replace_paths(base, overrides)
        record = train_prior(
            args.out, config=config, resume=args.resume, work=args.work, dataset=args.dataset
        )
    except (configs.ConfigError, UsageError) as err:
        reason = err.reason if isinstance(err, configs.ConfigError) else str(err)
        print(f"train-prior: error: {options.name_flags(reason, list(overrides))}", file=sys.stderr)
        return 2
    except (ValueError, FileNotFoundError) as err:
        print(f"train-prior: error: {err}", file=sys.stderr)
        return 2
    print(json.dumps({k: record[k] for k in ("steps", "final_losses", "guidance_scale")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
