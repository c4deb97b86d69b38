"""Segmentation against the synthetic ground truth, or against the scans' own label files
such as 4D-DRESS's (``clothcap evaluate``).

Per frame, over the scan points that are not outliers in the ground truth:

- accuracy: the share of points whose label is right (an unlabelled point, -1, is wrong);
- IoU per class and their mean;
- rings: for every ring of the garment configuration, whether it was found and correctly
  named (its vertices on A_k lie closer to the true hem of that name than to any other true hem)
  and its error ``ring_error_mm_<garment>__<ring>``: the mean of the two directed mean distances
  (mm) between the ring's vertices on A_k and the true hem curve. At a loose hem this includes
  the single mesh's bridging of the gap between cloth and body (paper Fig. 5), which the
  multi-cloth stage removes by fitting the rings to the scan.
  A true hem hidden under an outer garment (the waist of trousers under a shirt) cannot be seen
  by any scanner; the visible boundary there is the outer garment's hem, so that is the curve
  the ring is measured against. A hem is hidden where most of it lies under an outer garment's
  outer sheet, or where the scan does not show it as its garment.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from pykdtree.kdtree import KDTree

from ..errors import ClothCapError
from ..geometry.closest import SurfaceIndex
from ..io.layout import (GROUND_TRUTH, artifact_path, ground_truth_dir, ground_truth_path,
                         stage_manifest)
from ..io.sequence import load_sequence


def _densify(curve: np.ndarray, step: float = 0.001) -> np.ndarray:
    """A closed polyline ``(n, 3)`` resampled every ``step`` metres."""
    closed = np.vstack([curve, curve[:1]])
    out = []
    for a, b in zip(closed[:-1], closed[1:]):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out.append(a + (b - a) * (np.arange(n)[:, None] / n))
    return np.vstack(out)


def curve_distance_mm(ring: np.ndarray, truth: np.ndarray) -> float:
    """Symmetric mean distance (mm) between two closed curves given by their vertices."""
    a, b = _densify(ring), _densify(truth)
    d_ab, _ = KDTree(b).query(a)
    d_ba, _ = KDTree(a).query(b)
    return float(0.5 * (d_ab.mean() + d_ba.mean()) * 1e3)


def _visible(curve: np.ndarray, label: int, points: np.ndarray, labels: np.ndarray) -> bool:
    """Whether most of a true hem is seen as its own garment: its nearest scan points within
    1 cm carry the garment's label."""
    dist, idx = KDTree(points).query(np.ascontiguousarray(curve))
    near = dist < 0.01
    return bool(near.mean() > 0.3 and (labels[idx[near]] == label).mean() > 0.5)


def _covered(curve: np.ndarray, label: int, names: list[str],
             surfaces: dict[str, SurfaceIndex], reach: float = 0.05) -> bool:
    """Whether most of a true hem lies under an outer garment (a later class): beneath its
    outer sheet (on the inner side of the closest point's outward normal) and within ``reach``
    of it (a layer's gap; 5 cm, like ``segment.assign_radius``). A shorts' waist 1 cm under a
    t-shirt's hem is covered, though the shorts show within 1 cm of it below that hem; a hem
    beyond the outer garment's edge has its closest point on that edge and is not."""
    for g in names[label + 1:]:
        if g not in surfaces:
            continue
        normal, dist, closest = surfaces[g].normal(curve)
        under = ((curve - closest) * normal).sum(1) < 0
        if (under & (dist < reach)).mean() > 0.5:
            return True
    return False


def true_hems(names: list[str], true_rings: dict[tuple[str, str], np.ndarray],
              garment_vertices: dict[str, np.ndarray], points: np.ndarray, labels: np.ndarray,
              outer_faces: dict[str, np.ndarray] | None = None
              ) -> tuple[dict[tuple[str, str], np.ndarray], dict[tuple[str, str], bool]]:
    """The true hem curve of every (garment, ring) in one frame, and whether it is hidden: a
    hem no scanner sees (under an outer garment's outer sheet, :func:`_covered`, or not shown
    as its garment by the scan) is replaced by the nearest seen hem of an outer garment, the
    boundary the scan shows there, or left out where the garment does not show next to that
    hem (then no boundary of it can be found). ``points``, ``labels``: the frame's true scan
    points and classes; ``outer_faces``: each garment's outer-sheet faces over its vertices
    (None: only the scan decides)."""
    curves, hidden = {}, {}
    surfaces = {g: SurfaceIndex(garment_vertices[g], f) for g, f in (outer_faces or {}).items()
                if any(names.index(k[0]) < names.index(g) for k in true_rings)}   # built once
    for (g, r), ring_ids in true_rings.items():
        curve, label = garment_vertices[g][ring_ids], names.index(g)
        hidden[(g, r)] = (not _visible(curve, label, points, labels)
                          or _covered(curve, label, names, surfaces))
    for (g, r), ring_ids in true_rings.items():
        curve = garment_vertices[g][ring_ids]
        label = names.index(g)
        if hidden[(g, r)]:
            outer = [k for k in true_rings if names.index(k[0]) > label and not hidden[k]]
            if outer:
                nearest = min(outer, key=lambda k: np.linalg.norm(
                    garment_vertices[k[0]][true_rings[k]].mean(0) - curve.mean(0)))
                curve = garment_vertices[nearest[0]][true_rings[nearest]]
                if not _borders(curve, label, points, labels):
                    continue    # no boundary of the garment shows there: a shirt's cuff
                    # under a jacket's sleeve, where the hand comes next
        curves[(g, r)] = curve
    return curves, hidden


def _borders(curve: np.ndarray, label: int, points: np.ndarray, labels: np.ndarray,
             radius: float = 0.03) -> bool:
    """Whether the garment ``label`` shows next to an outer garment's hem ``curve``: at least
    30% of the hem has one of its scan points within ``radius`` (trousers below a shirt's
    hem)."""
    mine = points[labels == label]
    if len(mine) == 0:
        return False
    dist, _ = KDTree(mine).query(np.ascontiguousarray(curve), distance_upper_bound=radius)
    return bool((dist < radius).mean() >= 0.3)


def outer_sheets(subject: Any, garments: list[str]) -> dict[str, np.ndarray]:
    """Each garment's outer-sheet faces (the generator's garments are two sheets and a rim)
    from the ground truth's subject file."""
    return {g: subject[f"garment_{g}_faces"][subject[f"garment_{g}_sheet"] == 0].astype(np.int64)
            for g in garments}


def label_scores(labels: np.ndarray, truth: np.ndarray, names: list[str]) -> dict[str, float]:
    """``accuracy`` (the share of points whose label is right; an unlabelled point, -1, is
    wrong), ``iou_<name>`` per class (1 for a class absent from both) and ``mean_iou``, over
    the points whose true label is not -1 (outliers). ``labels``, ``truth``: (N,) ints."""
    keep = truth >= 0
    scores = {"accuracy": float((labels[keep] == truth[keep]).mean())}
    ious = []
    for c, name in enumerate(names):
        inter = ((labels == c) & (truth == c) & keep).sum()
        union = (((labels == c) | (truth == c)) & keep).sum()
        scores[f"iou_{name}"] = float(inter / union) if union else 1.0
        ious.append(scores[f"iou_{name}"])
    scores["mean_iou"] = float(np.mean(ious))
    return scores


def evaluate_segmentation(out: str | Path, truth: str | Path) -> dict[str, Any]:
    out, truth = Path(out), Path(truth)
    run, garments, seq = _segmentation_run(out)
    names = garments["labels"]
    gt_dir = ground_truth_dir(truth)
    gt_info = json.loads((gt_dir / "gt.json").read_text())
    if list(gt_info["label_names"]) != list(names):
        raise ClothCapError("segmentation and ground truth label different classes",
                            expected=str(gt_info["label_names"]), got=str(names),
                            fix="segment with the configuration the sequence was made with")
    with np.load(gt_dir / GROUND_TRUTH["subject"]) as subject:
        true_rings = {(g, r): subject[f"garment_{g}_ring_{r}"] for g, r in garments["ring_table"]
                      if f"garment_{g}_ring_{r}" in subject}
        outer_faces = outer_sheets(subject, names[1:])
    frames = []
    for index, entry in enumerate(seq.frames):
        frame_id = entry.frame_id
        status = next((f for f in run["frames"] if f["frame_id"] == frame_id), None)
        if status is None or status["status"] != "done":
            continue
        with np.load(ground_truth_path(gt_dir, frame_id)) as gt:
            gt_labels = gt["labels"].astype(np.int64)
            garment_vertices = {g: gt[f"garment_{g}"] for g in names[1:]}
        with np.load(artifact_path(out, "segment", "segmentation", frame_id)) as seg:
            labels = seg["point_labels"].astype(np.int64)
            rings = {k[5:]: seg[k] for k in seg.files if k.startswith("ring_")}
        with np.load(artifact_path(out, "align", "alignment", frame_id)) as fit:
            aligned = fit["vertices"]
        points = seq.read_frame(index).points
        keep = gt_labels >= 0
        record: dict[str, Any] = {"frame_id": frame_id,
                                  **label_scores(labels, gt_labels, names)}
        curves, _ = true_hems(names, true_rings, garment_vertices, points[keep], gt_labels[keep],
                              outer_faces)
        found, errors = 0, []
        for (g, r), curve in curves.items():
            key = f"{g}__{r}"
            if key not in rings:
                continue
            error = curve_distance_mm(aligned[rings[key]], curve)
            record[f"ring_error_mm_{key}"] = error
            errors.append(error)
            others = [curve_distance_mm(aligned[rings[key]], c) for k, c in curves.items()
                      if k != (g, r) and not np.array_equal(c, curve)]
            found += error < min(others, default=np.inf)
        record["rings_expected"] = len(curves)
        record["rings_found_and_named"] = found
        record["ring_error_mean_mm"] = float(np.mean(errors)) if errors else float("nan")
        frames.append(record)
    all_rings = all(f["rings_found_and_named"] == f["rings_expected"] for f in frames)
    return {**_summary(out, frames), "all_rings_found_every_frame": all_rings}


def _segmentation_run(out: Path) -> tuple[dict[str, Any], dict[str, Any], Any]:
    """A segmentation's manifest, its ``garments.json`` and the sequence it segmented."""
    run_path = stage_manifest(out, "segment")
    if not run_path.is_file():
        raise ClothCapError(f"no segmentation in {out}", fix="run `clothcap segment` first")
    run = json.loads(run_path.read_text())
    garments = json.loads(artifact_path(out, "segment", "garments").read_text())
    return run, garments, load_sequence(run["input"]["manifest"])


def _summary(out: Path, frames: list[dict[str, Any]]) -> dict[str, Any]:
    if not frames:
        raise ClothCapError(f"no segmented frames in {out}", fix="run `clothcap segment` first")
    keys = sorted({k for f in frames for k in f if k != "frame_id"})
    summary = {k: {"mean": float(np.nanmean([f.get(k, np.nan) for f in frames])),
                   "min": float(np.nanmin([f.get(k, np.nan) for f in frames])),
                   "max": float(np.nanmax([f.get(k, np.nan) for f in frames]))} for k in keys}
    return {"frames": frames, "summary": summary, "frames_evaluated": len(frames)}


def evaluate_segmentation_labels(out: str | Path) -> dict[str, Any]:
    """The segmentation against the scans' own per-point label files (a 4D-DRESS take's
    ``Semantic/labels``, named in ``sequence.json``), classes matched by name through the
    manifest's ``label_set`` (4D-DRESS: skin, hair, shoe, upper, lower, outer).

    Per frame with a label file: ``accuracy`` and ``iou_<class>`` over the points whose class
    the garment configuration has; ``unmatched_share`` is the share of labelled points of
    classes it lacks (``unmatched_<class>`` each), which no segmentation can get right.
    """
    out = Path(out)
    run, garments, seq = _segmentation_run(out)
    names = garments["labels"]
    labelled = [e for e in seq.frames if e.labels is not None]
    if not labelled or seq.label_names is None:
        raise ClothCapError(f"{seq.manifest} names no per-point label files with class names",
                            expected="frames with 'labels' and a 'label_set' of class names "
                            "(clothcap import --layout 4D-DRESS writes both)",
                            got=f"{len(labelled)} labelled frames, label_set "
                                f"{list(seq.label_names) if seq.label_names else None}",
                            fix="import the take with its labels, or evaluate with --truth")
    to_ours = np.array([names.index(n) if n in names else -2 for n in seq.label_names])
    lacking = [n for n in seq.label_names if n not in names]
    done = {f["frame_id"] for f in run["frames"] if f["status"] == "done"}
    frames = []
    for entry in labelled:
        if entry.frame_id not in done:
            continue
        truth = seq.read_entry(entry, check=False).labels.astype(np.int64)
        if truth.max() >= len(to_ours):
            raise ClothCapError(f"labels of frame {entry.frame_id} ({entry.labels})",
                                expected=f"class ids below {len(to_ours)} "
                                         f"({list(seq.label_names)})", got=str(truth.max()),
                                fix="fix the manifest's label_set")
        mapped = np.where(truth >= 0, to_ours[np.maximum(truth, 0)], -1)
        with np.load(artifact_path(out, "segment", "segmentation", entry.frame_id)) as seg:
            labels = seg["point_labels"].astype(np.int64)
        known = truth >= 0
        record: dict[str, Any] = {"frame_id": entry.frame_id,
                                  **label_scores(labels, np.where(mapped >= 0, mapped, -1),
                                                 names),
                                  "unmatched_share": float((mapped[known] == -2).mean())}
        for n in lacking:
            record[f"unmatched_{n}"] = float((truth[known] == seq.label_names.index(n)).mean())
        frames.append(record)
    return {**_summary(out, frames), "label_names": list(seq.label_names),
            "classes_lacking": lacking}
