"""Scan files in and out: PLY, textured OBJ, NPZ and the 4D-DRESS pickle layout.

Every reader keeps the file's vertex order (labels index the file's vertices) and returns a
:class:`Scan` in the library frame: metres, +Y up. Units and up axis are declared by the caller
(from ``sequence.json``) and converted here, at IO, and nowhere else.

* PLY (ASCII or binary, point cloud or mesh): x, y, z, optional normals (nx, ny, nz), colour
  (red, green, blue[, alpha]) and an integer ``label`` property.
* OBJ (+ MTL + texture): parsed here, because general mesh loaders split vertices along UV seams
  and so reorder them. Polygons are fan-triangulated; each vertex's colour is the mean of the
  texture colour at all face corners that use it (``vt`` per corner, bilinear sampling).
* NPZ: ``points`` or ``vertices`` (N, 3), optional ``faces``, ``colors`` (uint8 or [0, 1]
  floats), ``normals``, ``labels``.
* 4D-DRESS / X-Humans ``mesh-f*.pkl``: dict with ``vertices``, ``faces``, ``colors``?,
  ``normals``, ``uvs``; without ``colors`` the ``atlas-f*.pkl`` beside it (stored bottom-up) is
  sampled at the per-vertex ``uvs``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ClothCapError
from .pickles import load_pickle
from .writer import atomic_path

SCAN_FORMATS = ("ply", "obj", "npz", "pkl-4ddress", "pkl-xhumans")
UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001}
UP_AXES = ("+x", "-x", "+y", "-y", "+z", "-z")
#: plausible stature of a scanned person, metres (the bounding-box height along +Y)
PLAUSIBLE_HEIGHT_M = (0.5, 2.6)


class ScanError(ClothCapError):
    """A scan file is missing, unreadable, empty, non-finite or implausibly scaled."""


@dataclass
class Scan:
    """One scan frame.

    Attributes:
        points: ``(N, 3)`` float32 positions (metres, +Y up after :func:`to_canonical`).
        colors: ``(N, 3)`` uint8 sRGB per point, or None.
        normals: ``(N, 3)`` float32 unit normals, or None.
        faces: ``(F, 3)`` int64 triangles into ``points``, or None for point clouds.
        labels: ``(N,)`` int32 per-point labels, or None.
        path: the file it was read from.
    """

    points: np.ndarray
    colors: np.ndarray | None = None
    normals: np.ndarray | None = None
    faces: np.ndarray | None = None
    labels: np.ndarray | None = None
    path: str = ""

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])


# ----- frame conversion -------------------------------------------------------------------
def up_axis_rotation(up_axis: str) -> np.ndarray:
    """Rotation (3, 3) taking a frame whose up axis is ``up_axis`` to +Y up.

    The proper rotation of smallest angle (about x or z; 180 deg about x for -y), so that
    handedness and, for +Z up data, the forward direction -Y -> +Z are kept as SMPL tools do.
    """
    table = {
        "+y": np.eye(3),
        "-y": np.diag([1.0, -1.0, -1.0]),
        "+z": np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]]),
        "-z": np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]]),
        "+x": np.array([[0, -1.0, 0], [1.0, 0, 0], [0, 0, 1.0]]),
        "-x": np.array([[0, 1.0, 0], [-1.0, 0, 0], [0, 0, 1.0]]),
    }
    if up_axis not in table:
        raise ScanError("up axis", expected=f"one of {list(UP_AXES)}", got=repr(up_axis))
    return table[up_axis]


def to_canonical(scan: Scan, units: str, up_axis: str = "+y",
                 to_canonical_matrix: np.ndarray | None = None) -> Scan:
    """Scale to metres, rotate to +Y up, then apply an optional 4x4 ``to_canonical``."""
    if units not in UNIT_SCALE:
        raise ScanError(f"units of {scan.path}", expected=f"one of {list(UNIT_SCALE)}",
                        got=repr(units))
    R = up_axis_rotation(up_axis)
    points = (scan.points.astype(np.float64) * UNIT_SCALE[units]) @ R.T
    normals = None if scan.normals is None else scan.normals.astype(np.float64) @ R.T
    if to_canonical_matrix is not None:
        M = np.asarray(to_canonical_matrix, dtype=np.float64)
        points = points @ M[:3, :3].T + M[:3, 3]
        if normals is not None:
            normals = normals @ np.linalg.inv(M[:3, :3])
            normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    return replace(scan, points=points.astype(np.float32),
                   normals=None if normals is None else normals.astype(np.float32))


def check_scan(scan: Scan, units: str | None = None) -> None:
    """Raise :class:`ScanError` for an empty or non-finite scan, or (given the declared
    ``units``, after conversion to metres) one whose height is implausible for a person."""
    if scan.num_points == 0:
        raise ScanError(f"scan {scan.path} is empty", expected="at least one point",
                        got="0 points", fix="re-export the frame")
    bad = ~np.isfinite(scan.points).all(axis=1)
    if bad.any():
        raise ScanError(f"scan {scan.path} holds NaN or infinite coordinates",
                        expected="finite points", got=f"{int(bad.sum())} of {scan.num_points} "
                        "points non-finite", fix="remove them or re-export the frame")
    if units is not None:
        height = float(scan.points[:, 1].max() - scan.points[:, 1].min())
        low, high = PLAUSIBLE_HEIGHT_M
        if not low <= height <= high:
            guess = guess_units(scan.points / UNIT_SCALE[units])
            raise ScanError(
                f"scan {scan.path}: a person {height:.3g} m tall with the declared units "
                f"'{units}'", expected=f"a height of {low}-{high} m",
                got=f"{height:.3g} m", fix=f"declare units '{guess}' in sequence.json"
                if guess else "check the units and the up axis in sequence.json")


def guess_units(raw_points: np.ndarray, up_axis: str = "+y") -> str | None:
    """Units whose scaling makes the extent along the up axis a plausible stature, if any."""
    axis = "xyz".index(up_axis[1])
    extent = float(np.ptp(raw_points[:, axis])) if len(raw_points) else 0.0
    for units in ("m", "cm", "mm"):
        if PLAUSIBLE_HEIGHT_M[0] <= extent * UNIT_SCALE[units] <= PLAUSIBLE_HEIGHT_M[1]:
            return units
    return None


# ----- readers ----------------------------------------------------------------------------
def read_scan(path: str | os.PathLike, fmt: str | None = None, units: str = "m",
              up_axis: str = "+y", texture: str | os.PathLike | None = None,
              texture_origin: str = "top-left",
              to_canonical_matrix: np.ndarray | None = None, check: bool = True) -> Scan:
    """Read one scan file and convert it to metres, +Y up (see the module docstring)."""
    raw = read_scan_raw(path, fmt, texture=texture, texture_origin=texture_origin)
    scan = to_canonical(raw, units, up_axis, to_canonical_matrix)
    if check:
        check_scan(scan, units)
    return scan


def scan_format_of(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in (".ply", ".obj", ".npz"):
        return suffix[1:]
    if suffix == ".pkl":
        return "pkl-4ddress"
    raise ScanError(f"scan {path}: unknown file type", expected="a .ply, .obj, .npz or .pkl file",
                    got=repr(path.suffix))


def read_scan_raw(path: str | os.PathLike, fmt: str | None = None,
                  texture: str | os.PathLike | None = None,
                  texture_origin: str = "top-left") -> Scan:
    """Read a scan file as stored (file units and axes), vertex order kept."""
    path = Path(path)
    if path.is_dir():
        raise ScanError(f"scan {path} is a folder, not a file",
                        expected="a .ply, .obj, .npz or .pkl scan file",
                        fix="point the frame at the scan file inside it (sequence.json), or "
                            "run `clothcap import` on that folder")
    if not path.is_file():
        raise ScanError(f"scan file {path} does not exist", fix="check the frame list in "
                        "sequence.json, or run `clothcap import` again")
    fmt = fmt or scan_format_of(path)
    readers = {"ply": _read_ply, "npz": _read_npz, "pkl-4ddress": _read_4ddress_pkl,
               "pkl-xhumans": _read_4ddress_pkl,
               "obj": lambda p: _read_obj(p, texture=texture, texture_origin=texture_origin)}
    if fmt not in readers:
        raise ScanError(f"scan {path}: unknown format", expected=f"one of {list(SCAN_FORMATS)}",
                        got=repr(fmt))
    try:
        scan = readers[fmt](path)
    except ClothCapError:   # typed already (ScanError, UntrustedPickleError)
        raise
    except Exception as exc:  # any parser failure of a damaged file
        raise ScanError(f"scan {path} could not be read as {fmt}",
                        got=f"{type(exc).__name__}: {exc}",
                        fix="check that the file is complete (re-copy or re-export it)") from exc
    scan.path = str(path)
    _check_consistent(scan)
    return scan


def _check_consistent(scan: Scan) -> None:
    """A scan's arrays agree with each other (a damaged file can parse into ones that do
    not): points (N, 3), colours, normals and labels one per point, faces indices into the
    points."""
    n = len(scan.points) if scan.points.ndim == 2 and scan.points.shape[1] == 3 else -1
    problems = []
    if n < 0:
        problems.append(f"points of shape {scan.points.shape}")
    for name in ("colors", "normals"):
        value = getattr(scan, name)
        if value is not None and value.shape != (n, 3):
            problems.append(f"{name} of shape {value.shape} for {n} points")
    if scan.labels is not None and scan.labels.shape != (n,):
        problems.append(f"labels of shape {scan.labels.shape} for {n} points")
    if scan.faces is not None:
        if scan.faces.ndim != 2 or scan.faces.shape[1] != 3:
            problems.append(f"faces of shape {scan.faces.shape}")
        elif len(scan.faces) and (scan.faces.min() < 0 or scan.faces.max() >= n):
            problems.append(f"face indices {scan.faces.min()}..{scan.faces.max()} for {n} "
                            "points")
    if problems:
        raise ScanError(f"scan {scan.path} is inconsistent", expected="points (N, 3) with one "
                        "colour, normal and label per point and faces indexing the points",
                        got="; ".join(problems),
                        fix="re-export the frame (the file may be damaged)")


def _colors_u8(colors: np.ndarray | None) -> np.ndarray | None:
    if colors is None:
        return None
    colors = np.asarray(colors)
    if colors.ndim != 2 or colors.shape[1] not in (3, 4):
        raise ScanError("scan colours", expected="(N, 3) or (N, 4)", got=str(colors.shape))
    colors = colors[:, :3]
    if colors.dtype.kind == "f":
        scale = 255.0 if colors.max(initial=0.0) <= 1.0 else 1.0
        colors = np.clip(np.round(colors * scale), 0, 255)
    return colors.astype(np.uint8)


def _read_ply(path: Path) -> Scan:
    import trimesh

    loaded = trimesh.load(path, file_type="ply", process=False)
    raw = loaded.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    # binary files come back as one structured array, ASCII ones as a dict of columns
    names = tuple(raw) if isinstance(raw, dict) else getattr(getattr(raw, "dtype", None),
                                                              "names", None)
    if not names or not {"x", "y", "z"} <= set(names):
        raise ScanError(f"PLY {path} has no vertex positions", expected="x, y, z properties",
                        got=str(names))
    column = lambda k: np.asarray(raw[k]).reshape(-1)  # noqa: E731
    points = np.stack([column(k) for k in ("x", "y", "z")], axis=1).astype(np.float32)
    normals = (np.stack([column(k) for k in ("nx", "ny", "nz")], axis=1).astype(np.float32)
               if {"nx", "ny", "nz"} <= set(names) else None)
    colors = None
    for keys in (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green",
                                                             "diffuse_blue")):
        if set(keys) <= set(names):
            colors = _colors_u8(np.stack([column(k) for k in keys], axis=1))
            break
    labels = np.asarray(raw["label"]).astype(np.int32).reshape(-1) if "label" in names else None
    faces = np.asarray(loaded.faces, dtype=np.int64) if hasattr(loaded, "faces") else None
    if faces is not None and len(faces) == 0:
        faces = None
    return Scan(points=points, colors=colors, normals=normals, faces=faces, labels=labels)


def _read_npz(path: Path) -> Scan:
    with np.load(path, allow_pickle=False) as data:
        key = "points" if "points" in data else "vertices" if "vertices" in data else None
        if key is None:
            raise ScanError(f"NPZ scan {path}", expected="a 'points' or 'vertices' array",
                            got=f"keys {sorted(data.files)}")
        points = np.asarray(data[key], dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ScanError(f"NPZ scan {path}: '{key}'", expected="(N, 3)",
                            got=str(points.shape))
        get = lambda k: np.asarray(data[k]) if k in data else None  # noqa: E731
        faces, normals, labels = get("faces"), get("normals"), get("labels")
        return Scan(points=points, colors=_colors_u8(get("colors")),
                    normals=None if normals is None else normals.astype(np.float32),
                    faces=None if faces is None else faces.astype(np.int64),
                    labels=None if labels is None else labels.astype(np.int32))


def parse_obj(path: Path) -> dict[str, Any]:
    """``v (N,3)``, optional per-vertex ``rgb (N,3)`` (``v x y z r g b``), ``vt (T,2)``, ``vn``,
    triangles ``f (F,3)`` and per-corner ``ft (F,3)`` (-1 where absent), the ``mtllib`` and the
    file's vertex order untouched."""
    v, rgb, vt, f, ft = [], [], [], [], []
    mtllib = None
    with open(path, "r", encoding="utf-8", errors="replace") as handle:
        for line in handle:
            if line.startswith("v "):
                parts = line.split()
                v.append([float(x) for x in parts[1:4]])
                if len(parts) >= 7:
                    rgb.append([float(x) for x in parts[4:7]])
            elif line.startswith("vt "):
                vt.append([float(x) for x in line.split()[1:3]])
            elif line.startswith("f "):
                corners = [c.split("/") for c in line.split()[1:]]
                ids = [int(c[0]) for c in corners]
                uvs = [int(c[1]) if len(c) > 1 and c[1] else 0 for c in corners]
                n = len(v)
                ids = [i - 1 if i > 0 else n + i for i in ids]
                uvs = [u - 1 if u > 0 else (len(vt) + u if u < 0 else -1) for u in uvs]
                for k in range(1, len(ids) - 1):
                    f.append([ids[0], ids[k], ids[k + 1]])
                    ft.append([uvs[0], uvs[k], uvs[k + 1]])
            elif line.startswith("mtllib "):
                mtllib = line.split(maxsplit=1)[1].strip()
    return {"v": np.array(v, dtype=np.float64).reshape(-1, 3),
            "rgb": np.array(rgb, dtype=np.float64) if len(rgb) == len(v) and rgb else None,
            "vt": np.array(vt, dtype=np.float64).reshape(-1, 2),
            "f": np.array(f, dtype=np.int64).reshape(-1, 3),
            "ft": np.array(ft, dtype=np.int64).reshape(-1, 3), "mtllib": mtllib}


def _mtl_texture(obj_path: Path, mtllib: str | None) -> Path | None:
    if mtllib is None:
        return None
    mtl = obj_path.parent / mtllib
    if not mtl.is_file():
        raise ScanError(f"OBJ {obj_path} names material file {mtllib}, which does not exist",
                        fix="copy the .mtl (and its texture) next to the .obj")
    for line in mtl.read_text(errors="replace").splitlines():
        if line.strip().startswith("map_Kd"):
            return mtl.parent / line.split(maxsplit=1)[1].strip()   # relative to the .mtl
    return None


def load_texture(path: Path, origin: str = "top-left") -> np.ndarray:
    """(H, W, 3) uint8 image with row 0 = v = 1 (top-left origin), as UV sampling expects."""
    if not path.is_file():
        raise ScanError(f"texture {path} does not exist", fix="copy it next to the scan")
    if path.suffix.lower() == ".pkl":
        image = np.asarray(load_pickle(path, "texture atlas", ScanError))
    else:
        from PIL import Image

        image = np.asarray(Image.open(path).convert("RGB"))
    if origin == "bottom-left":
        image = image[::-1]
    return np.ascontiguousarray(image[..., :3])


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup, ``uv`` (N, 2) in [0, 1] with v = 0 the bottom row -> (N, 3)
    float colours in 0..255."""
    H, W = image.shape[:2]
    x = np.clip(uv[:, 0], 0.0, 1.0) * (W - 1)
    y = (1.0 - np.clip(uv[:, 1], 0.0, 1.0)) * (H - 1)
    x0, y0 = np.floor(x).astype(int), np.floor(y).astype(int)
    x1, y1 = np.minimum(x0 + 1, W - 1), np.minimum(y0 + 1, H - 1)
    wx, wy = (x - x0)[:, None], (y - y0)[:, None]
    img = image.astype(np.float64)
    top = img[y0, x0] * (1 - wx) + img[y0, x1] * wx
    bottom = img[y1, x0] * (1 - wx) + img[y1, x1] * wx
    return top * (1 - wy) + bottom * wy


def corner_colors_per_vertex(n_vertices: int, faces: np.ndarray, face_uvs: np.ndarray,
                             uvs: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Per-vertex colour = mean texture colour over the face corners that use the vertex
    (seam vertices get the average of their UV islands). Vertices in no textured corner get
    no colour information and come out black."""
    valid = (face_uvs >= 0).reshape(-1)
    corner_rgb = sample_texture(image, uvs[np.clip(face_uvs.reshape(-1), 0, None)])
    acc = np.zeros((n_vertices, 3))
    count = np.zeros(n_vertices)
    np.add.at(acc, faces.reshape(-1)[valid], corner_rgb[valid])
    np.add.at(count, faces.reshape(-1)[valid], 1)
    return np.clip(np.round(acc / np.maximum(count, 1)[:, None]), 0, 255).astype(np.uint8)


def _read_obj(path: Path, texture: str | os.PathLike | None = None,
              texture_origin: str = "top-left") -> Scan:
    obj = parse_obj(path)
    colors = None
    tex_path = Path(texture) if texture is not None else _mtl_texture(path, obj["mtllib"])
    if tex_path is not None and len(obj["vt"]) and len(obj["f"]):
        image = load_texture(tex_path, texture_origin)
        colors = corner_colors_per_vertex(len(obj["v"]), obj["f"], obj["ft"], obj["vt"], image)
    elif obj["rgb"] is not None:
        colors = _colors_u8(obj["rgb"])
    faces = obj["f"] if len(obj["f"]) else None
    return Scan(points=obj["v"].astype(np.float32), colors=colors, faces=faces)


def _read_4ddress_pkl(path: Path) -> Scan:
    data = load_pickle(path, "4D-DRESS scan", ScanError)
    if not isinstance(data, dict) or "vertices" not in data:
        raise ScanError(f"4D-DRESS scan {path}", expected="a dict with 'vertices', 'faces'",
                        got=type(data).__name__ if not isinstance(data, dict)
                        else f"keys {sorted(data)}")
    points = np.asarray(data["vertices"], dtype=np.float32)
    faces = np.asarray(data["faces"], dtype=np.int64) if "faces" in data else None
    colors = _colors_u8(data.get("colors"))
    if colors is None and "uvs" in data:
        atlas = path.with_name(path.name.replace("mesh-f", "atlas-f"))
        if atlas.is_file():
            image = load_texture(atlas, origin="bottom-left")
            colors = np.clip(np.round(sample_texture(image, np.asarray(data["uvs"]))), 0,
                             255).astype(np.uint8)
    normals = data.get("normals")
    return Scan(points=points, colors=colors, faces=faces,
                normals=None if normals is None else np.asarray(normals, dtype=np.float32))


# ----- writers ----------------------------------------------------------------------------
def write_scan_ply(path: str | os.PathLike, scan: Scan) -> None:
    """Binary little-endian PLY with every present attribute (positions as stored)."""
    n = scan.num_points
    fields: list[tuple[str, str, str]] = [("x", "<f4", "float"), ("y", "<f4", "float"),
                                          ("z", "<f4", "float")]
    if scan.normals is not None:
        fields += [("nx", "<f4", "float"), ("ny", "<f4", "float"), ("nz", "<f4", "float")]
    if scan.colors is not None:
        fields += [("red", "u1", "uchar"), ("green", "u1", "uchar"), ("blue", "u1", "uchar")]
    if scan.labels is not None:
        fields += [("label", "<i4", "int")]
    vertex = np.empty(n, dtype=[(name, dt) for name, dt, _ in fields])
    for i, key in enumerate("xyz"):
        vertex[key] = scan.points[:, i]
    if scan.normals is not None:
        for i, key in enumerate(("nx", "ny", "nz")):
            vertex[key] = scan.normals[:, i]
    if scan.colors is not None:
        for i, key in enumerate(("red", "green", "blue")):
            vertex[key] = scan.colors[:, i]
    if scan.labels is not None:
        vertex["label"] = scan.labels
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {ply} {name}" for name, _, ply in fields]
    body = vertex.tobytes()
    if scan.faces is not None:
        face = np.empty(len(scan.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        face["n"], face["i"] = 3, scan.faces
        header += [f"element face {len(scan.faces)}",
                   "property list uchar int vertex_indices"]
        body += face.tobytes()
    header.append("end_header\n")
    with atomic_path(path) as tmp:
        tmp.write_bytes("\n".join(header).encode("ascii") + body)


def write_scan_npz(path: str | os.PathLike, scan: Scan) -> None:
    arrays = {"points": scan.points.astype(np.float32)}
    for key in ("colors", "normals", "faces", "labels"):
        if getattr(scan, key) is not None:
            arrays[key] = getattr(scan, key)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as handle:
            np.savez(handle, **arrays)
