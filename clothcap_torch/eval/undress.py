"""Undressed shapes against the synthetic ground truth (``clothcap evaluate`` after
``clothcap undress``).

The truth is the generator's body (the same model and topology, with a detail field its shape
space cannot represent). Body vertices are *covered* where a garment was cut from them (the
garments' embeddings in ``subject.npz``) and *skin* elsewhere (interior vertices left out);
*visible_skin* is, per frame, the skin the scanner saw: skin vertices with a true skin scan
point of that frame within 2 mm, half the point spacing of a 150k-point scan (soles on the
floor, between the fingers and behind the ears
are not seen, and no data term can hold them).
Per frame, the mean distance (mm) of each estimated vertex to the true body's surface
(``*_mm``, the vertex-to-surface error BUFF and Zhang et al. 2017 report) and to its own true
vertex (``*_v2v_mm``, which adds correspondence error: a head turned by a degree or two moves
its vertices by millimetres along the surface) of

- ``undressed``: the posed undressed shape N_k (``OUT/undress``);
- ``single_mesh_model``: the single-mesh stage's model-only body M(beta, theta_k), fitted to
  the clothed scan (the biased estimate the paper compares against);

on covered and skin vertices; and once, in the rest pose, the MCS against the true rest body
(``mcs_rest_*``) and the single-mesh betas' shape T(beta) (``single_mesh_rest_*``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..body import BodyModel
from ..errors import ClothCapError
from ..geometry.closest import closest_on_mesh
from ..geometry.topology import surface_face_mask
from ..io.layout import (GROUND_TRUTH, artifact_path, ground_truth_dir, ground_truth_path,
                         stage_manifest)


def body_regions(subject: dict[str, np.ndarray], names: list[str], model: BodyModel
                 ) -> dict[str, np.ndarray]:
    """``covered`` and ``skin`` (V,) bool masks of the true body's vertices."""
    covered = np.zeros(model.num_vertices, bool)
    for g in names:
        key = f"garment_{g}_embedding"
        if key in subject:
            covered[subject[key][1]] = True
    usable = np.ones(model.num_vertices, bool) if model.data.interior_mask is None \
        else ~model.data.interior_mask
    return {"covered": covered & usable, "skin": ~covered & usable}


def visible_skin(regions: dict[str, np.ndarray], true_body: np.ndarray, gt: dict[str, np.ndarray],
                 radius: float = 0.002) -> np.ndarray:
    """(V,) bool: skin vertices of the true body within ``radius`` of a clean scan point the
    generator labelled skin (label 0, not an outlier)."""
    from pykdtree.kdtree import KDTree

    seen = gt["clean_points"][(gt["labels"] == 0) & ~gt["outlier"]].astype(np.float64)
    if not len(seen):
        return np.zeros(len(true_body), bool)
    dist, _ = KDTree(seen).query(true_body)
    return regions["skin"] & (dist < radius)


def _errors(estimate: np.ndarray, truth: np.ndarray, regions: dict[str, np.ndarray],
            prefix: str, faces: np.ndarray) -> dict[str, float]:
    v2v = np.linalg.norm(estimate - truth, axis=1) * 1e3
    surface = closest_on_mesh(estimate, truth, faces)[2] * 1e3
    out = {f"{prefix}_{r}_mm": float(surface[mask].mean()) for r, mask in regions.items()}
    out.update({f"{prefix}_{r}_v2v_mm": float(v2v[mask].mean()) for r, mask in regions.items()})
    return out


def evaluate_undress(out: str | Path, truth: str | Path, model: BodyModel) -> dict[str, Any]:
    out, truth = Path(out), Path(truth)
    run_path = stage_manifest(out, "undress")
    if not run_path.is_file():
        raise ClothCapError(f"no undressed shapes in {out}", fix="run `clothcap undress` first")
    run = json.loads(run_path.read_text())
    gt_dir = ground_truth_dir(truth)
    with np.load(gt_dir / GROUND_TRUTH["subject"]) as data:
        subject = dict(data)
    names = json.loads((gt_dir / "gt.json").read_text())["label_names"][1:]
    regions = body_regions(subject, names, model)
    data = model.data
    faces = data.faces[surface_face_mask(data.faces, data.interior_mask)].astype(np.int64)
    ref = model.v_template
    t = lambda a: torch.as_tensor(np.asarray(a), dtype=ref.dtype, device=ref.device)[None]  # noqa
    with np.load(artifact_path(out, "undress", "mcs")) as data:
        mcs_rest, mcs_betas = data["vertices"].astype(np.float64), data["betas"]
    summary: dict[str, Any] = _errors(mcs_rest, subject["rest_vertices"], regions, "mcs_rest",
                                      faces)
    frames = []
    single_betas = None
    for entry in run["frames"]:
        if entry["status"] != "done":
            continue
        k = entry["frame_id"]
        with np.load(ground_truth_path(gt_dir, k)) as gt:
            true_body = gt["body_vertices"].astype(np.float64)
            seen = {**regions, "visible_skin": visible_skin(regions, true_body, dict(gt))}
        with np.load(artifact_path(out, "undress", "undressed", k)) as data:
            with torch.no_grad():
                posed = model.pose_vertices(t(data["undressed"]), t(mcs_betas), t(data["pose"]),
                                            t(data["transl"]))[0].cpu().numpy()
        with np.load(artifact_path(out, "align", "alignment", k)) as fit:
            single_betas = fit["betas"]
            with torch.no_grad():
                single = model(t(fit["betas"]), t(fit["pose"]), t(fit["transl"])).vertices[0]
        record = {"frame_id": k, **_errors(posed, true_body, seen, "undressed", faces),
                  **_errors(single.cpu().numpy(), true_body, seen, "single_mesh_model", faces),
                  "visible_skin_vertices": int(seen["visible_skin"].sum())}
        frames.append(record)
    if not frames:
        raise ClothCapError(f"no undressed frames in {out}", fix="run `clothcap undress`")
    with torch.no_grad():
        single_rest = model.shape(t(single_betas))[0][0].cpu().numpy()
    summary.update(_errors(single_rest, subject["rest_vertices"], regions, "single_mesh_rest",
                           faces))
    for key in frames[0]:
        if key != "frame_id":
            values = [f[key] for f in frames]
            summary[key] = {"mean": float(np.mean(values)), "max": float(np.max(values))}
    return {"frames": frames, "summary": summary, "frames_evaluated": len(frames),
            "mcs_source": str(np.load(artifact_path(out, "undress", "mcs"))["source"])}
