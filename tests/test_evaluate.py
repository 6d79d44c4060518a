"""Evaluation protocol: ground truth scored against itself, known-wrong predictions with
analytic scores, the disk dilation by hand, PSNR against numpy, the Janus rule, bad inputs."""

import json
import math

import numpy as np
import pytest
import torch

from warpnerf.cameras import EVALUATION_AZIMUTHS, Cameras, evaluation_cameras
from warpnerf.catalogue import load_catalogue
from warpnerf.evaluate import GroundTruth, dilate_mask, failure, ground_truth, score_views
from warpnerf.ops.sdf_scene import render_scene

CATALOGUE = load_catalogue()
FROG = CATALOGUE.scene("frog")  # "symmetric": false
SPHERE = CATALOGUE.scene("sphere")  # "symmetric": true


@pytest.fixture(scope="module")
def frog_gt() -> GroundTruth:
    return ground_truth(FROG)


@pytest.fixture(scope="module")
def sphere_gt() -> GroundTruth:
    return ground_truth(SPHERE)


def test_ground_truth_is_render_scene_at_the_evaluation_cameras(frog_gt):
    assert not FROG.symmetric and SPHERE.symmetric
    assert frog_gt.rgb.shape == (8, 64, 64, 3) and frog_gt.opacity.shape == (8, 64, 64)
    assert frog_gt.cameras.azimuth.tolist() == list(EVALUATION_AZIMUTHS)
    rgb, opacity, albedo = render_scene(FROG, evaluation_cameras()[2:4])
    torch.testing.assert_close(frog_gt.rgb[2:4], rgb, atol=0, rtol=0)
    torch.testing.assert_close(frog_gt.opacity[2:4], opacity, atol=0, rtol=0)
    torch.testing.assert_close(frog_gt.albedo[2:4], albedo, atol=0, rtol=0)
    small = ground_truth(FROG, Cameras([0.0, 180.0], 15.0, 2.3, 45.0), resolution=8)
    assert small.opacity.shape == (2, 8, 8) and small.cameras.resolution == 8


def test_ground_truth_scores_perfectly_against_itself(frog_gt):
    m = score_views(FROG, frog_gt.rgb, frog_gt.opacity, frog_gt.albedo, gt=frog_gt)
    assert m["iou"] == 1.0 and m["psnr"] == pytest.approx(100.0, abs=1e-9)
    assert m["floater"] == 0.0 and m["janus"] == 0.0 and m["albedo_error"] == 0.0
    assert m["saturation"] is not None
    assert m["per_view"]["azimuth"] == list(EVALUATION_AZIMUTHS)
    assert m["per_view"]["janus"] == [None, None, None, 0.0, 0.0, 0.0, None, None]
    assert json.loads(json.dumps(m)) == m
    assert not failure(m)


def test_front_shown_from_behind_scores_janus_one(frog_gt):
    # view k shows the ground truth of view k + 4, i.e. of azimuth az_k + 180
    rgb, opacity = frog_gt.rgb.roll(-4, 0), frog_gt.opacity.roll(-4, 0)
    m = score_views(FROG, rgb, opacity, gt=frog_gt)
    assert m["janus"] == 1.0
    assert m["per_view"]["janus"] == [None, None, None, 1.0, 1.0, 1.0, None, None]
    assert m["albedo_error"] is None and m["per_view"]["albedo_error"] == [None] * 8
    assert m["psnr"] < 30.0  # the frog's back and front do differ


def test_a_view_halfway_between_front_and_back_is_not_janus(frog_gt):
    # float64 midpoints of float32 images are exact: equal MSE to both, a tie counts as 0
    halfway = (frog_gt.rgb.double() + frog_gt.rgb.roll(4, 0).double()) / 2
    m = score_views(FROG, halfway, frog_gt.opacity, gt=frog_gt)
    assert m["janus"] == 0.0
    nudged = (halfway * 0.999 + frog_gt.rgb.roll(4, 0).double() * 0.001).clamp(0, 1)
    assert score_views(FROG, nudged, frog_gt.opacity, gt=frog_gt)["janus"] == 1.0


def test_symmetric_scene_has_no_janus_score(sphere_gt):
    m = score_views(SPHERE, sphere_gt.rgb.roll(4, 0), sphere_gt.opacity, gt=sphere_gt)
    assert m["janus"] is None and m["per_view"]["janus"] == [None] * 8
    assert m["iou"] == 1.0


def test_empty_prediction_scores_iou_zero_and_no_floaters(frog_gt):
    opacity = torch.zeros(8, 64, 64)
    m = score_views(FROG, torch.ones(8, 64, 64, 3), opacity, gt=frog_gt)
    assert m["iou"] == 0.0 and m["floater"] == 0.0
    assert failure(m) and failure(m, threshold=1e-6) and not failure(m, threshold=0.0)


def test_all_opaque_prediction(frog_gt):
    m = score_views(FROG, frog_gt.rgb, torch.ones(8, 64, 64), gt=frog_gt)
    area = (frog_gt.opacity > 0.5).double().mean(dim=(1, 2))
    np.testing.assert_allclose(m["per_view"]["iou"], area.numpy(), rtol=1e-12)
    assert m["floater"] == 1.0


def test_floater_uses_the_euclidean_disk_of_radius_two():
    # one ground-truth pixel at (4, 4) of a 9x9 image: the disk of radius 2 holds 13 pixels
    gt_alpha = torch.zeros(1, 9, 9)
    gt_alpha[0, 4, 4] = 1.0
    disk = dilate_mask(gt_alpha > 0.5)
    assert int(disk.sum()) == 13 and bool(disk[0, 4, 6]) and not bool(disk[0, 5, 6])
    gt = GroundTruth(
        torch.ones(1, 9, 9, 3), gt_alpha, torch.zeros(1, 9, 9, 3), Cameras(0.0, 15, 2.3, 45, 9)
    )
    opacity = torch.zeros(1, 9, 9)
    opacity[0, 4, 4] = 1.0  # on the mask
    opacity[0, 4, 6] = 0.9  # distance 2: within the disk, not a floater
    opacity[0, 5, 6] = 0.5  # distance sqrt(5) (inside the 5x5 square, outside the disk)
    opacity[0, 6, 6] = 0.25  # distance sqrt(8)
    opacity[0, 0, 8] = 0.125  # a far corner
    m = score_views(SPHERE, torch.ones(1, 9, 9, 3), opacity, gt=gt)
    assert m["floater"] == pytest.approx((0.5 + 0.25 + 0.125) / (81 - 13), rel=1e-12)
    assert m["iou"] == 0.5  # {(4,4), (4,6)} against {(4,4)}


def test_dilation_matches_a_distance_transform_reference():
    gen = torch.Generator().manual_seed(3)
    mask = torch.rand(2, 12, 10, generator=gen) > 0.93
    ii, jj = torch.meshgrid(torch.arange(12), torch.arange(10), indexing="ij")
    for n in range(2):
        pts = mask[n].nonzero().double()
        d2 = (ii[..., None] - pts[:, 0]) ** 2 + (jj[..., None] - pts[:, 1]) ** 2
        want = (d2 <= 4).any(-1) if len(pts) else torch.zeros(12, 10, dtype=torch.bool)
        assert torch.equal(dilate_mask(mask)[n], want)
        want_r1 = (d2 <= 1).any(-1) if len(pts) else torch.zeros(12, 10, dtype=torch.bool)
        assert torch.equal(dilate_mask(mask, 1)[n], want_r1)


def test_psnr_and_albedo_error_against_numpy(frog_gt):
    gen = torch.Generator().manual_seed(0)
    rgb = torch.rand(8, 64, 64, 3, generator=gen)
    albedo = torch.rand(8, 64, 64, 3, generator=gen)
    m = score_views(FROG, rgb, frog_gt.opacity, albedo, gt=frog_gt)
    diff = rgb.double().numpy() - frog_gt.rgb.double().numpy()
    psnr = [10 * math.log10(1.0 / np.mean(d**2)) for d in diff]
    np.testing.assert_allclose(m["per_view"]["psnr"], psnr, rtol=1e-10)
    assert m["psnr"] == pytest.approx(np.mean(psnr), rel=1e-12)
    err = np.abs(albedo.double().numpy() - frog_gt.albedo.double().numpy()).mean(-1)
    mask = frog_gt.opacity.numpy() > 0.5
    want = [err[n][mask[n]].mean() for n in range(8)]
    np.testing.assert_allclose(m["per_view"]["albedo_error"], want, rtol=1e-10)


def test_iou_of_two_empty_masks_is_one():
    gt = GroundTruth(
        torch.ones(1, 4, 4, 3), torch.zeros(1, 4, 4), torch.zeros(1, 4, 4, 3),
        Cameras(0.0, 15, 2.3, 45, 4),
    )  # fmt: skip
    m = score_views(
        SPHERE, torch.ones(1, 4, 4, 3), torch.zeros(1, 4, 4), torch.ones(1, 4, 4, 3), gt
    )
    assert m["iou"] == 1.0 and m["floater"] == 0.0
    assert m["albedo_error"] is None  # no ground-truth pixel to compare


def test_janus_needs_the_opposite_camera():
    gt = ground_truth(FROG, Cameras([0.0, 135.0], 15.0, 2.3, 45.0), resolution=8)
    with pytest.raises(ValueError, match="opposite azimuth 135"):
        score_views(FROG, gt.rgb, gt.opacity, gt=gt)
    front = ground_truth(FROG, Cameras([0.0, 90.0], 15.0, 2.3, 45.0), resolution=8)
    assert score_views(FROG, front.rgb, front.opacity, gt=front)["janus"] is None


def test_bad_inputs(frog_gt):
    rgb, alpha = frog_gt.rgb, frog_gt.opacity
    with pytest.raises(ValueError, match=r"rgb must have shape \[8, 64, 64, 3\]"):
        score_views(FROG, rgb[:7], alpha, gt=frog_gt)
    with pytest.raises(ValueError, match="opacity must have shape"):
        score_views(FROG, rgb, alpha[..., None], gt=frog_gt)
    with pytest.raises(ValueError, match=r"opacity must lie in \[0, 1\]"):
        score_views(FROG, rgb, alpha * 2, gt=frog_gt)
    with pytest.raises(ValueError, match="rgb must be >= "):
        score_views(FROG, rgb - 0.5, alpha, gt=frog_gt)
    nan = rgb.clone()
    nan[0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="rgb must be finite"):
        score_views(FROG, nan, alpha, gt=frog_gt)
    with pytest.raises(ValueError, match="albedo must have shape"):
        score_views(FROG, rgb, alpha, albedo=rgb[..., :2], gt=frog_gt)
    with pytest.raises(TypeError, match="rgb must have dtype"):
        score_views(FROG, (rgb * 255).to(torch.uint8), alpha, gt=frog_gt)
    with pytest.raises(TypeError, match="opacity must be a torch.Tensor"):
        score_views(FROG, rgb, alpha.numpy(), gt=frog_gt)
    with pytest.raises(ValueError, match="ground truth of scene 'frog', not 'sphere'"):
        score_views(SPHERE, rgb, alpha, gt=frog_gt)
    with pytest.raises(TypeError, match="scene must be"):
        score_views("frog", rgb, alpha, gt=frog_gt)
    with pytest.raises(TypeError, match="metrics must be a mapping"):
        failure(0.3)
    with pytest.raises(ValueError, match="threshold must be in"):
        failure({"iou": 0.3}, threshold=2.0)


def test_default_ground_truth_is_the_protocol(frog_gt):
    m = score_views(FROG, frog_gt.rgb, frog_gt.opacity)
    assert m["iou"] == 1.0 and m["janus"] == 0.0
    with pytest.raises(ValueError, match=r"rgb must have shape \[8, 64, 64, 3\]"):
        score_views(FROG, torch.ones(8, 32, 32, 3), torch.zeros(8, 32, 32))


def _on_white(colour: torch.Tensor, opacity: torch.Tensor) -> torch.Tensor:
    alpha = opacity[..., None]
    return colour * alpha + (1.0 - alpha)


def test_saturation_ratio_of_the_truth_and_of_its_shading_is_one(frog_gt):
    op = frog_gt.opacity
    m = score_views(FROG, frog_gt.rgb, op, _on_white(frog_gt.albedo, op), gt=frog_gt)
    np.testing.assert_allclose(m["per_view"]["saturation"], 1.0, rtol=1e-6)
    # without albedo the shaded RGB is measured: a per-pixel grey factor leaves it unchanged
    shade = torch.rand(op.shape, generator=torch.Generator().manual_seed(1)) * 0.7 + 0.3
    shaded = _on_white(frog_gt.albedo * shade[..., None], op)
    m = score_views(FROG, shaded, op, gt=frog_gt)
    np.testing.assert_allclose(m["per_view"]["saturation"], 1.0, rtol=1e-6)


@pytest.mark.parametrize("k", [0.0, 0.5])
def test_saturation_ratio_of_a_desaturated_albedo_is_its_factor(frog_gt, k):
    # c' = max - k (max - c) keeps each pixel's max and scales (max - min) by k: saturation x k
    albedo = frog_gt.albedo.double()
    hi = albedo.amax(-1, keepdim=True)
    faded = _on_white(hi - k * (hi - albedo), frog_gt.opacity.double())
    m = score_views(FROG, frog_gt.rgb, frog_gt.opacity, faded, gt=frog_gt)
    np.testing.assert_allclose(m["per_view"]["saturation"], k, atol=1e-6)
    assert m["saturation"] == pytest.approx(k, abs=1e-6)


def test_saturation_ratio_without_common_foreground_is_none(frog_gt):
    m = score_views(FROG, torch.ones(8, 64, 64, 3), torch.zeros(8, 64, 64), gt=frog_gt)
    assert m["saturation"] is None and m["per_view"]["saturation"] == [None] * 8
