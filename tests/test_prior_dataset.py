"""The prior's multi-view dataset: labels, cameras, reproducibility, storage, resumption."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from warpnerf.cameras import TRAINING_RANGES, Cameras
from warpnerf.catalogue import VIEW_WORDS, load_catalogue, prompt_with_view, view_word
from warpnerf.ops.sdf_scene import render_scene
from warpnerf.prior.dataset import build_split, camera_seed, load_split

VIEWS = 12


@pytest.fixture(scope="module")
def split_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("prior_dataset") / "train"
    build_split(folder, seed=3, views_per_scene=VIEWS, progress=False)
    return folder


def test_layout_and_uint8_storage(split_dir):
    data = load_split(split_dir)
    n_scenes = len(load_catalogue())
    assert len(data) == VIEWS * n_scenes
    assert data.images.dtype == np.uint8 and data.images.shape == (len(data), 64, 64, 3)
    assert data.scene_index.dtype == np.int16 and data.view_index.dtype == np.int8
    assert np.array_equal(np.bincount(data.scene_index), [VIEWS] * n_scenes)
    for values in data.cameras.values():
        assert values.dtype == np.float32 and values.shape == (len(data),)
    # White background in every corner, and an object (non-white pixels) in every image.
    assert (data.images[:, 0, 0] == 255).all()
    assert ((data.images < 250).any(-1).sum((1, 2)) > 20).all()
    manifest = json.loads((split_dir / "manifest.json").read_text())
    assert manifest["seed"] == 3 and manifest["views_per_scene"] == VIEWS


def test_cameras_come_from_the_training_distribution(split_dir):
    cams = load_split(split_dir).cameras
    boxes = {
        "azimuth": TRAINING_RANGES.azimuth,
        "elevation": TRAINING_RANGES.elevation,
        "distance": TRAINING_RANGES.distance,
        "fovy": TRAINING_RANGES.fovy,
    }
    for name, (low, high) in boxes.items():
        assert cams[name].min() >= low and cams[name].max() <= high, name
    # 120 uniform azimuths over 360 degrees: every 90-degree quarter holds some.
    quarters = np.floor((cams["azimuth"] + 180.0) / 90.0)
    assert set(quarters.tolist()) == {0.0, 1.0, 2.0, 3.0}


def test_labels_match_the_cameras_view_words(split_dir):
    data = load_split(split_dir)
    cams = data.cameras
    for i in range(len(data)):
        word = view_word(cams["azimuth"][i], cams["elevation"][i])
        assert VIEW_WORDS[data.view_index[i]] == word
        assert data.label(i) == prompt_with_view(data.prompts[data.scene_index[i]], word)
    assert data.label(0).endswith(" view") and ", " in data.label(0)
    labels = data.label_index()
    assert np.array_equal(labels // len(VIEW_WORDS), data.scene_index)
    assert np.array_equal(labels % len(VIEW_WORDS), data.view_index)


def test_images_are_the_ground_truth_renders_of_their_cameras(split_dir):
    data = load_split(split_dir)
    catalogue = load_catalogue()
    pick = np.array([0, VIEWS * 6 + 5, len(data) - 1])  # three scenes
    for i in pick:
        cams = Cameras(*(torch.tensor(data.cameras[f][i : i + 1]) for f in data.cameras))
        scene = catalogue.scenes[data.scene_index[i]]
        rgb, _, _ = render_scene(scene, cams, 64)
        expected = (rgb[0] * 255.0).numpy()
        # uint8 storage rounds to the nearest level: at most half a level off.
        assert np.abs(data.images[i].astype(np.float64) - expected).max() <= 0.5 + 1e-3


def test_reproducible_from_the_seed_and_splits_differ(split_dir, tmp_path):
    again = tmp_path / "again"
    build_split(again, seed=3, views_per_scene=VIEWS, progress=False)
    a, b = load_split(split_dir), load_split(again)
    assert np.array_equal(a.images, b.images)
    for name in a.cameras:
        assert np.array_equal(a.cameras[name], b.cameras[name])
    other = tmp_path / "heldout"
    build_split(other, split="heldout", seed=3, views_per_scene=VIEWS, progress=False)
    c = load_split(other)
    assert not np.isin(c.cameras["azimuth"], a.cameras["azimuth"]).any()
    assert camera_seed(3, "train", 0) != camera_seed(4, "train", 0)
    assert camera_seed(3, "train", 0) != camera_seed(3, "train", 1)


def test_interrupted_build_resumes_and_foreign_folder_is_refused(split_dir, tmp_path):
    folder = tmp_path / "partial"
    build_split(folder, seed=3, views_per_scene=VIEWS, progress=False)
    shard = sorted(folder.glob("scene_*.npz"))[4]
    shard.unlink()
    (folder / "complete").unlink()
    with pytest.raises(FileNotFoundError, match="no complete dataset"):
        load_split(folder)
    build_split(folder, seed=3, views_per_scene=VIEWS, progress=False)
    assert np.array_equal(load_split(folder).images, load_split(split_dir).images)
    with pytest.raises(ValueError, match="different dataset split"):
        build_split(folder, seed=4, views_per_scene=VIEWS, progress=False)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="split must be one of"):
        build_split(tmp_path, split="test", progress=False)
    with pytest.raises(ValueError, match="views_per_scene"):
        build_split(tmp_path, views_per_scene=0, progress=False)
