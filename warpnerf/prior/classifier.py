"""A scene + view-word classifier trained on ground-truth renders: the prior's quality gate.

``train_classifier`` renders every catalogue scene from the benchmark's training cameras with its
own seed (``CLASSIFIER_SEED``; the prior's dataset has another, so none of these renders is the
prior's data), trains a small CNN on 64x64 RGB to predict the scene and the camera pose (bins
whose edges lie on the view-word boundaries, so the word is read off the pose posterior) and
measures it on held-out renders drawn with another seed. View words are ambiguous three ways:

- near a boundary of the rule (|az| = 45 or 135, el = 60) the word is a coin flip:
  ``view_accuracy_away`` counts renders at least ``margin`` degrees from every boundary;
- z-symmetric scenes (``"symmetric": true``) look alike from front, side and back: only top vs
  not top counts; the castle is four-fold symmetric but for its door: side = back
  (``MERGED_VIEWS``). ``view_groups`` holds these rules; every view accuracy applies them.

``evaluate_samples(prior, ...)`` classifies DDIM + CFG samples of every (prompt, view word) cell;
the issue's gate is scene >= 0.9 and view >= 0.8 in every cell at guidance >= 5. Each cell also
reports ``area_ratio``, the samples' object area over that of ground-truth renders with the same
view word (``object_area``): not part of the gate, but what score distillation inherits (the
first shipped prior drew its cubes 1.28x and its cylinders 1.22x too large).
"""

from __future__ import annotations

import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from warpnerf._checks import check_float, check_int, check_tensor
from warpnerf.catalogue import VIEW_WORDS, load_catalogue, prompt_with_view

#: Seed of the classifier's renders (the prior's dataset uses its own seed).
CLASSIFIER_SEED = 7_100_003
RESOLUTION = 64
AZ_BINS, EL_BINS, TOP_BIN = 24, 9, 7  # elevation bins 7 and 8 cover (60, 80]: "top"
#: View words that no image can tell apart beyond the ``symmetric`` flag: the castle is
#: four-fold symmetric but for its front door, so a back view is a side view turned by 90 deg.
MERGED_VIEWS = {"castle": ("side", "back")}


def view_groups(scene_id: str, symmetric: bool) -> tuple[int, ...]:
    """Group of each of ``VIEW_WORDS`` for a scene: a z-symmetric scene merges front, side and
    back; ``MERGED_VIEWS`` merges more; otherwise every word is its own group."""
    if symmetric:
        return tuple(1 if w == "top" else 0 for w in VIEW_WORDS)
    merged = MERGED_VIEWS.get(scene_id, ())
    return tuple(
        VIEW_WORDS.index(merged[0]) if w in merged else i for i, w in enumerate(VIEW_WORDS)
    )


def boundary_distance(azimuth: torch.Tensor, elevation: torch.Tensor) -> torch.Tensor:
    """Degrees from the camera to the nearest boundary of the view-word rule."""
    az = (azimuth.double() + 180.0) % 360.0 - 180.0
    to_az = torch.minimum((az.abs() - 45.0).abs(), (az.abs() - 135.0).abs())
    el = elevation.double()
    return torch.where(el > 60.0, el - 60.0, torch.minimum(60.0 - el, to_az))


@dataclass
class LabelledRenders:
    """Ground-truth renders with labels: images uint8 [N, 64, 64, 3], scene / view [N] long
    (indices into the catalogue's ids and ``VIEW_WORDS``), azimuth / elevation [N] degrees."""

    images: torch.Tensor
    scene: torch.Tensor
    view: torch.Tensor
    azimuth: torch.Tensor
    elevation: torch.Tensor


def render_labelled(n_per_scene: int, seed: int, resolution: int = RESOLUTION) -> LabelledRenders:
    """``n_per_scene`` renders of every catalogue scene from the training camera distribution.

    Cameras come from one ``torch.Generator().manual_seed(seed)``, scene by scene in catalogue
    order, so a seed reproduces the set.
    """
    from warpnerf.cameras import sample_training_cameras
    from warpnerf.ops.sdf_scene import render_scene

    check_int("n_per_scene", n_per_scene, low=1)
    generator = torch.Generator().manual_seed(check_int("seed", seed, low=0))
    parts = {k: [] for k in ("images", "scene", "view", "azimuth", "elevation")}
    for k, scene in enumerate(load_catalogue()):
        cams = sample_training_cameras(n_per_scene, generator, resolution=resolution)
        rgb = render_scene(scene, cams, resolution)[0]
        parts["images"].append((rgb * 255.0).round().to(torch.uint8))
        parts["scene"].append(torch.full((n_per_scene,), k, dtype=torch.long))
        parts["view"].append(torch.tensor([VIEW_WORDS.index(w) for w in cams.view_words()]))
        parts["azimuth"].append(cams.azimuth.double())
        parts["elevation"].append(cams.elevation.double())
    return LabelledRenders(**{k: torch.cat(v) for k, v in parts.items()})


class SceneViewClassifier(nn.Module):
    """A small CNN: 64x64 RGB -> scene logits and a camera pose posterior, hence a view word.

    A stride-1 3x3 stem and four stride-2 3x3 convolutions (widths w, w, 2w, 3w, 4w; BatchNorm,
    SiLU), a flattened 4x4 map (so the heads see where things are), a hidden layer of 128 and
    three linear heads: scene, azimuth in ``AZ_BINS`` bins of 15 degrees, elevation in
    ``EL_BINS`` bins of 10 degrees from -10. Bin edges fall on the view-word boundaries, so the
    word posterior is a sum of bins: P(top) = P(el > 60), P(front) = (1 - P(top)) P(|az| < 45),
    etc. (fine pose bins train better than four coarse words). Runs channels-last (2-4x faster
    convolutions on this CPU).

    Attributes:
        scene_ids: catalogue ids in logit order. groups: per scene, the group of each view word.
        metrics: the held-out numbers ``fit_classifier`` measured (saved with the weights).
    """

    def __init__(self, scene_ids: Sequence[str], groups: Sequence[Sequence[int]], width: int = 16):
        super().__init__()
        self.scene_ids, self.groups = list(scene_ids), [list(map(int, g)) for g in groups]
        if len(self.groups) != len(self.scene_ids) or any(len(g) != 4 for g in self.groups):
            raise ValueError("groups must hold 4 view-word groups per scene")
        self.width, self.metrics = width, {}
        layers, c_in = [nn.Conv2d(3, width, 3, 1, 1), nn.BatchNorm2d(width), nn.SiLU()], width
        for c_out in (width, 2 * width, 3 * width, 4 * width):
            layers += [nn.Conv2d(c_in, c_out, 3, 2, 1), nn.BatchNorm2d(c_out), nn.SiLU()]
            c_in = c_out
        self.features = nn.Sequential(*layers, nn.Flatten())
        self.hidden = nn.Sequential(nn.Linear(c_in * 16, 128), nn.SiLU(), nn.Dropout(0.2))
        self.heads = nn.Linear(128, len(self.scene_ids) + AZ_BINS + EL_BINS)
        self.to(memory_format=torch.channels_last)
        centres = -180.0 + 15.0 * torch.arange(AZ_BINS) + 7.5
        words = torch.where(centres.abs() < 45, 0, torch.where(centres.abs() > 135, 2, 1))
        self.register_buffer("az_word", F.one_hot(words, 3).float(), persistent=False)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """images [N, 3, 64, 64] in [-1, 1] -> logits: scene [N, S], azimuth bins [N, 24],
        elevation bins [N, 9]."""
        h = self.hidden(self.features(images.contiguous(memory_format=torch.channels_last)))
        return self.heads(h).split([len(self.scene_ids), AZ_BINS, EL_BINS], dim=1)

    def view_probabilities(self, az_logits: torch.Tensor, el_logits: torch.Tensor):
        """[N, 4] posterior of ``VIEW_WORDS`` from the pose bins."""
        p_top = el_logits.softmax(1)[:, TOP_BIN:].sum(1, keepdim=True)
        return torch.cat([(1 - p_top) * (az_logits.softmax(1) @ self.az_word), p_top], 1)

    @torch.no_grad()
    def predict(self, rgb: torch.Tensor, batch_size: int = 256):
        """rgb [N, H, W, 3] (float in [0, 1] or uint8; resized to 64x64 if needed) ->
        (scene index [N], view-word index [N]) long tensors on the CPU (eval mode)."""
        check_tensor("rgb", rgb, shape=(None, None, None, 3))
        self.eval()
        scenes, views = [], []
        for lo in range(0, rgb.shape[0], batch_size):
            s, az, el = self(_to_input(rgb[lo : lo + batch_size].cpu()))
            scenes.append(s.argmax(1))
            views.append(self.view_probabilities(az, el).argmax(1))
        return torch.cat(scenes), torch.cat(views)

    def view_correct(self, scene: torch.Tensor, true_view: torch.Tensor, pred_view: torch.Tensor):
        """[N] bool: the predicted view word is in the true word's group (``view_groups``)."""
        groups = torch.tensor(self.groups)  # [S, 4]
        return groups[scene, true_view] == groups[scene, pred_view]


def pose_bins(azimuth: torch.Tensor, elevation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Azimuth bin (15 degrees from -180) and elevation bin (10 degrees from -10), long [N]."""
    az = (azimuth.double() + 180.0) % 360.0
    el = elevation.double() + 10.0
    az_bin = (az / 15.0).floor().long().clamp(0, AZ_BINS - 1)
    return az_bin, (el / 10.0).floor().long().clamp(0, EL_BINS - 1)


def _to_input(rgb: torch.Tensor) -> torch.Tensor:
    x = rgb.float() / 255.0 if rgb.dtype == torch.uint8 else rgb.float()
    x = x.permute(0, 3, 1, 2)
    if tuple(x.shape[2:]) != (RESOLUTION, RESOLUTION):
        x = F.interpolate(x, size=(RESOLUTION, RESOLUTION), mode="bilinear", antialias=True)
    return x * 2.0 - 1.0


def _augment(x: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Shift by up to 2 pixels (white fill), sometimes blur, jitter brightness, add noise."""
    n = x.shape[0]
    padded = F.pad(x, (2, 2, 2, 2), value=1.0)
    shifts = torch.randint(0, 5, (n, 2), generator=generator).tolist()
    x = torch.stack([padded[i, :, a : a + 64, b : b + 64] for i, (a, b) in enumerate(shifts)])
    if float(torch.rand((), generator=generator)) < 0.5:
        sigma = 0.3 + 0.7 * float(torch.rand((), generator=generator))
        k = torch.exp(-(torch.arange(-1.0, 2.0) ** 2) / (2 * sigma**2))
        k = (k[:, None] * k[None, :] / k.sum() ** 2).expand(3, 1, 3, 3)
        x = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), k, groups=3)
    x = x * (0.93 + 0.14 * torch.rand(n, 1, 1, 1, generator=generator))
    return x + 0.03 * torch.randn(x.shape, generator=generator)


def evaluate_renders(model: SceneViewClassifier, data: LabelledRenders, margin: float = 5.0):
    """Held-out accuracy: scene, view (grouped), view away from boundaries, per scene."""
    scene, view = model.predict(data.images)
    scene_ok = scene == data.scene
    view_ok = model.view_correct(data.scene, data.view, view)
    away = boundary_distance(data.azimuth, data.elevation) >= margin
    asym = torch.tensor([len(set(g)) == 4 for g in model.groups])[data.scene]
    every = torch.ones_like(away)
    per_scene = {
        sid: {
            "scene": _rate(scene_ok, data.scene == k),
            "view": _rate(view_ok, data.scene == k),
            "view_away": _rate(view_ok, (data.scene == k) & away),
            "view_by_word": {
                w: _rate(view_ok, (data.scene == k) & (data.view == j))
                for j, w in enumerate(VIEW_WORDS)
            },
        }
        for k, sid in enumerate(model.scene_ids)
    }
    return {
        "n": int(data.scene.numel()),
        "margin_deg": margin,
        "scene_accuracy": _rate(scene_ok, every),
        "view_accuracy": _rate(view_ok, every),
        "view_accuracy_away": _rate(view_ok, away),
        "view_accuracy_four_words": _rate(view_ok, asym),
        "view_accuracy_four_words_away": _rate(view_ok, asym & away),
        "per_scene": per_scene,
    }


#: A pixel is object when some channel is this far from the white background.
AREA_THRESHOLD = 0.15


def object_mask(rgb: torch.Tensor) -> torch.Tensor:
    """[N, H, W] bool: the pixels of ``rgb`` [N, H, W, 3] (in [0, 1]) that are not background
    white (some channel below ``1 - AREA_THRESHOLD``)."""
    return (1.0 - rgb.float()).abs().amax(-1) > AREA_THRESHOLD


def object_area(rgb: torch.Tensor) -> float:
    """Mean fraction of pixels of ``rgb`` [N, H, W, 3] that are not background white."""
    return float(object_mask(rgb).float().mean())


def image_areas(rgb: torch.Tensor) -> torch.Tensor:
    """[N] ``object_area`` of each image of ``rgb`` [N, H, W, 3] on its own."""
    return object_mask(rgb).float().mean((1, 2))


def ground_truth_area(scene, view: str, n: int = 32, seed: int = CLASSIFIER_SEED + 2) -> float:
    """``object_area`` of ``n`` renders of ``scene`` from training cameras whose view word is
    ``view`` (drawn from the benchmark's box with ``seed``, kept in order until ``n``)."""
    from warpnerf.cameras import Cameras, sample_training_cameras
    from warpnerf.ops.sdf_scene import render_scene

    generator = torch.Generator().manual_seed(seed)
    parts: list[Cameras] = []
    while sum(len(c) for c in parts) < n:
        cams = sample_training_cameras(256, generator, resolution=RESOLUTION)
        index = torch.tensor([i for i, w in enumerate(cams.view_words()) if w == view])
        if len(index):
            parts.append(cams[index])
    fields = ("azimuth", "elevation", "distance", "fovy")
    chosen = Cameras(*(torch.cat([getattr(c, f) for c in parts])[:n] for f in fields))
    return object_area(render_scene(scene, chosen, RESOLUTION)[0])


def _rate(ok: torch.Tensor, mask: torch.Tensor) -> float | None:
    """Fraction of ``ok`` where ``mask``; None where the mask is empty."""
    return float(ok[mask].float().mean()) if bool(mask.any()) else None


def train_classifier(
    n_per_scene: int = 1500,
    n_heldout: int = 200,
    epochs: int = 15,
    seed: int = CLASSIFIER_SEED,
    batch_size: int = 128,
    lr: float = 3e-3,
    width: int = 16,
    out: str | Path | None = None,
    progress: bool = False,
) -> SceneViewClassifier:
    """Render ``n_per_scene`` training and ``n_heldout`` held-out views per scene (seeds ``seed``
    and ``seed + 1``), ``fit_classifier`` (other arguments), save to ``out`` unless None.
    ``.metrics`` of the result also holds ``render_seconds``.

    The defaults took 10 minutes on one core (2 min rendering, 8 min training) and reach 0.98
    view accuracy on held-out ground truth (0.999 away from the word boundaries), every cell
    >= 0.94 but the blue jay's top view (0.80, at the el = 60 boundary). The first defaults (400
    views, 25 epochs) read the castle's front, told only by its door, right in 0.65 of
    ground-truth renders: an instrument too weak to judge a prior by."""
    start = time.perf_counter()
    train = render_labelled(n_per_scene, seed)
    heldout = render_labelled(check_int("n_heldout", n_heldout, low=1), seed + 1)
    render_seconds = time.perf_counter() - start
    model = fit_classifier(train, heldout, epochs, seed, batch_size, lr, width, progress)
    model.metrics["render_seconds"] = render_seconds
    if out is not None:
        save_classifier(model, out)
    return model


def fit_classifier(
    train: LabelledRenders,
    heldout: LabelledRenders,
    epochs: int = 25,
    seed: int = CLASSIFIER_SEED,
    batch_size: int = 128,
    lr: float = 3e-3,
    width: int = 16,
    progress: bool = False,
) -> SceneViewClassifier:
    """Train on ``train`` (``_augment``-ed random batches, AdamW, one-cycle cosine learning rate,
    cross-entropy of scene + azimuth bin + elevation bin) and measure on ``heldout``. Returns the
    classifier in eval mode; ``.metrics`` = ``evaluate_renders(heldout)`` + ``train_seconds``,
    ``n_train``, ``epochs``, ``seed``, ``final_loss``."""
    from tqdm import tqdm

    check_int("epochs", epochs, low=1)
    check_int("batch_size", batch_size, low=1)
    lr = check_float("lr", lr, positive=True)
    start = time.perf_counter()
    catalogue = load_catalogue()
    torch.manual_seed(seed)
    groups = [view_groups(s.id, s.symmetric) for s in catalogue]
    model = SceneViewClassifier(catalogue.ids, groups, width)
    generator = torch.Generator().manual_seed(seed)
    n = train.scene.numel()
    az_bin, el_bin = pose_bins(train.azimuth, train.elevation)
    steps = epochs * max(1, n // batch_size)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    model.train()
    for _ in tqdm(range(steps), desc="classifier", disable=not progress):
        idx = torch.randint(0, n, (batch_size,), generator=generator)
        x = _augment(train.images[idx].float().permute(0, 3, 1, 2) / 255.0, generator)
        scene_logits, az_logits, el_logits = model(x * 2.0 - 1.0)
        loss = F.cross_entropy(scene_logits, train.scene[idx])
        loss = loss + F.cross_entropy(az_logits, az_bin[idx])
        loss = loss + F.cross_entropy(el_logits, el_bin[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    model.eval()
    model.metrics = evaluate_renders(model, heldout)
    model.metrics.update(
        train_seconds=time.perf_counter() - start,
        n_train=n,
        epochs=epochs,
        seed=seed,
        final_loss=loss.item(),
    )
    return model


def save_classifier(model: SceneViewClassifier, path: str | Path) -> Path:
    """Write weights + config + metrics to ``path`` (a ``.pt``; temp file + rename)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    config = {"scene_ids": model.scene_ids, "groups": model.groups, "width": model.width}
    torch.save({"config": config, "metrics": model.metrics, "state": model.state_dict()}, tmp)
    tmp.replace(path)
    return path


def load_classifier(path: str | Path) -> SceneViewClassifier:
    """Read a classifier written by ``save_classifier`` (eval mode)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"classifier file {path} does not exist")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    model = SceneViewClassifier(**blob["config"])
    model.load_state_dict(blob["state"])
    model.metrics = blob["metrics"]
    return model.eval()


def evaluate_samples(
    prior,
    guidance: float | None = None,
    n_per_cell: int = 16,
    seed: int = 0,
    *,
    classifier: SceneViewClassifier | str | Path | None = None,
    steps: int = 50,
    prompts: Sequence[str] | None = None,
    views: Sequence[str] = VIEW_WORDS,
) -> dict:
    """The prior's quality gate: classify DDIM samples of every (prompt, view word) cell.

    Args:
        prior: any prior (``warpnerf.prior.interface.load_prior()`` for the embedded one).
        guidance: CFG scale (None: the prior's ``guidance_scale``); the gate asks for >= 5.
        n_per_cell: samples per cell. seed: sampling seed. steps: DDIM steps.
        classifier: a classifier, a path to one, or None to train one (a few minutes).
        prompts: catalogue prompts (default all). views: view words (default all four).

    Returns:
        {"cells": [{prompt, scene, view, n, scene_accuracy, view_accuracy, gt_view_accuracy (the
        classifier on held-out ground truth of the cell: a perfect prior's score), area_ratio
        (module docstring)}], min_ / mean_
        scene_accuracy / view_accuracy, "passes" (every cell scene >= 0.9, view >= 0.8),
        "passes_relative" (view >= min(0.8, 0.9 gt_view_accuracy)), the arguments, and
        "classifier_metrics"}.
    """
    from warpnerf.prior.sample import sample_prompts

    check_int("n_per_cell", n_per_cell, low=1)
    if classifier is None:
        classifier = train_classifier()
    elif not isinstance(classifier, SceneViewClassifier):
        classifier = load_classifier(classifier)
    catalogue = load_catalogue()
    prompts = list(catalogue.prompts if prompts is None else prompts)
    guidance = prior.guidance_scale if guidance is None else guidance
    cells = []
    for prompt in prompts:
        scene = catalogue.by_prompt(prompt)
        if scene is None or scene.id not in classifier.scene_ids:
            raise ValueError(f"prompt {prompt!r} is not a scene the classifier knows")
        k = classifier.scene_ids.index(scene.id)
        texts = [prompt_with_view(prompt, v) for v in views for _ in range(n_per_cell)]
        images = sample_prompts(prior, texts, seed, guidance, steps)
        pred_scene, pred_view = classifier.predict(images)
        true_view = torch.tensor([VIEW_WORDS.index(v) for v in views]).repeat_interleave(n_per_cell)
        scene_ok = pred_scene == k
        view_ok = classifier.view_correct(torch.full_like(pred_view, k), true_view, pred_view)
        by_word = classifier.metrics.get("per_scene", {}).get(scene.id, {}).get("view_by_word", {})
        for j, view in enumerate(views):
            sl = slice(j * n_per_cell, (j + 1) * n_per_cell)
            truth = ground_truth_area(scene, view)
            cells.append(
                {
                    "prompt": prompt,
                    "scene": scene.id,
                    "view": view,
                    "n": n_per_cell,
                    "scene_accuracy": float(scene_ok[sl].float().mean()),
                    "view_accuracy": float(view_ok[sl].float().mean()),
                    "gt_view_accuracy": by_word.get(view),
                    "area_ratio": object_area(images[sl]) / truth if truth > 0 else None,
                }
            )
    scene_acc, view_acc, ceiling = (
        np.array([c[key] if c[key] is not None else 1.0 for c in cells])
        for key in ("scene_accuracy", "view_accuracy", "gt_view_accuracy")
    )
    scene_ok = bool((scene_acc >= 0.9).all())
    return {
        "cells": cells,
        "min_scene_accuracy": float(scene_acc.min()),
        "min_view_accuracy": float(view_acc.min()),
        "mean_scene_accuracy": float(scene_acc.mean()),
        "mean_view_accuracy": float(view_acc.mean()),
        "passes": scene_ok and bool((view_acc >= 0.8).all()),
        "passes_relative": scene_ok and bool((view_acc >= np.minimum(0.8, 0.9 * ceiling)).all()),
        **{"guidance": float(guidance), "steps": steps, "seed": seed, "n_per_cell": n_per_cell},
        "classifier_metrics": classifier.metrics,
    }


def gate_command(
    out: str | Path,
    *,
    prior_path: str | Path | None = None,
    classifier: str | Path | None = None,
    guidance: float | None = None,
    n_per_cell: int = 16,
    seed: int = 0,
    steps: int = 50,
) -> dict:
    """``warpnerf prior gate``: ``evaluate_samples`` of a prior, written to the JSON ``out``.

    ``classifier``: a classifier file to reuse, or the path to save a freshly trained one to
    (trained when the file does not exist); None trains one and keeps it nowhere. Every argument
    is checked, and ``out`` must not exist, before any work starts.
    """
    from warpnerf.prior.interface import load_prior

    out = Path(out)
    if out.exists():
        raise ValueError(f"--out {out} exists; choose another file (nothing was overwritten)")
    if out.suffix != ".json":
        raise ValueError(f"--out must be a .json file, got {out}")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"--out's folder {out.parent} does not exist")
    check_int("n_per_cell", n_per_cell, low=1)
    check_int("steps", steps, low=1)
    if guidance is not None:
        check_float("guidance", guidance, low=0.0)
    prior = load_prior(prior_path)
    model = None
    if classifier is not None and Path(classifier).is_file():
        model = load_classifier(classifier)
    elif classifier is not None and not Path(classifier).parent.is_dir():
        raise FileNotFoundError(f"--classifier's folder {Path(classifier).parent} does not exist")
    if model is None:
        model = train_classifier(out=classifier, progress=True)
    start = time.perf_counter()
    result = evaluate_samples(prior, guidance, n_per_cell, seed, classifier=model, steps=steps)
    result["seconds"] = time.perf_counter() - start
    result["prior"] = str(prior_path) if prior_path is not None else "embedded"
    tmp = out.with_name(f".{out.name}.tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    tmp.replace(out)
    return result


def gate_lines(result: dict) -> list[str]:
    """The gate's verdict, every cell below it, and the cells whose samples' object area is more
    than 15% off the ground truth's, as lines to print."""
    cells = result["cells"]
    view_ok = sum(c["view_accuracy"] >= 0.8 for c in cells)
    scene_ok = sum(c["scene_accuracy"] >= 0.9 for c in cells)
    lines = [
        f"gate {'passes' if result['passes'] else 'fails'} at guidance {result['guidance']:g}: "
        f"scene >= 0.9 in {scene_ok}/{len(cells)} cells, view >= 0.8 in {view_ok}/{len(cells)} "
        f"(mean view {result['mean_view_accuracy']:.3f})"
    ]
    for c in cells:
        if c["view_accuracy"] < 0.8 or c["scene_accuracy"] < 0.9:
            gt = c["gt_view_accuracy"]
            lines.append(
                f"  {c['prompt']}, {c['view']} view: scene {c['scene_accuracy']:.2f}, view "
                f"{c['view_accuracy']:.2f} (ground truth {'-' if gt is None else f'{gt:.2f}'})"
            )
    ratios = [c["area_ratio"] for c in cells if c.get("area_ratio") is not None]
    if ratios:
        off = [
            c for c in cells if c.get("area_ratio") is not None and abs(c["area_ratio"] - 1) > 0.15
        ]
        lines.append(
            f"object area of the samples / ground truth: median {float(np.median(ratios)):.2f}, "
            f"{min(ratios):.2f}-{max(ratios):.2f}; beyond 15% in {len(off)}/{len(ratios)} cells"
            + "".join(f"\n  {c['prompt']}, {c['view']} view: {c['area_ratio']:.2f}x" for c in off)
        )
    return lines
