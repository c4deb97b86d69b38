"""The multi-cloth driver (``clothcap track-garments``): the template from the first frame, then
every segmented frame tracked from the last good one, resumable; the template on disk."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ...body import BodyModel
from ...config import Config, GarmentConfig
from ...io.chunk import is_seeded
from ...io.layout import artifact_path, frame_finished
from ...io.schema import read_arrays
from ...io.writer import locks_output, write_json, write_npz, write_ply
from ...optim import records
from ...segmentation.geometry import labels_in_doubt
from ..runner import RunManifest, drive_frames, require_done, resume_walk
from ..align.driver import load_fit
from ..segment.driver import segment_run
from .aligner import ClothState, MultiClothAligner, spine_chain
from .hems import cloth_labels
from .template import (TEMPLATE_TYPES, MultiClothError, cut_template, parts_from_arrays,
                       template_arrays)


def _write_frame(out: Path, frame_id: int, aligner: MultiClothAligner, state: ClothState
                 ) -> None:
    arrays: dict[str, np.ndarray] = {
        "pose": state.pose[0].detach().cpu().numpy().reshape(-1).astype(np.float32),
        "transl": state.transl[0].detach().cpu().numpy().astype(np.float32)}
    for part, verts in zip(aligner.parts, aligner.packed.split(state.vertices[0].detach())):
        v = verts.cpu().numpy()
        write_ply(artifact_path(out, "track_garments", "part_mesh", frame_id, part=part.name),
                  v, part.faces)
        arrays[f"{part.name}__vertices"] = v.astype(np.float32)
        for name, ring in part.rings.items():
            arrays[f"{part.name}__ring__{name}"] = ring.astype(np.int32)
    write_json(artifact_path(out, "track_garments", "energies", frame_id),
               records(state.history))
    # last: marks the frame finished
    write_npz(artifact_path(out, "track_garments", "garments", frame_id), **arrays)


def _write_template(out: Path, aligner: MultiClothAligner, frame_id: int) -> None:
    write_npz(artifact_path(out, "track_garments", "template"), **template_arrays(
        aligner.parts, aligner.betas[0].cpu().numpy(), frame_id))
    for part in aligner.parts:
        write_ply(artifact_path(out, "track_garments", "template_mesh", part=part.name),
                  part.rest, part.faces)


def _load_state(out: Path, frame_id: int, aligner: MultiClothAligner) -> ClothState:
    ref = aligner.model.v_template
    with np.load(artifact_path(out, "track_garments", "garments", frame_id)) as data:
        t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa
        verts = np.concatenate([data[f"{p.name}__vertices"] for p in aligner.parts])
        return ClothState(t(data["pose"]), t(data["transl"]), t(verts))


@dataclass
class Tracking:
    """What one frame hands the next: the aligner (None until the template exists), the last
    good frame's fit and the one before it (failed frames skipped)."""

    aligner: MultiClothAligner | None = None
    previous: ClothState | None = None
    before: ClothState | None = None


def _resume(out: Path, run: RunManifest, ids: list[int], model: BodyModel, config: Config,
            force: bool) -> tuple[int, Tracking]:
    """Where an earlier run of the stage left off: the index to start at and the state. A
    seeded chunk (a later chunk of a sequence split across array tasks) always tracks with
    chunk 0's template, which it holds a copy of, even with ``force``; its first frame has no
    frame before it."""
    template = artifact_path(out, "track_garments", "template")
    seeded = is_seeded(out)
    if seeded and not template.is_file():
        raise MultiClothError(f"{out}: a seeded chunk without the multi-cloth template",
                              expected="garments/template.npz copied from chunk 0",
                              fix="run the chunk through its plan (clothcap run --plan)")
    if (force and not seeded) or not template.is_file():
        return 0, Tracking()
    with np.load(template) as data:
        arrays = dict(data)
    aligner = MultiClothAligner(model, parts_from_arrays(arrays),
                                torch.as_tensor(arrays["betas"])[None], config.multi_cloth)
    aligner.templated = True
    if force:
        return 0, Tracking(aligner)
    start, good = resume_walk(run, ids, lambda i: frame_finished(out, "track_garments", i))
    if not good:
        # a run killed after writing the template but before recording its frame: the
        # template is unfinished work, made again from the first frame
        return (start, Tracking(aligner)) if seeded else (0, Tracking())
    return start, Tracking(aligner, _load_state(out, good[-1], aligner),
                           _load_state(out, good[-2], aligner) if len(good) > 1 else None)


def _segmentation(out: Path, frame_id: int, garments: GarmentConfig
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A frame's point labels, vertex labels and point probabilities."""
    seg = read_arrays(artifact_path(out, "segment", "segmentation", frame_id),
                      ("point_labels", "vertex_labels", "point_probabilities"),
                      f"clothcap segment {out} --garments {garments.name}")
    return (seg["point_labels"].astype(np.int64), seg["vertex_labels"].astype(np.int64),
            seg["point_probabilities"].astype(np.float32))


def _check_fit(frame_id: int, state: ClothState, stats: dict[str, Any], config: Config,
               templating: bool) -> float:
    """The worst part's mean scan-to-mesh distance (mm), or a :class:`MultiClothError` when
    the fit is not finite or that distance is above ``multi_cloth.max_mean_residual``."""
    if not (torch.isfinite(state.vertices).all() and torch.isfinite(state.pose).all()):
        raise MultiClothError(f"frame {frame_id}: the multi-cloth fit is not finite",
                              expected="finite vertices and pose", got="NaN or inf",
                              fix="check the frame's scan and segmentation")
    means = {name: p["scan_to_mesh_mean_mm"] for name, p in stats["parts"].items()
             if "scan_to_mesh_mean_mm" in p}       # (a part without points has none)
    worst = float(np.max(list(means.values()))) if means else 0.0   # np.max keeps a NaN
    limit = 1e3 * config.multi_cloth.max_mean_residual
    if not worst <= limit:
        over = ", ".join(f"{name} {value:.1f} mm" for name, value in means.items()
                         if not value <= limit)
        raise MultiClothError(f"frame {frame_id}: implausible multi-cloth fit"
                              + (" of the template frame: no frame can be tracked"
                                 if templating else ""),
                              expected=f"every part's mean scan-to-mesh distance below "
                              f"{limit:.0f} mm", got=over,
                              fix="check the segmentation")
    return worst


def check_template_labels(out: Path, entry: dict[str, Any], garments: GarmentConfig,
                          config: Config, scans: Path | str = "SCANS") -> None:
    """Refuse to cut the template from a frame whose garment labels rest on the prior alone
    (:func:`...segmentation.geometry.labels_in_doubt` on its segmentation record ``entry``):
    a :class:`MultiClothError` that names the garments in doubt, unless
    ``multi_cloth.accept_labels_in_doubt``; ``scans`` the sequence, for the fix. Every later
    frame is tracked with the template's cut, so wrong labels here are wrong for the whole
    sequence."""
    if config.multi_cloth.accept_labels_in_doubt:
        return
    frame_id, metrics = entry["frame_id"], entry.get("metrics", {})
    names = list(garments.label_names[1:])
    accept = "--set multi_cloth.accept_labels_in_doubt=true"
    if not all(f"label_evidence_{name}" in metrics for name in names):
        raise MultiClothError(f"frame {frame_id}: its segmentation records no label evidence "
                              "(segmented by an earlier release)",
                              expected="label_evidence_<garment> in segmentation/run.json",
                              got=str(sorted(metrics)[:6]),
                              fix=f"segment again (clothcap segment {out} --force), or {accept}")
    doubt = labels_in_doubt(metrics, names, config.segment.min_label_evidence)
    if doubt:
        raise MultiClothError(
            f"frame {frame_id}: the multi-cloth template would be cut from garment labels in "
            f"doubt: {', '.join(doubt)}", expected="garments that colour or their offset from "
            "the body tells from skin (segment.min_label_evidence)",
            got="; ".join(f"{name}: {why}" for name, why in doubt.items()),
            fix=f"look at the labels (clothcap preview {scans} --frame {frame_id} "
                f"--color labels --segmentation {out}); "
                + ("segment again with the geometric evidence on (segment.w_geometry > 0); "
                   if any(f"standoff_mm_{name}" not in metrics for name in doubt) else "")
                + f"if they are right (the configuration's cut is the subject's), {accept}")


def track_frame(out: Path, frame_id: int, points: np.ndarray, model: BodyModel,
                garments: GarmentConfig, config: Config, track: Tracking
                ) -> tuple[dict[str, float], float]:
    """One frame of ``clothcap track-garments``: the template and stage 1 if there is no
    template yet (the first frame), else stage 2 from ``track``; checked, written, and
    ``track`` moved on. Returns the frame's metrics and its worst part's mean (mm)."""
    labels, vertex_labels, probabilities = _segmentation(out, frame_id, garments)
    templating = track.aligner is None
    if templating:
        current = _template_aligner(out, frame_id, vertex_labels, model, garments, config,
                                    points, cloth_labels(labels, probabilities,
                                                         config.multi_cloth))
        fit = _first_fit(out, frame_id, model)
        frame = current.frame_data(points, labels, probabilities, seed=frame_id,
                                   surface=current.initial_vertices(*fit))
        state = current.fit_template(frame, *fit)
    else:
        current = track.aligner
        _, pose, transl = _first_fit(out, frame_id, model)
        previous = track.previous
        if previous is None:   # the first frame of a seeded chunk: L_bar posed with the
            # single-mesh fit of this frame, from no frame before it
            with torch.no_grad():
                previous = ClothState(pose.clone(), transl.clone(),
                                      current.pose(current.rest, pose, transl))
        frame = current.frame_data(points, labels, probabilities, seed=frame_id,
                                   previous=previous)
        state = current.track_frame(frame, previous, track.before, proposal=(pose, transl))
    stats = current.summary(state, frame)
    worst = _check_fit(frame_id, state, stats, config, templating)
    if templating:   # the template only from a frame that passed the checks
        _write_template(out, current, frame_id)
    _write_frame(out, frame_id, current, state)
    track.aligner = current
    metrics = {f"{name}__{key}": float(value) for name, entry in stats["parts"].items()
               for key, value in entry.items()}
    metrics["pose_start_single_mesh"] = float(state.start == "single_mesh")
    if math.isfinite(state.start_cost_ratio):
        metrics["pose_start_cost_ratio"] = state.start_cost_ratio
    track.before, track.previous = track.previous, state
    return metrics, worst


@locks_output
def track_garments_sequence(out: str | Path, model: BodyModel, config: Config,
                            force: bool = False, workers: int = 1, fail_fast: bool = False
                            ) -> dict[str, Any]:
    """Multi-cloth alignment of every segmented frame of ``out`` (the folder of ``clothcap
    align`` and ``clothcap segment``): stage 1 on the first frame, stage 2 on the others.

    Writes ``OUT/garments/`` (see :mod:`clothcap_torch.io.layout`) and its manifest
    ``OUT/garments/run.json``; a rerun resumes after the last finished frame. A frame without
    segmentation, whose scan cannot be read, or where a part's mean scan-to-mesh distance
    exceeds ``multi_cloth.max_mean_residual`` fails; tracking goes on from the last good frame.
    The template frame (the first) failing stops the stage with that error: no frame is ever
    tracked from a template that does not exist.
    """
    out = Path(out)
    spine_chain(model, config.multi_cloth)   # a model without those joints: before any write
    seq, garments, seg_status, seg_doc = segment_run(out, model)
    seg_frames = {f["frame_id"]: f for f in seg_doc["frames"]}
    ids = [f.frame_id for f in seq.frames]
    run = RunManifest(out, "track_garments", seq, model, config, force, garments.label_names,
                      inputs={"garments": garments.name})
    start, track = _resume(out, run, ids, model, config, force)
    run.write()

    def process(item: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        frame_id = item["frame_id"]
        require_done(seg_status, frame_id, "segment", MultiClothError)
        if track.aligner is None and frame_id != ids[0]:
            raise MultiClothError("the multi-cloth template needs the first frame",
                                  got=f"frame {frame_id}",
                                  fix="rerun from the first frame (--force)")
        if track.aligner is None:
            check_template_labels(out, seg_frames[frame_id], garments, config, seq.root)
        metrics, worst = track_frame(out, frame_id, item["points"].numpy(), model, garments,
                                     config, track)
        return {"metrics": metrics}, {"worst_mm": f"{worst:.2f}"}

    results: dict[str, Any] = {"done": [], "failed": [], "skipped": ids[:start]}
    return drive_frames(run, seq, start, "track_garments", process, results, workers,
                        fail_fast, lambda: track.aligner is None or not track.aligner.templated)


def _first_fit(out: Path, frame_id: int, model: BodyModel
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The single-mesh alignment of ``frame_id``: A_k, theta_k, transl_k (1, ...)."""
    fit = load_fit(out, frame_id, model)
    return fit.free, fit.pose, fit.transl


def _template_aligner(out: Path, frame_id: int, vertex_labels: np.ndarray, model: BodyModel,
                      garments: GarmentConfig, config: Config, points: np.ndarray,
                      labels: np.ndarray) -> MultiClothAligner:
    """The aligner of a new multi-cloth template: the body cut with the first frame's labels,
    coupled to the subject's shaped body (betas of the single-mesh fit); a template garment
    from its scan points ``points[labels == label]``, unposed by the root joint."""
    ref = model.v_template
    t = lambda a: torch.as_tensor(a, dtype=ref.dtype, device=ref.device)[None]  # noqa: E731
    fit = load_fit(out, frame_id, model)
    betas, pose, transl = fit.betas, fit.pose, fit.transl
    with torch.no_grad():
        shaped = model.shape(betas)[0][0].cpu().numpy()
    root = torch.zeros(1, model.num_joints, dtype=ref.dtype, device=ref.device)
    root[0, 0] = 1.0
    template_points = {}
    for label, entry in enumerate(garments.garments, start=1):
        if entry.type in TEMPLATE_TYPES:
            mine = t(points[labels == label])
            with torch.no_grad():
                rest = model.unpose_points(mine, root.expand(mine.shape[1], -1), None, betas,
                                           pose, transl)
            template_points[label] = rest[0].cpu().numpy().astype(np.float64)
    parts = cut_template(model, shaped, vertex_labels, garments, config.multi_cloth,
                         config.segment, template_points)
    return MultiClothAligner(model, parts, betas, config.multi_cloth)


__all__ = ["Tracking", "track_frame", "track_garments_sequence"]
