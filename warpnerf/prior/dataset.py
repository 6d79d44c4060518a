"""The prior's multi-view dataset: catalogue renders from the benchmark's training cameras.

A split is a folder of one uint8 npz shard per scene plus ``manifest.json``::

    <folder>/manifest.json          split name, seed, views per scene, resolution, prompts,
                                    scene ids, view words, shard files
    <folder>/scene_<k>_<id>.npz     images      [V, H, W, 3] uint8 (shaded RGB on white)
                                    scene_index [V] int16 (index into the manifest's scenes)
                                    view_index  [V] int8  (index into VIEW_WORDS)
                                    azimuth, elevation, distance, fovy  [V] float32

Sample i of a shard is labelled ``prompt_with_view(prompts[scene_index[i]],
VIEW_WORDS[view_index[i]])``, the view word being the benchmark's word of its camera.

Cameras of scene k are ``sample_training_cameras(V, generator)`` with the generator seeded
from (seed, split, k) (``camera_seed``), so a split is reproducible from its seed, two splits
with different names never share cameras, and each scene's cameras are independent of the
others and of the chunk size. Rendering runs ``chunk`` views at a time (memory stays
O(chunk), ~25 MB per 64 views at 64x64 with 2x2 supersampling) and a shard is written
atomically (temp + rename) once its scene is done, so an interrupted build resumes scene by
scene.

Default size: 4096 views per scene. The training box puts ~22% of cameras in "top" (el > 60),
~39% in "side" and ~19.5% each in "front" and "back", so 4096 views give every (scene, view
word) pair >= ~790 renders spread over its azimuth x elevation x distance x fovy cell (about
one view per 3 degrees of azimuth in the front sector at each of ~10 elevation bands) - enough
for the UNet to see every side of every object many times while a 10-scene split stays ~41 K
images (~500 MB as uint8 in memory, ~60 MB of compressed shards, ~2 minutes to render on
2 cores at ~500 views/s).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from warpnerf._checks import check_int
from warpnerf.cameras import Cameras, sample_training_cameras
from warpnerf.catalogue import VIEW_WORDS, Catalogue, load_catalogue, prompt_with_view
from warpnerf.ops.sdf_scene import render_scene

DEFAULT_VIEWS_PER_SCENE = 4096
DEFAULT_HELDOUT_VIEWS_PER_SCENE = 256
SPLIT_CODES = {"train": 0, "heldout": 1}
_CAMERA_FIELDS = ("azimuth", "elevation", "distance", "fovy")


@dataclass(frozen=True)
class MultiViewData:
    """A loaded split (all shards concatenated), numpy arrays as stored.

    Attributes:
        images: [N, H, W, 3] uint8.
        scene_index: [N] int16. view_index: [N] int8 (into ``VIEW_WORDS``).
        cameras: dict of [N] float32 arrays ``azimuth``, ``elevation``, ``distance``, ``fovy``.
        prompts: the scenes' catalogue prompts, indexed by ``scene_index``.
        scene_ids: the scenes' catalogue ids.
        manifest: the split's manifest.
    """

    images: np.ndarray
    scene_index: np.ndarray
    view_index: np.ndarray
    cameras: dict[str, np.ndarray]
    prompts: tuple[str, ...]
    scene_ids: tuple[str, ...]
    manifest: dict

    def __len__(self) -> int:
        return len(self.images)

    def label(self, i: int) -> str:
        """``"<prompt>, <view word> view"`` of sample ``i``."""
        return prompt_with_view(
            self.prompts[int(self.scene_index[i])], VIEW_WORDS[int(self.view_index[i])]
        )

    def label_index(self) -> np.ndarray:
        """[N] int64 ``scene_index * len(VIEW_WORDS) + view_index`` (one id per label)."""
        return self.scene_index.astype(np.int64) * len(VIEW_WORDS) + self.view_index


def camera_seed(seed: int, split: str, scene: int) -> int:
    """The 63-bit camera seed of one scene of one split (numpy SeedSequence mixing)."""
    state = np.random.SeedSequence([seed, SPLIT_CODES[split], scene]).generate_state(2, np.uint32)
    return int(state[0]) << 31 ^ int(state[1])


def view_indices(cameras: Cameras) -> np.ndarray:
    """[N] int8 index into ``VIEW_WORDS`` of each camera's view word."""
    return np.array([VIEW_WORDS.index(w) for w in cameras.view_words()], dtype=np.int8)


def render_views(scene, cameras: Cameras, resolution: int, chunk: int = 64) -> np.ndarray:
    """[N, H, W, 3] uint8 renders (2x2 supersampled, rounded), ``chunk`` cameras at a time."""
    out = np.empty((len(cameras), resolution, resolution, 3), dtype=np.uint8)
    for lo in range(0, len(cameras), chunk):
        rgb, _, _ = render_scene(scene, cameras[lo : lo + chunk], resolution)
        out[lo : lo + chunk] = (rgb * 255.0 + 0.5).clamp(0, 255).to(torch.uint8).numpy()
    return out


def build_split(
    folder: Path,
    *,
    split: str = "train",
    seed: int = 0,
    views_per_scene: int = DEFAULT_VIEWS_PER_SCENE,
    resolution: int = 64,
    chunk: int = 64,
    catalogue: Catalogue | None = None,
    progress: bool = True,
) -> dict:
    """Render one split into ``folder`` (module docstring: layout); returns its manifest.

    Shards already present from an interrupted build with the same manifest are kept.

    Raises:
        ValueError: unknown split, non-positive sizes, or a folder holding a different split.
    """
    if split not in SPLIT_CODES:
        raise ValueError(f"split must be one of {', '.join(SPLIT_CODES)}, got {split!r}")
    check_int("views_per_scene", views_per_scene, low=1)
    check_int("resolution", resolution, low=8)
    check_int("chunk", chunk, low=1)
    catalogue = load_catalogue() if catalogue is None else catalogue
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    manifest = {
        "split": split,
        "seed": seed,
        "views_per_scene": views_per_scene,
        "resolution": resolution,
        "prompts": list(catalogue.prompts),
        "scene_ids": list(catalogue.ids),
        "view_words": list(VIEW_WORDS),
        "shards": [f"scene_{k:02d}_{s.id}.npz" for k, s in enumerate(catalogue)],
    }
    _check_or_write_manifest(folder, manifest)
    total = views_per_scene * len(catalogue)
    bar = tqdm(total=total, desc=f"render {split}", unit="view", disable=not progress)
    for k, scene in enumerate(catalogue):
        path = folder / manifest["shards"][k]
        if not path.exists():
            g = torch.Generator().manual_seed(camera_seed(seed, split, k))
            cameras = sample_training_cameras(views_per_scene, g, resolution=resolution)
            arrays = {f: getattr(cameras, f).numpy().astype(np.float32) for f in _CAMERA_FIELDS}
            images = np.empty((views_per_scene, resolution, resolution, 3), dtype=np.uint8)
            for lo in range(0, views_per_scene, chunk):
                images[lo : lo + chunk] = render_views(scene, cameras[lo : lo + chunk], resolution)
                bar.update(min(chunk, views_per_scene - lo))
            _save_npz(
                path,
                images=images,
                scene_index=np.full(views_per_scene, k, dtype=np.int16),
                view_index=view_indices(cameras),
                **arrays,
            )
        else:
            bar.update(views_per_scene)
    bar.close()
    (folder / "complete").write_text("ok\n")
    return manifest


def load_split(folder: Path) -> MultiViewData:
    """Load a split written by ``build_split`` (all shards, concatenated in scene order)."""
    folder = Path(folder)
    if not (folder / "complete").exists():
        raise FileNotFoundError(f"{folder}: no complete dataset split here (build it first)")
    manifest = json.loads((folder / "manifest.json").read_text())
    shards = [np.load(folder / name) for name in manifest["shards"]]
    joined = {key: np.concatenate([s[key] for s in shards]) for key in shards[0].files}
    return MultiViewData(
        images=joined["images"],
        scene_index=joined["scene_index"],
        view_index=joined["view_index"],
        cameras={f: joined[f] for f in _CAMERA_FIELDS},
        prompts=tuple(manifest["prompts"]),
        scene_ids=tuple(manifest["scene_ids"]),
        manifest=manifest,
    )


def _check_or_write_manifest(folder: Path, manifest: dict) -> None:
    path = folder / "manifest.json"
    if path.exists():
        old = json.loads(path.read_text())
        if old != manifest:
            raise ValueError(
                f"{folder} holds a different dataset split (manifest differs); "
                "use another folder or delete it"
            )
        return
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(manifest, indent=2) + "\n")
    os.replace(tmp, path)


def _save_npz(path: Path, **arrays: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)
