"""Multi-cloth alignment against the synthetic ground truth (``clothcap evaluate``).

Per frame and part (the skin and every garment):

- ``scan_to_mesh_mm_<part>``: mean distance of the true scan points of that class (outliers
  left out) to the tracked part;
- ``ring_error_mm_<garment>__<ring>``: symmetric mean distance between the part's ring and the
  true hem (segmentation/rings; a hem hidden under an outer garment is measured against that
  garment's hem, and ``ring_hidden_<garment>__<ring>`` says so);
- ``drift_mm_<garment>``: tangential drift. Every part vertex within 1 cm of the true garment in
  the first frame is tied to its closest point there (face and barycentrics of the generator's
  garment mesh, whose topology is fixed over time); in frame k that material point is where the
  vertex should be, and the drift is the mean of the difference's component tangent to the true
  surface. ``single_mesh_drift_mm_<garment>`` measures the single-mesh alignment A_k the same
  way (its vertices labelled as the garment in the first frame): the paper's claim (Fig. 5) is
  that the multi-cloth alignment slides less. The single mesh has no vertex within 1 cm of a
  loose hem (it bridges the gap there), so ``drift_common_mm_<garment>`` and
  ``single_mesh_drift_common_mm_<garment>`` compare both on the true faces both are tied to;
- ``penetration_ok_<garment>``: the share of the garment's vertices that are not deeper than
  5 mm inside the true body, and ``penetration_p99_mm_<garment>``;
- ``flipped_faces_<part>``: the part's triangles whose normal turned by more than 90 degrees
  from the posed template's C(L_bar, theta_k), recomputed from the written meshes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..body import BodyModel
from ..errors import ClothCapError
from ..geometry.closest import closest_on_mesh, face_normals, penetration_depth
from ..geometry.metrics import flipped_faces, scan_to_mesh
from ..geometry.topology import surface_face_mask
from ..io.layout import (GROUND_TRUTH, artifact_path, ground_truth_dir, ground_truth_path,
                         stage_manifest)
from ..io.sequence import load_sequence
from .segmentation import curve_distance_mm, outer_sheets, true_hems

TIE_RADIUS = 0.01          # m: part vertices farther from the true garment are not tied
PENETRATION_LIMIT = 0.005  # m


def tangential_drift_mm(tracked: np.ndarray, face: np.ndarray, bary: np.ndarray,
                        true_vertices: np.ndarray, true_faces: np.ndarray) -> float:
    """Mean tangential distance (mm) of ``tracked`` (n, 3) vertices from their material points
    ``(face, bary)`` on the true mesh ``true_vertices`` of this frame."""
    target = np.einsum("nk,nkj->nj", bary, true_vertices[true_faces[face]])
    normal = face_normals(true_vertices, true_faces)[face]
    diff = tracked - target
    tangent = diff - (diff * normal).sum(1, keepdims=True) * normal
    return float(np.linalg.norm(tangent, axis=1).mean() * 1e3)


@dataclass
class _Template:
    """What the evaluation needs of the multi-cloth template (``garments/template.npz``)."""

    names: list[str]
    faces: dict[str, np.ndarray]
    rings: dict[str, dict[str, np.ndarray]]
    rest: dict[str, np.ndarray]
    weights: dict[str, np.ndarray]
    source: dict[str, np.ndarray]
    betas: np.ndarray

    @classmethod
    def read(cls, out: Path) -> "_Template":
        with np.load(artifact_path(out, "track_garments", "template")) as t:
            names = [str(n) for n in t["part_names"]]
            return cls(names, {p: t[f"{p}__faces"].astype(np.int64) for p in names},
                       {p: {k.split("__ring__", 1)[1]: t[k].astype(np.int64) for k in t.files
                            if k.startswith(f"{p}__ring__")} for p in names},
                       {p: t[f"{p}__rest"].astype(np.float64) for p in names},
                       {p: t[f"{p}__weights"].astype(np.float64) for p in names},
                       {p: t[f"{p}__source"].astype(np.int64) for p in names},
                       t["betas"].astype(np.float64))

    def posed(self, model: BodyModel, part: str, pose: np.ndarray, transl: np.ndarray
              ) -> torch.Tensor:
        """C(L_bar, theta) + transl of one part (V_p, 3): the posed template."""
        ref = model.v_template
        t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa
        with torch.no_grad():
            return model.pose_points(t(self.rest[part]), t(self.weights[part])[0],
                                     torch.as_tensor(self.source[part], device=ref.device),
                                     t(self.betas), t(pose), t(transl))[0]


@dataclass
class _Truth:
    """The ground truth's hems and garment meshes (their outer sheets) of the subject."""

    rings: dict[tuple[str, str], np.ndarray]
    faces: dict[str, np.ndarray]

    @classmethod
    def read(cls, gt_dir: Path, names: list[str], template: _Template) -> "_Truth":
        with np.load(gt_dir / GROUND_TRUTH["subject"]) as subject:
            rings = {(g, r): subject[f"garment_{g}_ring_{r}"] for g in names[1:]
                     for r in template.rings.get(g, {}) if f"garment_{g}_ring_{r}" in subject}
            faces = outer_sheets(subject, names[1:])
        return cls(rings, faces)


def _ties(part: np.ndarray, single: np.ndarray, label_ids: np.ndarray, true_outer: np.ndarray,
          true_faces: np.ndarray) -> tuple[np.ndarray, ...]:
    """The first frame's ties of a garment's part vertices and of its single-mesh vertices
    (``label_ids``) to material points of the true garment: (ids, face, bary) of each."""
    face, bary, dist = closest_on_mesh(part, true_outer, true_faces)
    tied = dist < TIE_RADIUS
    s_face, s_bary, s_dist = closest_on_mesh(single[label_ids], true_outer, true_faces)
    s_tied = s_dist < TIE_RADIUS
    return (np.flatnonzero(tied), face[tied], bary[tied], label_ids[s_tied], s_face[s_tied],
            s_bary[s_tied])


def _drift(record: dict[str, Any], g: str, part: np.ndarray, single: np.ndarray,
           ties: tuple[np.ndarray, ...], true_outer: np.ndarray, true_faces: np.ndarray
           ) -> None:
    """The tangential drifts of garment ``g``'s part and single-mesh vertices, all and on
    the true faces both are tied to (like for like: the single mesh has no vertices within
    1 cm of a loose hem, where cloth moves most)."""
    ids, face, bary, s_ids, s_face, s_bary = ties
    record[f"drift_mm_{g}"] = tangential_drift_mm(part[ids], face, bary, true_outer, true_faces)
    record[f"single_mesh_drift_mm_{g}"] = tangential_drift_mm(single[s_ids], s_face, s_bary,
                                                              true_outer, true_faces)
    common = np.intersect1d(face, s_face)
    mine, theirs = np.isin(face, common), np.isin(s_face, common)
    record[f"drift_common_mm_{g}"] = tangential_drift_mm(part[ids[mine]], face[mine],
                                                         bary[mine], true_outer, true_faces)
    record[f"single_mesh_drift_common_mm_{g}"] = tangential_drift_mm(
        single[s_ids[theirs]], s_face[theirs], s_bary[theirs], true_outer, true_faces)


def _summary(frames: list[dict[str, Any]]) -> dict[str, Any]:
    keys = sorted({k for f in frames for k in f if k != "frame_id"
                   and not k.startswith("ring_hidden_")})
    summary = {k: {"mean": float(np.nanmean([f.get(k, np.nan) for f in frames])),
                   "min": float(np.nanmin([f.get(k, np.nan) for f in frames])),
                   "max": float(np.nanmax([f.get(k, np.nan) for f in frames])),
                   "last": float(frames[-1].get(k, np.nan))} for k in keys}
    hidden_rings = sorted({k[len("ring_hidden_"):] for f in frames for k, v in f.items()
                           if k.startswith("ring_hidden_") and v})
    return {"frames": frames, "summary": summary, "frames_evaluated": len(frames),
            "hidden_rings": hidden_rings}


def evaluate_garments(out: str | Path, truth: str | Path, model: BodyModel) -> dict[str, Any]:
    out, truth = Path(out), Path(truth)
    run_path = stage_manifest(out, "track_garments")
    if not run_path.is_file():
        raise ClothCapError(f"no multi-cloth alignment in {out}",
                            fix="run `clothcap track-garments` first")
    run = json.loads(run_path.read_text())
    seq = load_sequence(run["input"]["manifest"])
    names = run["label_set"]["names"]
    gt_dir = ground_truth_dir(truth)
    template = _Template.read(out)
    true = _Truth.read(gt_dir, names, template)
    data = model.data
    body_faces = data.faces[surface_face_mask(data.faces, data.interior_mask)].astype(np.int64)
    done = [f["frame_id"] for f in run["frames"] if f["status"] == "done"]
    if not done:
        raise ClothCapError(f"no tracked frames in {out}", fix="run `clothcap track-garments`")
    with np.load(artifact_path(out, "segment", "segmentation", done[0])) as seg:
        first_labels = seg["vertex_labels"].astype(np.int64)
    ties: dict[str, tuple[np.ndarray, ...]] = {}
    frames = []
    for index, entry in enumerate(seq.frames):
        frame_id = entry.frame_id
        if frame_id not in done:
            continue
        with np.load(ground_truth_path(gt_dir, frame_id)) as gt:
            gt_labels = gt["labels"].astype(np.int64)
            garment_vertices = {g: gt[f"garment_{g}"].astype(np.float64) for g in names[1:]}
            true_body = gt["body_vertices"].astype(np.float64)
        with np.load(artifact_path(out, "track_garments", "garments", frame_id)) as fit:
            parts = {p: fit[f"{p}__vertices"].astype(np.float64) for p in template.names}
            pose, transl = fit["pose"], fit["transl"]
        with np.load(artifact_path(out, "align", "alignment", frame_id)) as fit:
            single = fit["vertices"].astype(np.float64)
        points = seq.read_frame(index).points.astype(np.float64)
        keep = gt_labels >= 0
        record: dict[str, Any] = {"frame_id": frame_id}
        for label, name in enumerate(names):
            if name not in parts:
                continue
            mine = torch.as_tensor(points[keep & (gt_labels == label)])
            faces = torch.as_tensor(template.faces[name])
            if len(mine):
                record[f"scan_to_mesh_mm_{name}"] = float(scan_to_mesh(
                    mine, torch.as_tensor(parts[name]), faces).mean() * 1e3)
            reference = template.posed(model, name, pose, transl)
            record[f"flipped_faces_{name}"] = flipped_faces(
                torch.as_tensor(parts[name], dtype=reference.dtype), reference, faces)
        curves, hidden = true_hems(names, true.rings, garment_vertices, points[keep],
                                   gt_labels[keep], true.faces)
        for (g, r), curve in curves.items():
            ring = template.rings[g][r]
            record[f"ring_error_mm_{g}__{r}"] = curve_distance_mm(parts[g][ring], curve)
            record[f"ring_hidden_{g}__{r}"] = bool(hidden[(g, r)])
        for label, g in enumerate(names[1:], start=1):
            if g not in parts:
                continue
            if g not in ties:   # the first frame ties vertices to material points
                ties[g] = _ties(parts[g], single, np.flatnonzero(first_labels == label),
                                garment_vertices[g], true.faces[g])
            _drift(record, g, parts[g], single, ties[g], garment_vertices[g], true.faces[g])
            depth, _ = penetration_depth(parts[g], true_body, body_faces)
            record[f"penetration_ok_{g}"] = float((depth <= PENETRATION_LIMIT).mean())
            record[f"penetration_p99_mm_{g}"] = float(np.quantile(depth, 0.99) * 1e3)
        frames.append(record)
    return _summary(frames)


