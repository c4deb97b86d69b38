"""4D scan sequences on disk: the ``sequence.json`` manifest, importing folders, validation.

A sequence is a folder of per-frame scans described by ``sequence.json``
(``data_schema/sequence.schema.json``): fps, the units and up axis of the files, and per frame
its id (from the file name: the last group of digits, gaps allowed) and scan path. Real dataset
layouts are read in place: ``clothcap import`` writes the manifest for a plain folder of frames,
a BUFF sequence folder or a 4D-DRESS take.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ClothCapError
from .scans import (SCAN_FORMATS, Scan, check_scan, guess_units, read_scan,
                    read_scan_raw, scan_format_of)
from .pickles import load_pickle
from .schema import SchemaError, validate
from .writer import write_json

MANIFEST_NAME = "sequence.json"
SCHEMA_VERSION = "1.0"
_SCAN_SUFFIXES = (".ply", ".obj", ".npz", ".pkl")


class SequenceError(ClothCapError):
    """A sequence folder or manifest is missing or inconsistent."""


def frame_id_from_name(name: str) -> int:
    """The last group of digits in a file name's stem: ``shortlong_hips.000001.ply`` -> 1,
    ``mesh-f00011.pkl`` -> 11, ``Frame000042.obj`` -> 42."""
    stem = Path(name).name.split(".")
    stem = ".".join(stem[:-1]) if len(stem) > 1 else stem[0]
    match = re.search(r"(\d+)(?!.*\d)", stem)
    if match is None:
        raise SequenceError(f"no frame number in file name {name!r}",
                            expected="a name with digits, e.g. frame_000012.ply")
    return int(match.group(1))


@dataclass(frozen=True)
class FrameEntry:
    """One frame of a manifest (paths resolved against the manifest's root)."""

    index: int
    frame_id: int
    time: float
    scan: Path
    format: str
    texture: Path | None = None
    texture_origin: str = "top-left"
    labels: Path | None = None
    body: Path | None = None


@dataclass(frozen=True)
class Sequence:
    """A validated ``sequence.json``."""

    manifest: Path
    root: Path
    name: str
    fps: float
    units: str
    up_axis: str
    frames: tuple[FrameEntry, ...]
    to_canonical: np.ndarray | None = None
    label_names: tuple[str, ...] | None = None
    garments: str | None = None
    ground_truth: Path | None = None
    minimal_scan: FrameEntry | None = None
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    def read_frame(self, index: int, check: bool = True) -> Scan:
        """The scan of frame ``index`` (position in the manifest) in metres, +Y up, with its
        labels when the manifest names them."""
        return self.read_entry(self.frames[index], check)

    def read_minimal_scan(self, check: bool = True) -> Scan:
        """The minimally clothed scan the manifest names (metres, +Y up)."""
        if self.minimal_scan is None:
            raise SequenceError(f"{self.manifest} names no minimal_scan",
                                fix="pass the minimally clothed scan with --mcs-scan, or "
                                    "estimate the shape from the sequence")
        return self.read_entry(self.minimal_scan, check)

    def read_entry(self, entry: FrameEntry, check: bool = True) -> Scan:
        scan = read_scan(entry.scan, entry.format, units=self.units, up_axis=self.up_axis,
                         texture=entry.texture, texture_origin=entry.texture_origin,
                         to_canonical_matrix=self.to_canonical, check=check)
        if entry.labels is not None:
            scan.labels = read_labels(entry.labels, scan.num_points)
        return scan


def read_labels(path: Path, num_points: int) -> np.ndarray:
    """Per-point labels from ``.npy`` (N,), ``.npz`` ('labels') or 4D-DRESS ``.pkl``
    ({'scan_labels'}); their count must match the scan."""
    if not path.is_file():
        raise SequenceError(f"label file {path} does not exist", fix="fix the manifest")
    if path.suffix == ".npy":
        labels = np.load(path)
    elif path.suffix == ".npz":
        with np.load(path) as data:
            labels = data["labels"]
    else:
        data = load_pickle(path, "label file", SequenceError)
        if not isinstance(data, dict) or "scan_labels" not in data:
            raise SequenceError(f"label file {path}", expected="a dict with 'scan_labels'",
                                got=type(data).__name__ if not isinstance(data, dict)
                                else f"keys {sorted(data)}")
        labels = data["scan_labels"]
    labels = np.asarray(labels).astype(np.int32).reshape(-1)
    if len(labels) != num_points:
        raise SequenceError(f"labels {path} do not match their scan",
                            expected=f"{num_points} labels (one per scan point)",
                            got=f"{len(labels)}")
    return labels


#: folders (os.pathsep-separated) a manifest's ``root`` may point into besides its own folder
DATA_ROOTS_VARIABLE = "CLOTHCAP_DATA_ROOTS"


def manifest_root(manifest: Path, root: str) -> Path:
    """The folder a manifest's relative paths start from: ``root`` (relative to the manifest's
    folder, or absolute). A manifest is data, perhaps from elsewhere: its ``root`` may only lie
    inside the manifest's own folder or inside a folder listed in ``$CLOTHCAP_DATA_ROOTS``, so
    that a manifest cannot make the pipeline read (and copy into its outputs) files elsewhere.
    """
    path = Path(root)
    path = path if path.is_absolute() else manifest.parent / path
    resolved = path.resolve()
    allowed = [manifest.parent.resolve()] + [
        Path(p).resolve() for p in os.environ.get(DATA_ROOTS_VARIABLE, "").split(os.pathsep)
        if p.strip()]
    if not any(resolved == a or resolved.is_relative_to(a) for a in allowed):
        raise SequenceError(
            f"{manifest}: its root {root!r} lies outside the manifest's folder",
            expected=f"a root inside {manifest.parent} or inside a folder of "
                     f"${DATA_ROOTS_VARIABLE}", got=str(resolved),
            fix=f"if you trust this manifest, allow the dataset folder: export "
                f"{DATA_ROOTS_VARIABLE}={resolved}")
    return path


def load_sequence(path: str | os.PathLike) -> Sequence:
    """Read and validate ``sequence.json`` (``path`` is the file or its folder)."""
    path = Path(path)
    manifest = path / MANIFEST_NAME if path.is_dir() else path
    if not manifest.is_file():
        raise SequenceError(f"no {MANIFEST_NAME} in {path}",
                            fix=f"run `clothcap import {path}` to write one")
    try:
        raw = json.loads(manifest.read_text())
    except json.JSONDecodeError as exc:
        raise SequenceError(f"{manifest} is not valid JSON", got=str(exc)) from exc
    validate(raw, "sequence", str(manifest))
    root = manifest_root(manifest, raw.get("root", "."))
    fps = float(raw["fps"])
    def entry(index: int, frame_id: int, time: float, scan: dict[str, Any],
              item: dict[str, Any]) -> FrameEntry:
        return FrameEntry(
            index=index, frame_id=frame_id, time=time, scan=root / scan["path"],
            format=scan["format"],
            texture=root / scan["texture"] if "texture" in scan else None,
            texture_origin=scan.get("texture_origin", "top-left"),
            labels=root / item["labels"] if "labels" in item else None,
            body=root / item["body"] if "body" in item else None)

    frames = [entry(index, int(item["frame_id"]), float(item.get("time", item["frame_id"] / fps)),
                    item["scan"], item) for index, item in enumerate(raw["frames"])]
    minimal = entry(-1, -1, 0.0, raw["minimal_scan"], {}) if "minimal_scan" in raw else None
    ids = [f.frame_id for f in frames]
    if len(set(ids)) != len(ids) or ids != sorted(ids):
        raise SequenceError(f"{manifest}: frame ids must be unique and increasing",
                            got=str(ids[:20]))
    label_set = raw.get("label_set")
    return Sequence(
        manifest=manifest, root=root, name=raw.get("name", manifest.parent.name), fps=fps,
        units=raw["units"], up_axis=raw["up_axis"], frames=tuple(frames),
        to_canonical=np.asarray(raw["to_canonical"]) if "to_canonical" in raw else None,
        label_names=tuple(label_set["names"]) if label_set else None,
        garments=raw.get("garments"),
        ground_truth=root / raw["ground_truth"] if "ground_truth" in raw else None,
        minimal_scan=minimal, raw=raw)


# ----- import -----------------------------------------------------------------------------
def _scan_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in _SCAN_SUFFIXES
             and not p.name.startswith("atlas-f")]
    return sorted(files, key=lambda p: frame_id_from_name(p.name))


def detect_layout(folder: Path) -> str:
    if (folder / "Meshes_pkl").is_dir():
        return "4D-DRESS"
    if (folder / "meshes_pkl").is_dir():
        return "X-Humans"
    if list(folder.glob("*.[0-9][0-9][0-9][0-9][0-9][0-9].ply")):
        return "BUFF"
    return "generic"


def import_folder(folder: str | os.PathLike, units: str | None = None, fps: float = 60.0,
                  up_axis: str | None = None, layout: str = "auto",
                  write: bool = True) -> dict[str, Any]:
    """Build (and by default write into ``folder``) a ``sequence.json`` for a folder of frames.

    Layouts: ``generic`` (scans in the folder or its ``scans/``; ``labels/<stem>.npy`` picked up
    when present), ``BUFF`` (``<name>.<%06d>.ply``, mm, +Y up), ``4D-DRESS`` (a take folder:
    ``Meshes_pkl/mesh-f*.pkl``, ``Semantic/labels/label-f*.pkl``, ``basic_info.pkl``
    rotation, m, +Y up) and ``X-Humans`` (``meshes_pkl/mesh-f*.pkl``, m). Units not given are
    guessed from the first frame's height.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise SequenceError(f"{folder} is not a folder", fix="pass the sequence folder")
    layout = detect_layout(folder) if layout == "auto" else layout
    manifest: dict[str, Any] = {"schema_version": SCHEMA_VERSION, "name": folder.name,
                                "fps": fps, "source": {"dataset": layout}}
    frames: list[dict[str, Any]] = []
    if layout in ("4D-DRESS", "X-Humans"):
        units, up_axis = units or "m", up_axis or "+y"
        info = folder / "basic_info.pkl"
        if info.is_file():
            data = load_pickle(info, "take information", SequenceError)
            rotation = data.get("rotation") if isinstance(data, dict) else None
            if rotation is not None:
                matrix = np.eye(4)
                matrix[:3, :3] = np.asarray(rotation)
                manifest["to_canonical"] = matrix.tolist()
        if layout == "4D-DRESS":
            manifest["label_set"] = {"names": ["skin", "hair", "shoe", "upper", "lower",
                                               "outer"]}
        meshes = folder / ("Meshes_pkl" if layout == "4D-DRESS" else "meshes_pkl")
        fmt = "pkl-4ddress" if layout == "4D-DRESS" else "pkl-xhumans"
        for path in _scan_files(meshes):
            entry: dict[str, Any] = {"frame_id": frame_id_from_name(path.name),
                                     "scan": {"path": str(path.relative_to(folder)),
                                              "format": fmt}}
            label = folder / "Semantic" / "labels" / path.name.replace("mesh-f", "label-f")
            if label.is_file():
                entry["labels"] = str(label.relative_to(folder))
            frames.append(entry)
    else:
        if layout == "BUFF":
            units, up_axis = units or "mm", up_axis or "+y"
        scan_dir = folder / "scans" if (folder / "scans").is_dir() else folder
        for path in _scan_files(scan_dir):
            entry = {"frame_id": frame_id_from_name(path.name),
                     "scan": {"path": str(path.relative_to(folder)),
                              "format": scan_format_of(path)}}
            label = folder / "labels" / (path.stem + ".npy")
            if label.is_file():
                entry["labels"] = str(label.relative_to(folder))
            frames.append(entry)
    if not frames:
        raise SequenceError(f"no scan files in {folder}",
                            expected=f"files ending in {', '.join(_SCAN_SUFFIXES)}")
    ids = [f["frame_id"] for f in frames]
    if len(set(ids)) != len(ids):
        raise SequenceError(f"two files in {folder} have the same frame number",
                            got=str(sorted(i for i in ids if ids.count(i) > 1)[:10]))
    up_axis = up_axis or "+y"
    if units is None:
        first = read_scan_raw(folder / frames[0]["scan"]["path"], frames[0]["scan"]["format"])
        units = guess_units(first.points, up_axis)
        if units is None:
            raise SequenceError(f"cannot tell the units of {first.path}",
                                expected="a person 0.5-2.6 m tall in m, cm or mm",
                                got=f"extent {np.ptp(first.points[:, 'xyz'.index(up_axis[1])]):.4g}"
                                " along the up axis", fix="pass --units and --up-axis")
    manifest.update(units=units, up_axis=up_axis, frames=frames)
    validate(manifest, "sequence", "the imported manifest")
    if write:
        write_json(folder / MANIFEST_NAME, manifest)
    return manifest


# ----- validation -------------------------------------------------------------------------
@dataclass(frozen=True)
class Problem:
    where: str
    what: str
    fix: str

    def __str__(self) -> str:
        return f"{self.where}: {self.what} (fix: {self.fix})"


def validate_sequence(path: str | os.PathLike) -> list[Problem]:
    """Every problem of a sequence folder: the manifest against the schema, then each frame's
    files (exists, parses, non-empty, finite, plausible height for the declared units, labels
    matching the scan). An empty list means clean."""
    path = Path(path)
    try:
        seq = load_sequence(path)
    except (SchemaError, SequenceError) as exc:
        return [Problem(str(path / MANIFEST_NAME) if path.is_dir() else str(path),
                        exc.what + (f"; {exc.got}" if exc.got else ""),
                        exc.fix or "fix the manifest against data_schema/sequence.schema.json")]
    problems: list[Problem] = []
    for entry in seq.frames:
        where = f"frame {entry.frame_id} ({entry.scan})"
        try:
            scan = read_scan(entry.scan, entry.format, units=seq.units, up_axis=seq.up_axis,
                             texture=entry.texture, texture_origin=entry.texture_origin,
                             to_canonical_matrix=seq.to_canonical, check=False)
            check_scan(scan, seq.units)
            if entry.labels is not None:
                read_labels(entry.labels, scan.num_points)
        except ClothCapError as exc:   # ScanError, SequenceError, UntrustedPickleError
            problems.append(Problem(where, exc.what + (f"; got {exc.got}" if exc.got else ""),
                                    exc.fix or "re-export the frame"))
    return problems


__all__ = ["FrameEntry", "MANIFEST_NAME", "Problem", "SCAN_FORMATS", "Sequence", "SequenceError",
           "frame_id_from_name", "import_folder", "load_sequence", "read_labels",
           "validate_sequence"]
