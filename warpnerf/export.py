"""Export a field: density grids, marching-cubes meshes (PLY / OBJ), turntable GIFs.

Density lattice (``density_grid``): ``resolution`` R cells per axis over the box
``aabb = (x0, y0, z0, x1, y1, z1)``, sampled at the cell centres: index (i, j, k) holds the
density at ``x = x0 + (i + 0.5) (x1 - x0) / R``, ``y = y0 + (j + 0.5) (y1 - y0) / R``,
``z = z0 + (k + 0.5) (z1 - z0) / R``. ``extract_mesh`` reads its grid on the same lattice.

Meshes: vertices [V, 3] float32 world coordinates, faces [F, 3] int64 vertex indices, wound
counter-clockwise seen from outside (normals point away from the high density). Surfaces
that reach the box's faces stay open there (no padding).

Every file is written atomically: all arguments are checked first, the bytes go to a
temporary file in the destination folder, and ``os.replace`` moves it into place, so a
failure never leaves a partial file and never clobbers an existing one.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import warp as wp
import warp.geometry

from warpnerf import _wp
from warpnerf._checks import FLOATS, check_float, check_int, check_tensor
from warpnerf.cameras import Cameras

DEFAULT_AABB = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
MESH_SUFFIXES = (".ply", ".obj")
_FACE_RECORD = np.dtype([("count", "u1"), ("index", "<i4", (3,))])


def _check_aabb(aabb) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(aabb, (torch.Tensor, np.ndarray)):
        aabb = aabb.tolist()
    if not isinstance(aabb, Sequence) or len(aabb) != 6:
        raise ValueError(f"aabb must be 6 numbers (x0, y0, z0, x1, y1, z1), got {aabb!r}")
    values = [check_float(f"aabb[{n}]", v) for n, v in enumerate(aabb)]
    lo, hi = np.array(values[:3]), np.array(values[3:])
    if not (lo < hi).all():
        raise ValueError(f"aabb must have x0 < x1, y0 < y1, z0 < z1, got {tuple(values)}")
    return lo, hi


def density_grid(
    sigma_fn: Callable[[torch.Tensor], torch.Tensor],
    resolution: int = 128,
    aabb: Sequence[float] = DEFAULT_AABB,
    chunk: int = 65536,
    *,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Sample a density field at the cell centres of a grid (lattice in the module docstring).

    Args:
        sigma_fn: maps points [M, 3] float32 on ``device`` to densities [M] (or [M, 1]); called
            under ``torch.no_grad`` on chunks of at most ``chunk`` points, in the flat order
            ``(i * R + j) * R + k``.
        resolution: R, cells per axis (>= 2).
        aabb: the box (x0, y0, z0, x1, y1, z1).
        chunk: points per call (>= 1).
        device: where the points are made.

    Returns:
        [R, R, R] float32 on the CPU.

    Raises:
        ValueError: bad arguments, or ``sigma_fn`` returning a wrong shape or non-finite values.
    """
    if not callable(sigma_fn):
        raise TypeError(f"sigma_fn must be callable, got {type(sigma_fn).__name__}")
    r = check_int("resolution", resolution, low=2, high=2048)
    check_int("chunk", chunk, low=1)
    lo, hi = _check_aabb(aabb)
    axes = [
        torch.from_numpy(lo[a] + (np.arange(r) + 0.5) * (hi[a] - lo[a]) / r).float()
        for a in range(3)
    ]
    out = torch.empty(r**3, dtype=torch.float32)
    with torch.no_grad():
        for start in range(0, r**3, chunk):
            flat = torch.arange(start, min(start + chunk, r**3))
            ijk = (flat // (r * r), (flat // r) % r, flat % r)
            points = torch.stack([axes[a][ijk[a]] for a in range(3)], -1).to(device)
            sigma = sigma_fn(points)
            if not isinstance(sigma, torch.Tensor):
                raise TypeError(f"sigma_fn must return a torch.Tensor, got {type(sigma).__name__}")
            if sigma.dim() == 2 and sigma.shape[1] == 1:
                sigma = sigma[:, 0]
            check_tensor("sigma_fn(points)", sigma, shape=(len(flat),), finite=True)
            out[start : start + len(flat)] = sigma.to("cpu", torch.float32)
    return out.view(r, r, r)


def extract_mesh(
    density: torch.Tensor, threshold: float, aabb: Sequence[float] = DEFAULT_AABB
) -> tuple[torch.Tensor, torch.Tensor]:
    """Marching cubes (Warp's ``IsoSurfaceMarchingCubes``, run on the CPU) on a density grid.

    The surface separates cells with density > ``threshold`` (inside) from the others.

    Args:
        density: [Rx, Ry, Rz] float32/float64, each side >= 2, on ``density_grid``'s lattice.
        threshold: the iso level.
        aabb: the box the grid covers (x0, y0, z0, x1, y1, z1).

    Returns:
        vertices [V, 3] float32 world coordinates and faces [F, 3] int64, wound
        counter-clockwise seen from outside; both empty (V = F = 0) when nothing crosses.
    """
    check_tensor("density", density, shape=(None, None, None), dtypes=FLOATS, finite=True)
    if min(density.shape) < 2:
        raise ValueError(f"density must have at least 2 cells per axis, got {list(density.shape)}")
    level = check_float("threshold", threshold)
    lo, hi = _check_aabb(aabb)
    cell = (hi - lo) / np.array(density.shape)
    _wp.init()
    # Warp winds faces counter-clockwise around the side below the level (an SDF's inside), so
    # negate: the high density becomes the low side and the normals point away from it.
    field = (-density.detach()).to("cpu", torch.float32).contiguous()
    verts, indices = wp.geometry.IsoSurfaceMarchingCubes.extract(
        wp.from_torch(field),
        -level,
        lower=tuple(float(v) for v in lo + 0.5 * cell),
        upper=tuple(float(v) for v in hi - 0.5 * cell),
    )
    vertices = torch.from_numpy(verts.numpy().reshape(-1, 3).astype(np.float32))
    faces = torch.from_numpy(indices.numpy().reshape(-1, 3).astype(np.int64))
    return vertices, faces


def _as_array(name: str, value, kinds: str) -> np.ndarray:
    """A numpy copy of a tensor or array argument whose dtype kind is in ``kinds``."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    if not isinstance(value, np.ndarray):
        raise TypeError(f"{name} must be a torch.Tensor or numpy array, got {type(value).__name__}")
    if value.dtype.kind not in kinds:
        allowed = {"f": "a float", "iu": "an integer", "fu": "a float or uint8"}[kinds]
        raise TypeError(f"{name} must have {allowed} dtype, got {value.dtype}")
    return value


def _mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    v = _as_array("vertices", vertices, "f")
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"vertices must have shape [V, 3], got {list(v.shape)}")
    if not np.isfinite(v).all():
        raise ValueError("vertices must be finite (no NaN or inf)")
    f = _as_array("faces", faces, "iu")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape [F, 3], got {list(f.shape)}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(
            f"faces must index vertices in [0, {len(v) - 1}], got [{f.min()}, {f.max()}]"
        )
    if len(v) > np.iinfo(np.int32).max:
        raise ValueError(f"at most 2^31 - 1 vertices can be written, got {len(v)}")
    return v.astype("<f4"), f.astype("<i4")


def _colors_array(colors, count: int) -> np.ndarray:
    c = _as_array("colors", colors, "fu")
    if c.shape != (count, 3):
        raise ValueError(
            f"colors must have shape [{count}, 3] (one per vertex), got {list(c.shape)}"
        )
    if c.dtype.kind == "u":
        if c.dtype != np.uint8:
            raise TypeError(f"integer colors must be uint8, got {c.dtype}")
        return c
    if not np.isfinite(c).all() or c.min(initial=0.0) < 0.0 or c.max(initial=0.0) > 1.0:
        raise ValueError("float colors must be finite and lie in [0, 1]")
    return np.round(c.astype(np.float64) * 255.0).astype(np.uint8)


def _atomic_write(path, write: Callable[[object], None]) -> Path:
    """Write a file through ``write(binary_file)`` into a temp file, then ``os.replace`` it."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileNotFoundError(f"path's folder {str(path.parent)!r} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp's 0600 -> what open() would have made
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_ply(path, vertices, faces, colors=None) -> Path:
    """Write a binary little-endian PLY: float x, y, z [, uchar red, green, blue] per vertex,
    faces as ``list uchar int vertex_indices``.

    Args:
        path: destination file (its folder must exist).
        vertices: [V, 3] float (torch or numpy).
        faces: [F, 3] integer indices into ``vertices``.
        colors: optional [V, 3] per-vertex colour, uint8 or float in [0, 1] (rounded to 1/255).

    Returns:
        The path written.
    """
    v, f = _mesh_arrays(vertices, faces)
    c = None if colors is None else _colors_array(colors, len(v))
    lines = ["ply", "format binary_little_endian 1.0", "comment written by warpnerf"]
    lines += [f"element vertex {len(v)}"] + [f"property float {a}" for a in "xyz"]
    if c is not None:
        lines += [f"property uchar {a}" for a in ("red", "green", "blue")]
    lines += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    header = ("\n".join(lines) + "\n").encode("ascii")
    vertex_fields = [("xyz", "<f4", (3,))] + ([("rgb", "u1", (3,))] if c is not None else [])
    records = np.empty(len(v), dtype=np.dtype(vertex_fields))
    records["xyz"] = v
    if c is not None:
        records["rgb"] = c
    face_records = np.empty(len(f), dtype=_FACE_RECORD)
    face_records["count"] = 3
    face_records["index"] = f

    def write(handle) -> None:
        handle.write(header)
        handle.write(records.tobytes())
        handle.write(face_records.tobytes())

    return _atomic_write(path, write)


_PLY_TYPES = {
    "char": "i1", "uchar": "u1", "short": "<i2", "ushort": "<u2", "int": "<i4", "uint": "<u4",
    "float": "<f4", "double": "<f8", "int8": "i1", "uint8": "u1", "int16": "<i2",
    "uint16": "<u2", "int32": "<i4", "uint32": "<u4", "float32": "<f4", "float64": "<f8",
}  # fmt: skip


def read_ply(path) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """Read a binary little-endian triangle PLY such as ``write_ply`` writes.

    Vertex properties may be any scalar PLY types (x, y, z required; red, green, blue read as
    uint8 colours when present); faces must be a ``list`` of 3 indices each.

    Returns:
        vertices [V, 3] float32, faces [F, 3] int64, colors [V, 3] uint8 or None.

    Raises:
        ValueError: anything else (ASCII or big-endian PLY, other elements, polygons).
    """
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' / 'end_header' lines)")
    header = data[:end].decode("ascii").splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY is supported")
    elements: list[list] = []  # [name, count, [(property, dtype)] or list types]
    try:
        for line in header:
            words = line.split()
            if words[:1] == ["element"]:
                elements.append([words[1], int(words[2]), []])
            elif words[:1] == ["property"] and elements and isinstance(elements[-1][2], list):
                if words[1] == "list":
                    if elements[-1][2]:
                        raise ValueError("a list after scalar properties")
                    elements[-1][2] = (_PLY_TYPES[words[2]], _PLY_TYPES[words[3]])
                else:
                    elements[-1][2].append((words[2], _PLY_TYPES[words[1]]))
            elif words[:1] == ["property"]:
                raise ValueError("a property after a list property, or before any element")
    except (KeyError, IndexError, ValueError) as err:
        raise ValueError(f"{path}: unsupported PLY header ({err})") from None
    if [e[0] for e in elements] != ["vertex", "face"] or not isinstance(elements[1][2], tuple):
        raise ValueError(f"{path}: expected a vertex element and a face list element")
    (_, nv, vprops), (_, nf, (count_t, index_t)) = elements
    vertex_type = np.dtype(vprops)
    offset = end + len(b"end_header\n")
    records = np.frombuffer(data, dtype=vertex_type, count=nv, offset=offset)
    face_type = np.dtype([("count", count_t), ("index", index_t, (3,))])
    offset += nv * vertex_type.itemsize
    if len(data) - offset != nf * face_type.itemsize:
        raise ValueError(f"{path}: truncated, or faces that are not triangles")
    face_records = np.frombuffer(data, dtype=face_type, count=nf, offset=offset)
    if nf and (face_records["count"] != 3).any():
        raise ValueError(f"{path}: only triangle faces are supported")
    vertices = np.stack([records[a] for a in "xyz"], -1).astype(np.float32).reshape(nv, 3)
    names = set(vertex_type.names)
    colors = None
    if {"red", "green", "blue"} <= names:
        colors = torch.from_numpy(
            np.stack([records[a] for a in ("red", "green", "blue")], -1).astype(np.uint8)
        )
    faces = torch.from_numpy(face_records["index"].astype(np.int64).reshape(nf, 3))
    return torch.from_numpy(vertices), faces, colors


def write_obj(path, vertices, faces) -> Path:
    """Write a Wavefront OBJ: ``v x y z`` lines (9 significant digits: float32 round-trips),
    then ``f a b c`` lines with 1-based indices. Returns the path written."""
    v, f = _mesh_arrays(vertices, faces)
    lines = ["# written by warpnerf"]
    lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v.tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f.tolist()]
    body = ("\n".join(lines) + "\n").encode("ascii")
    return _atomic_write(path, lambda handle: handle.write(body))


def write_mesh(path, vertices, faces, colors=None) -> Path:
    """Write a mesh, choosing the format by suffix: ``.ply`` (``write_ply``, colours allowed)
    or ``.obj`` (``write_obj``, no colours). Returns the path written."""
    suffix = Path(path).suffix.lower()
    if suffix == ".ply":
        return write_ply(path, vertices, faces, colors)
    if suffix == ".obj":
        if colors is not None:
            raise ValueError("colors can only be written to a .ply file, not .obj")
        return write_obj(path, vertices, faces)
    raise ValueError(f"path must end in {' or '.join(MESH_SUFFIXES)}, got {str(path)!r}")


def write_gif(path, frames, fps: float = 12) -> Path:
    """Write frames as a looping GIF (Pillow; each frame gets its own adaptive palette).

    GIF stores frame delays in 1/100 s, so the delay is ``round(100 / fps)`` centiseconds.
    Pillow merges identical consecutive frames into one longer frame.

    Args:
        path: destination file (its folder must exist).
        frames: [N, H, W, 3] float in [0, 1] (rounded to 1/255) or uint8; torch or numpy.
        fps: frames per second, in (0, 100].

    Returns:
        The path written.
    """
    from PIL import Image

    a = _as_array("frames", frames, "fu")
    if a.ndim != 4 or a.shape[-1] != 3 or 0 in a.shape:
        raise ValueError(
            f"frames must have shape [N, H, W, 3] with N, H, W >= 1, got {list(a.shape)}"
        )
    rate = check_float("fps", fps, low=0.0, high=100.0, positive=True)
    if a.dtype.kind == "u":
        if a.dtype != np.uint8:
            raise TypeError(f"integer frames must be uint8, got {a.dtype}")
    else:
        if not np.isfinite(a).all() or a.min() < 0.0 or a.max() > 1.0:
            raise ValueError("float frames must be finite and lie in [0, 1]")
        a = np.round(a.astype(np.float64) * 255.0).astype(np.uint8)
    images = [Image.fromarray(np.ascontiguousarray(frame), "RGB") for frame in a]
    delay = 10 * max(1, round(100.0 / rate))  # milliseconds, a whole number of centiseconds

    def write(handle) -> None:
        images[0].save(
            handle, format="GIF", save_all=True, append_images=images[1:], duration=delay, loop=0
        )

    return _atomic_write(path, write)


def turntable_cameras(
    n: int = 36,
    elevation: float = 15.0,
    distance: float = 2.3,
    fovy: float = 45.0,
    resolution: int = 64,
) -> Cameras:
    """n orbit cameras at azimuths ``360 k / n`` degrees, k = 0 .. n-1 (float32, CPU)."""
    check_int("n", n, low=1)
    check_float("elevation", elevation, low=-90.0, high=90.0)
    check_float("distance", distance, positive=True)
    check_float("fovy", fovy, low=0.0, high=180.0, positive=True)
    azimuth = torch.arange(n, dtype=torch.float64) * (360.0 / n)
    return Cameras(azimuth.float(), elevation, distance, fovy, resolution=resolution)
