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
- ``flipped_faces_<part>``: from the run's own record (against the posed template).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..body import BodyModel
from ..errors import ClothCapError
from ..geometry.closest import closest_on_mesh, face_normals, penetration_depth
from ..geometry.metrics import scan_to_mesh
from ..geometry.topology import surface_face_mask
from ..io.layout import stage_manifest
from ..io.sequence import load_sequence
from .segmentation import curve_distance_mm, true_hems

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


def evaluate_garments(out: str | Path, truth: str | Path, model: BodyModel) -> dict[str, Any]:
    out, truth = Path(out), Path(truth)
    run_path = stage_manifest(out, "track_garments")
    if not run_path.is_file():
        raise ClothCapError(f"no multi-cloth alignment in {out}",
                            fix="run `clothcap track-garments` first")
    run = json.loads(run_path.read_text())
    seq = load_sequence(run["input"]["manifest"])
    names = run["label_set"]["names"]
    gt_dir = truth if (truth / "subject.npz").is_file() else truth / "ground_truth"
    with np.load(out / "garments" / "template.npz") as template:
        part_names = [str(n) for n in template["part_names"]]
        part_rings = {p: [k.split("__ring__", 1)[1] for k in template.files
                          if k.startswith(f"{p}__ring__")] for p in part_names}
        faces = {p: template[f"{p}__faces"].astype(np.int64) for p in part_names}
    with np.load(gt_dir / "subject.npz") as subject:
        true_rings = {(g, r): subject[f"garment_{g}_ring_{r}"] for g in names[1:]
                      for r in part_rings.get(g, []) if f"garment_{g}_ring_{r}" in subject}
        sheets = {g: subject[f"garment_{g}_sheet"] for g in names[1:]}
        true_faces = {g: subject[f"garment_{g}_faces"][sheets[g] == 0].astype(np.int64)
                      for g in names[1:]}
    data = model.data
    body_faces = data.faces[surface_face_mask(data.faces, data.interior_mask)].astype(np.int64)
    done = [f["frame_id"] for f in run["frames"] if f["status"] == "done"]
    if not done:
        raise ClothCapError(f"no tracked frames in {out}", fix="run `clothcap track-garments`")
    first = done[0]
    with np.load(out / "segmentation" / "frames" / f"frame_{first:06d}.npz") as seg:
        first_labels = seg["vertex_labels"].astype(np.int64)
    ties: dict[str, tuple[np.ndarray, ...]] = {}
    frames = []
    status = {f["frame_id"]: f for f in run["frames"]}
    for index, entry in enumerate(seq.frames):
        frame_id = entry.frame_id
        if frame_id not in done:
            continue
        with np.load(gt_dir / "frames" / f"frame_{frame_id:06d}.npz") as gt:
            gt_labels = gt["labels"].astype(np.int64)
            garment_vertices = {g: gt[f"garment_{g}"].astype(np.float64) for g in names[1:]}
            true_body = gt["body_vertices"].astype(np.float64)
        with np.load(out / "garments" / "frames" / f"frame_{frame_id:06d}.npz") as fit:
            parts = {p: fit[f"{p}__vertices"].astype(np.float64) for p in part_names}
        with np.load(out / "alignment" / "frames" / f"frame_{frame_id:06d}.npz") as fit:
            single = fit["vertices"].astype(np.float64)
        points = seq.read_frame(index).points.astype(np.float64)
        keep = gt_labels >= 0
        record: dict[str, Any] = {"frame_id": frame_id}
        for label, name in enumerate(names):
            if name not in parts:
                continue
            mine = torch.as_tensor(points[keep & (gt_labels == label)])
            if len(mine):
                record[f"scan_to_mesh_mm_{name}"] = float(scan_to_mesh(
                    mine, torch.as_tensor(parts[name]), torch.as_tensor(faces[name])).mean()
                    * 1e3)
            record[f"flipped_faces_{name}"] = status[frame_id]["metrics"].get(
                f"{name}__flipped_faces", float("nan"))
        curves, hidden = true_hems(names, true_rings, garment_vertices, points[keep],
                                   gt_labels[keep])
        with np.load(out / "garments" / "template.npz") as template:
            for (g, r), curve in curves.items():
                ring = template[f"{g}__ring__{r}"].astype(np.int64)
                record[f"ring_error_mm_{g}__{r}"] = curve_distance_mm(parts[g][ring], curve)
                record[f"ring_hidden_{g}__{r}"] = bool(hidden[(g, r)])
        for label, g in enumerate(names[1:], start=1):
            if g not in parts:
                continue
            true_outer = garment_vertices[g]
            if g not in ties:   # the first frame ties vertices to material points
                face, bary, dist = closest_on_mesh(parts[g], true_outer, true_faces[g])
                tied = dist < TIE_RADIUS
                ids = np.flatnonzero(first_labels == label)
                s_face, s_bary, s_dist = closest_on_mesh(single[ids], true_outer, true_faces[g])
                s_tied = s_dist < TIE_RADIUS
                ties[g] = (np.flatnonzero(tied), face[tied], bary[tied], ids[s_tied],
                           s_face[s_tied], s_bary[s_tied])
            ids, face, bary, s_ids, s_face, s_bary = ties[g]
            record[f"drift_mm_{g}"] = tangential_drift_mm(parts[g][ids], face, bary,
                                                          true_outer, true_faces[g])
            record[f"single_mesh_drift_mm_{g}"] = tangential_drift_mm(
                single[s_ids], s_face, s_bary, true_outer, true_faces[g])
            # like for like: only the cloth both alignments are tied to (the single mesh has
            # no vertices within 1 cm of a loose hem, where cloth moves most)
            common = np.intersect1d(face, s_face)
            mine, theirs = np.isin(face, common), np.isin(s_face, common)
            record[f"drift_common_mm_{g}"] = tangential_drift_mm(
                parts[g][ids[mine]], face[mine], bary[mine], true_outer, true_faces[g])
            record[f"single_mesh_drift_common_mm_{g}"] = tangential_drift_mm(
                single[s_ids[theirs]], s_face[theirs], s_bary[theirs], true_outer,
                true_faces[g])
            depth, _ = penetration_depth(parts[g], true_body, body_faces)
            record[f"penetration_ok_{g}"] = float((depth <= PENETRATION_LIMIT).mean())
            record[f"penetration_p99_mm_{g}"] = float(np.quantile(depth, 0.99) * 1e3)
        frames.append(record)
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
