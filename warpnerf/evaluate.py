"""The benchmark's evaluation protocol: score rendered views of a model against ground truth.

Protocol (shared/benchmark/README.md, "Evaluation protocol"), with the choices it leaves open:

- Poses: ``warpnerf.cameras.evaluation_cameras()`` (8 azimuths 0, 45, ..., 315 at elevation 15,
  distance 2.3, fovy 45, 64x64 pixels). Ground truth is ``render_scene`` (2x2 supersampling).
- Foreground mask: opacity > 0.5, for prediction and ground truth alike.
- IoU per view: |pred & gt| / |pred | gt| of the two masks; two empty masks score 1 (nothing
  to find, nothing found).
- PSNR per view: ``-10 log10(MSE)`` of the shaded RGB over the whole image and its 3 channels,
  data range 1; the MSE is clamped at 1e-10 first, so identical images score 100 dB (the cap).
- Albedo error per view (only when the model exposes albedo): the mean over the ground-truth
  mask's pixels of the mean absolute difference over the 3 channels. Both albedos are per
  pixel and *not* premultiplied by opacity. A view with an empty ground-truth mask has
  ``None`` and is left out of the mean.
- Floater score per view: the mean predicted opacity over the pixels farther than 2 pixels
  from the ground-truth mask. "Within 2 pixels" is the Euclidean disk: pixel centres at
  distance <= 2 of a mask pixel's centre (a 13-pixel disk, not the 5x5 square; see
  ``dilate_mask``). A view with no pixel that far scores 0.
- Saturation ratio per view: the mean HSV saturation ``(max - min) / max`` of the model's colour
  over the pixels foreground in both masks, divided by the ground-truth albedo's over the same
  pixels (1 is the truth's, > 1 over-saturated). The model's colour is its albedo when given,
  else its shaded RGB (the Lambertian scales a pixel's channels alike, so their saturation is
  the albedo's), first un-composited from the white background by its opacity. A view without
  such pixels, or whose truth there is grey, has ``None``.
- Janus score (scenes with ``symmetric == False`` only): over the back views (azimuth wrapped to
  [-180, 180) with |az| >= 135; 135, 180 and 225 of the default 8), the fraction whose predicted
  RGB has a strictly smaller MSE to the ground truth at the opposite azimuth (az + 180, same
  elevation, distance and fovy; it must be one of the cameras) than to the ground truth at its
  own azimuth. 0 is perfect, 1 is the front shown from behind. ``None`` for symmetric scenes
  (their front and back look alike, so the score means nothing) and where no camera is a
  back view.
- A run's metric is the mean over views; a run fails when its mean IoU < 0.5 (``failure``).

Everything is computed in float64 on the CPU; predictions may live on any device.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import torch

from warpnerf._checks import FLOATS, check_float, check_int, check_tensor
from warpnerf.cameras import Cameras, evaluation_cameras
from warpnerf.catalogue import Scene
from warpnerf.ops.sdf_scene import render_scene

MASK_THRESHOLD = 0.5
FLOATER_RADIUS = 2
PSNR_MIN_MSE = 1.0e-10  # -> a 100 dB cap
BACK_VIEW_AZIMUTH = 135.0
FAILURE_IOU = 0.5
_RANGE_SLACK = 1.0e-4  # rounding slack allowed outside [0, 1] before clamping
_ANGLE_TOLERANCE = 1.0e-3  # degrees (and world units) when matching opposite cameras


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Ground-truth views of one scene (``render_scene`` outputs, float32 on the CPU).

    Attributes:
        rgb: [N, H, W, 3] shaded colour on white.
        opacity: [N, H, W] soft foreground mask.
        albedo: [N, H, W, 3] mean albedo of the hits (0 where nothing is hit).
        cameras: the N cameras.
        scene_id: the scene's id; ``score_views`` checks it against its scene when set.
    """

    rgb: torch.Tensor
    opacity: torch.Tensor
    albedo: torch.Tensor
    cameras: Cameras
    scene_id: str | None = None


def ground_truth(
    scene: Scene,
    cameras: Cameras | None = None,
    resolution: int | None = None,
    num_threads: int = 2,
) -> GroundTruth:
    """Render the ground truth of ``scene`` (default: at the benchmark's evaluation cameras).

    Args:
        scene: the catalogue scene.
        cameras: N cameras; default ``evaluation_cameras()`` (8 views, 64x64).
        resolution: image side in pixels; default the cameras' own (64 for the default).
        num_threads: CPU threads for the renderer.

    Returns:
        The views on the CPU, with ``cameras`` at the rendered resolution.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a warpnerf.catalogue.Scene, got {type(scene).__name__}")
    if cameras is None:
        cameras = evaluation_cameras()
    if not isinstance(cameras, Cameras):
        raise TypeError(f"cameras must be warpnerf.cameras.Cameras, got {type(cameras).__name__}")
    res = cameras.resolution if resolution is None else check_int("resolution", resolution, low=1)
    check_int("num_threads", num_threads, low=1, high=64)
    cameras = cameras.with_resolution(res)
    rgb, opacity, albedo = render_scene(scene, cameras, res, num_threads=num_threads)
    return GroundTruth(rgb.cpu(), opacity.cpu(), albedo.cpu(), cameras.to("cpu"), scene.id)


def dilate_mask(mask: torch.Tensor, radius: int = FLOATER_RADIUS) -> torch.Tensor:
    """Dilate boolean masks by a Euclidean disk: pixels within ``radius`` of a mask pixel.

    Args:
        mask: [N, H, W] bool.
        radius: disk radius in pixels (>= 0); offsets (di, dj) with di^2 + dj^2 <= radius^2.

    Returns:
        [N, H, W] bool, True where some mask pixel lies within the disk.
    """
    check_tensor("mask", mask, shape=(None, None, None), dtypes=(torch.bool,))
    check_int("radius", radius, low=0)
    offsets = torch.arange(-radius, radius + 1, dtype=torch.float64)
    disk = (offsets[:, None] ** 2 + offsets[None, :] ** 2 <= radius**2).to(torch.float64)
    hits = torch.nn.functional.conv2d(
        mask[:, None].to(torch.float64), disk[None, None], padding=radius
    )
    return hits[:, 0] > 0.5


def score_views(
    scene: Scene,
    rgb: torch.Tensor,
    opacity: torch.Tensor,
    albedo: torch.Tensor | None = None,
    gt: GroundTruth | None = None,
) -> dict:
    """Score a model's renders of ``scene`` (module docstring: every metric's definition).

    Args:
        scene: the catalogue scene the model was made from.
        rgb: [N, H, W, 3] the model's shaded renders on white, in [0, 1].
        opacity: [N, H, W] the model's accumulated opacity, in [0, 1].
        albedo: optional [N, H, W, 3] the model's albedo (not premultiplied), in [0, 1].
        gt: the ground truth at the same N cameras and H x W; default ``ground_truth(scene)``
            (the 8 evaluation views at 64x64).

    Returns:
        A JSON-serialisable dict: ``scene`` (id), ``iou``, ``psnr``, ``floater`` (means over
        views), ``janus`` (float or None), ``albedo_error`` (float or None), ``saturation``
        (float or None) and ``per_view``: lists over the N views of ``azimuth``, ``iou``,
        ``psnr``, ``floater``, ``albedo_error`` (None entries without albedo or GT mask),
        ``saturation`` and ``janus`` (1.0 / 0.0 for back views of
        non-symmetric scenes, None elsewhere).
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene must be a warpnerf.catalogue.Scene, got {type(scene).__name__}")
    if gt is None:
        gt = ground_truth(scene)
    if not isinstance(gt, GroundTruth):
        raise TypeError(f"gt must be a GroundTruth, got {type(gt).__name__}")
    if gt.scene_id is not None and gt.scene_id != scene.id:
        raise ValueError(f"gt is the ground truth of scene {gt.scene_id!r}, not {scene.id!r}")
    n, h, w = _check_ground_truth(gt)
    rgb = _image("rgb", rgb, (n, h, w, 3))
    opacity = _image("opacity", opacity, (n, h, w))
    albedo = None if albedo is None else _image("albedo", albedo, (n, h, w, 3))
    gt_rgb, gt_alpha, gt_albedo = (
        t.detach().to("cpu", torch.float64) for t in (gt.rgb, gt.opacity, gt.albedo)
    )
    azimuth = [float(a) for a in gt.cameras.azimuth.tolist()]
    gt_mask = gt_alpha > MASK_THRESHOLD
    per_view = {
        "azimuth": azimuth,
        "iou": _iou(opacity > MASK_THRESHOLD, gt_mask),
        "psnr": _psnr(rgb, gt_rgb),
        "floater": _floater(opacity, gt_mask),
        "albedo_error": [None] * n if albedo is None else _albedo_error(albedo, gt_albedo, gt_mask),
        "saturation": _saturation(rgb if albedo is None else albedo, opacity, gt_albedo, gt_mask),
        "janus": [None] * n if scene.symmetric else _janus_flags(rgb, gt_rgb, gt.cameras),
    }
    return {
        "scene": scene.id,
        "iou": _mean(per_view["iou"]),
        "psnr": _mean(per_view["psnr"]),
        "floater": _mean(per_view["floater"]),
        "janus": _mean(per_view["janus"]),
        "albedo_error": _mean(per_view["albedo_error"]),
        "saturation": _mean(per_view["saturation"]),
        "per_view": per_view,
    }


def failure(metrics: Mapping, threshold: float = FAILURE_IOU) -> bool:
    """Whether a scored run failed: its mean IoU is below ``threshold`` (the benchmark: 0.5).

    Args:
        metrics: a ``score_views`` result (or any mapping with a numeric ``"iou"``).
        threshold: the IoU below which a run counts as failed, in [0, 1].
    """
    if not isinstance(metrics, Mapping) or "iou" not in metrics:
        raise TypeError("metrics must be a mapping with an 'iou' entry (a score_views result)")
    iou = check_float("metrics['iou']", metrics["iou"], low=0.0, high=1.0)
    check_float("threshold", threshold, low=0.0, high=1.0)
    return iou < threshold


def _check_ground_truth(gt: GroundTruth) -> tuple[int, int, int]:
    """The (N, H, W) of a consistent ground truth; ValueError naming the bad field."""
    if not isinstance(gt.cameras, Cameras):
        raise TypeError(f"gt.cameras must be Cameras, got {type(gt.cameras).__name__}")
    check_tensor("gt.opacity", gt.opacity, shape=(len(gt.cameras), None, None), dtypes=FLOATS)
    n, h, w = gt.opacity.shape
    for name in ("rgb", "albedo"):
        check_tensor(f"gt.{name}", getattr(gt, name), shape=(n, h, w, 3), dtypes=FLOATS)
    return n, h, w


def _image(name: str, value, shape: tuple[int, ...]) -> torch.Tensor:
    check_tensor(name, value, dtypes=FLOATS)
    if tuple(value.shape) != shape:
        want = "[" + ", ".join(str(s) for s in shape) + "]"
        raise ValueError(
            f"{name} must have shape {want} (the ground truth's views and size), "
            f"got {list(value.shape)}"
        )
    check_tensor(name, value, finite=True, minimum=-_RANGE_SLACK)
    if value.numel() and float(value.max()) > 1.0 + _RANGE_SLACK:
        raise ValueError(f"{name} must lie in [0, 1], got a maximum of {float(value.max())}")
    return value.detach().to("cpu", torch.float64).clamp(0.0, 1.0)


def _iou(pred: torch.Tensor, gt: torch.Tensor) -> list[float]:
    inter = (pred & gt).sum(dim=(1, 2)).double()
    union = (pred | gt).sum(dim=(1, 2)).double()
    iou = torch.where(union > 0, inter / union.clamp_min(1.0), torch.ones_like(union))
    return iou.tolist()


def _psnr(rgb: torch.Tensor, gt_rgb: torch.Tensor) -> list[float]:
    mse = ((rgb - gt_rgb) ** 2).mean(dim=(1, 2, 3)).clamp_min(PSNR_MIN_MSE)
    return (-10.0 * torch.log10(mse)).tolist()


def _floater(opacity: torch.Tensor, gt_mask: torch.Tensor) -> list[float]:
    far = ~dilate_mask(gt_mask, FLOATER_RADIUS)
    count = far.sum(dim=(1, 2)).double()
    total = (opacity * far).sum(dim=(1, 2))
    return torch.where(count > 0, total / count.clamp_min(1.0), torch.zeros_like(count)).tolist()


def _albedo_error(
    albedo: torch.Tensor, gt_albedo: torch.Tensor, gt_mask: torch.Tensor
) -> list[float | None]:
    error = (albedo - gt_albedo).abs().mean(dim=-1)  # [N, H, W]
    count = gt_mask.sum(dim=(1, 2))
    total = (error * gt_mask).sum(dim=(1, 2))
    return [None if int(c) == 0 else float(t) / int(c) for t, c in zip(total, count, strict=True)]


def hsv_saturation(rgb: torch.Tensor) -> torch.Tensor:
    """[...] the HSV saturation ``(max - min) / max`` of ``rgb`` [..., 3] (0 where black)."""
    hi, lo = rgb.amax(-1), rgb.amin(-1)
    return torch.where(hi > 1e-6, (hi - lo) / hi.clamp_min(1e-6), torch.zeros_like(hi))


def _saturation(
    colour: torch.Tensor, opacity: torch.Tensor, gt_albedo: torch.Tensor, gt_mask: torch.Tensor
) -> list[float | None]:
    both = (opacity > MASK_THRESHOLD) & gt_mask
    alpha = opacity[..., None].clamp_min(1e-3)
    ours = hsv_saturation(((colour - (1.0 - alpha)) / alpha).clamp(0.0, 1.0))
    truth = hsv_saturation(gt_albedo)
    ratios: list[float | None] = []
    for k in range(len(both)):
        t = float(truth[k][both[k]].mean()) if bool(both[k].any()) else 0.0
        ratios.append(float(ours[k][both[k]].mean()) / t if t > 1e-6 else None)
    return ratios


def _wrap(azimuth: float) -> float:
    """An angle in degrees wrapped to [-180, 180)."""
    return (azimuth + 180.0) % 360.0 - 180.0


def _opposite_view(cameras: Cameras, k: int) -> int:
    """Index of the camera at azimuth ``az_k + 180`` with the same elevation, distance, fovy."""
    target = _wrap(float(cameras.azimuth[k]) + 180.0)
    same = ("elevation", "distance", "fovy")
    for o in range(len(cameras)):
        if abs(_wrap(float(cameras.azimuth[o]) - target)) > _ANGLE_TOLERANCE:
            continue
        if all(
            abs(float(getattr(cameras, f)[o]) - float(getattr(cameras, f)[k])) <= _ANGLE_TOLERANCE
            for f in same
        ):
            return o
    raise ValueError(
        f"the Janus score needs the view opposite azimuth {float(cameras.azimuth[k]):g} "
        f"(azimuth {target:g}, same elevation, distance and fovy) among the cameras, "
        f"which have azimuths {[round(a, 3) for a in cameras.azimuth.tolist()]}"
    )


def _janus_flags(rgb: torch.Tensor, gt_rgb: torch.Tensor, cameras: Cameras) -> list[float | None]:
    flags: list[float | None] = [None] * len(cameras)
    for k in range(len(cameras)):
        if abs(_wrap(float(cameras.azimuth[k]))) < BACK_VIEW_AZIMUTH:
            continue
        o = _opposite_view(cameras, k)
        own = float(((rgb[k] - gt_rgb[k]) ** 2).mean())
        opposite = float(((rgb[k] - gt_rgb[o]) ** 2).mean())
        flags[k] = 1.0 if opposite < own else 0.0
    return flags


def _mean(values: list[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return math.fsum(kept) / len(kept) if kept else None
