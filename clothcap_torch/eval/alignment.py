"""Single-mesh alignment against the synthetic ground truth (``clothcap evaluate``).

Per frame: the distance of every true (non-outlier) scan point to the aligned mesh A_k (mean
and 95th percentile, mm), the mean joint position error of the fitted body (MPJPE over the 24
joints, mm) and the mean vertex error of the fitted model-only body M(beta, theta_k) against
the true undressed body (mm, visible-surface vertices). The last shows the bias of a body fitted
to clothing, which the undressed-shape stage removes later.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..body import BodyModel
from ..errors import ClothCapError
from ..geometry.metrics import scan_to_mesh
from ..geometry.topology import surface_face_mask
from ..io.layout import (GROUND_TRUTH, artifact_path, ground_truth_dir, ground_truth_path,
                         stage_manifest)
from ..io.sequence import load_sequence


def evaluate_alignment(out: str | Path, truth: str | Path, model: BodyModel) -> dict[str, Any]:
    out, truth = Path(out), Path(truth)
    run_path = stage_manifest(out, "align")
    if not run_path.is_file():
        raise ClothCapError(f"no alignment in {out} ({run_path} is missing)",
                            fix="run `clothcap align` first")
    run = json.loads(run_path.read_text())
    seq = load_sequence(run["input"]["manifest"])
    gt_dir = ground_truth_dir(truth)
    if not (gt_dir / GROUND_TRUTH["subject"]).is_file():
        raise ClothCapError(f"{truth} holds no synthetic ground truth",
                            expected="a folder with subject.npz and frames/ (clothcap synth)")
    with np.load(gt_dir / GROUND_TRUTH["subject"]) as subject:
        true_betas = torch.as_tensor(subject["betas"], dtype=torch.float32)[None]
    data = model.data
    visible = np.ones(data.num_vertices, bool) if data.interior_mask is None else \
        ~data.interior_mask
    faces = torch.as_tensor(data.faces[surface_face_mask(data.faces, data.interior_mask)])
    frames = []
    for index, entry in enumerate(seq.frames):
        status = next((f for f in run["frames"] if f["frame_id"] == entry.frame_id), None)
        if status is None or status["status"] != "done":
            continue
        with np.load(ground_truth_path(gt_dir, entry.frame_id)) as gt:
            true_pose = torch.as_tensor(gt["pose"])[None]
            true_transl = torch.as_tensor(gt["transl"])[None]
            true_body = torch.as_tensor(gt["body_vertices"])
            keep = ~gt["outlier"]
        with np.load(artifact_path(out, "align", "alignment", entry.frame_id)) as fit:
            betas = torch.as_tensor(fit["betas"])[None]
            pose = torch.as_tensor(fit["pose"])[None]
            transl = torch.as_tensor(fit["transl"])[None]
            free = torch.as_tensor(fit["vertices"])
        points = torch.as_tensor(seq.read_frame(index).points)[torch.as_tensor(keep)]
        dist = scan_to_mesh(points, free, faces) * 1e3
        with torch.no_grad():
            fitted = model(betas, pose, transl)
            true = model(true_betas, true_pose, true_transl)
        mpjpe = float((fitted.joints - true.joints).norm(dim=-1).mean()) * 1e3
        v2v = float((fitted.vertices[0] - true_body).norm(dim=-1)[torch.as_tensor(visible)]
                    .mean()) * 1e3
        frames.append({"frame_id": entry.frame_id, "scan_to_alignment_mean_mm": float(dist.mean()),
                       "scan_to_alignment_p95_mm": float(np.quantile(dist, 0.95)),
                       "mpjpe_mm": mpjpe, "body_v2v_mean_mm": v2v})
    if not frames:
        raise ClothCapError(f"no finished frames in {out}", fix="run `clothcap align` first")
    keys = [k for k in frames[0] if k != "frame_id"]
    summary = {k: {"mean": float(np.mean([f[k] for f in frames])),
                   "max": float(np.max([f[k] for f in frames]))} for k in keys}
    return {"frames": frames, "summary": summary, "frames_evaluated": len(frames)}
