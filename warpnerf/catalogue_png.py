"""A picture of the whole ground-truth catalogue: one row per scene, one column per view.

Columns are the benchmark's 8 evaluation azimuths (0, 45, ..., 315 at elevation 15, distance
2.3, fovy 45) and a top view (azimuth 0, elevation 70), as in shared/benchmark/catalogue.png.
With ``labels=True`` a left strip names each scene and a header row names each view.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import torch
from PIL import Image, ImageDraw, ImageFont

from warpnerf._checks import check_int
from warpnerf.cameras import EVALUATION_AZIMUTHS, Cameras
from warpnerf.catalogue import Catalogue, load_catalogue
from warpnerf.ops.sdf_scene import render_scene

TOP_ELEVATION = 70.0
_HEADER = 14
_PAD = 4


def catalogue_cameras(resolution: int = 64) -> Cameras:
    """The picture's 9 views: the evaluation poses, then the top view."""
    az = torch.tensor((*EVALUATION_AZIMUTHS, 0.0))
    el = torch.tensor((15.0,) * len(EVALUATION_AZIMUTHS) + (TOP_ELEVATION,))
    return Cameras(az, el, 2.3, 45.0, resolution=resolution)


def _view_label(azimuth: float, elevation: float) -> str:
    return "top" if elevation == TOP_ELEVATION else f"az {azimuth:g}"


def catalogue_image(
    catalogue: Catalogue | None = None, resolution: int = 64, *, labels: bool = True
) -> Image.Image:
    """Render the grid (RGB, white background) and return it as a Pillow image.

    Args:
        catalogue: the scenes (default: the package's catalogue).
        resolution: side of one cell in pixels (>= 8).
        labels: add the scene-name strip and the view header.

    Returns:
        An RGB image of (left + 9 * resolution) x (top + rows * resolution) pixels, where
        left and top are 0 without labels.
    """
    res = check_int("resolution", resolution, low=8, high=1024)
    catalogue = load_catalogue() if catalogue is None else catalogue
    cameras = catalogue_cameras(res)
    rows = []
    for scene in catalogue:
        rgb = render_scene(scene, cameras)[0]  # [V, res, res, 3]
        rows.append(rgb.permute(1, 0, 2, 3).reshape(res, len(cameras) * res, 3))
    grid = (torch.cat(rows, 0) * 255.0).round().clamp(0, 255).to(torch.uint8)
    image = Image.fromarray(grid.numpy())
    if not labels:
        return image
    font = ImageFont.load_default()
    probe = ImageDraw.Draw(image)
    left = int(max(probe.textlength(s.id, font=font) for s in catalogue)) + 2 * _PAD
    canvas = Image.new("RGB", (left + image.width, _HEADER + image.height), (255, 255, 255))
    canvas.paste(image, (left, _HEADER))
    draw = ImageDraw.Draw(canvas)
    for k, (az, el) in enumerate(
        zip(cameras.azimuth.tolist(), cameras.elevation.tolist(), strict=True)
    ):
        text = _view_label(az, el)
        x = left + k * res + (res - draw.textlength(text, font=font)) / 2
        draw.text((x, 1), text, fill=(60, 60, 60), font=font)
    for k, scene in enumerate(catalogue):
        draw.text((_PAD, _HEADER + k * res + res // 2 - 6), scene.id, fill=(0, 0, 0), font=font)
    return canvas


def write_catalogue_png(
    path: str | Path,
    resolution: int = 64,
    *,
    catalogue: Catalogue | None = None,
    labels: bool = True,
) -> Path:
    """Write the catalogue grid (``catalogue_image``) as a PNG, atomically (temp file + rename).

    Returns:
        The path written.
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ValueError(f"path must end in .png, got {str(path)!r}")
    image = catalogue_image(catalogue, resolution, labels=labels)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".png", prefix=".catalogue-", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            image.save(handle, format="PNG")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
