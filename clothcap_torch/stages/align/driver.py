"""The single-mesh alignment driver: a whole sequence, resumable (``clothcap align``).

Frames come through the prefetching loader in order. The first frame (in any pose) runs stage 1
and fixes the cloth template; every later frame is tracked from the previous good one. Per
frame it writes (``data_schema/run.schema.json``, artifacts listed in ``run.json``)::

    OUT/alignment/template.npz, template.ply          the cloth template A_bar (rest pose)
    OUT/alignment/frames/frame_<id:06d>.ply          the aligned mesh A_k
    OUT/alignment/frames/frame_<id:06d>.npz          betas, pose, transl, vertices, statistics
    OUT/alignment/frames/frame_<id:06d>_energies.json  per-round energies
    OUT/body/frames/frame_<id:06d>.ply               the posed body M(beta, theta_k)
    OUT/alignment/run.json                           manifest with per-frame status and metrics

Every file is written atomically and ``run.json`` after each frame, so a killed run resumes at
the first unfinished frame. A frame whose scan cannot be read, or whose fit is implausible (mean
scan-to-mesh distance above ``align.max_mean_residual``), is recorded as failed with the reason;
tracking continues from the last good frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ...body import BodyModel
from ...config import Config
from ...io.chunk import is_seeded, windowed
from ...io.layout import artifact_path
from ...io.sequence import load_sequence
from ...io.writer import locks_output, write_json, write_npz, write_ply
from ...optim import records
from ..runner import RunManifest, drive_frames, resume_walk
from .checks import (JumpTrust, first_frame_lost, fit_summary, implausible_fit, lost_reason,
                     resumed_trust)
from .single_mesh import AlignmentError, FitState, LostFrame, SingleMeshAligner

#: The files that make a finished frame (the npz is written last).
FRAME_FILES = ("aligned_mesh", "alignment", "body_mesh", "energies")


def _frame_done(out: Path, frame_id: int) -> bool:
    return all(artifact_path(out, "align", a, frame_id).is_file() for a in FRAME_FILES)


def _write_frame(out: Path, frame_id: int, model: BodyModel, state: FitState,
                 stats: dict[str, Any]) -> None:
    faces = model.data.faces
    free = state.free[0].detach().cpu().numpy()
    with torch.no_grad():
        body = model(state.betas, state.pose, state.transl).vertices[0].cpu().numpy()
    write_ply(artifact_path(out, "align", "aligned_mesh", frame_id), free, faces)
    write_ply(artifact_path(out, "align", "body_mesh", frame_id), body, faces)
    write_json(artifact_path(out, "align", "energies", frame_id), records(state.history))
    # the npz last: its presence marks the frame finished
    write_npz(artifact_path(out, "align", "alignment", frame_id),
              betas=state.betas[0].detach().cpu().numpy().astype(np.float32),
              pose=state.pose[0].detach().cpu().numpy().astype(np.float32),
              transl=state.transl[0].detach().cpu().numpy().astype(np.float32),
              vertices=free.astype(np.float32),
              scan_to_mesh_mean_mm=np.float64(stats["scan_to_mesh_mean_mm"]),
              scan_to_mesh_p95_mm=np.float64(stats["scan_to_mesh_p95_mm"]),
              flipped_faces=np.int64(stats["flipped_faces"]))


def _write_template(out: Path, model: BodyModel, aligner: SingleMeshAligner,
                    frame_id: int) -> None:
    template = aligner.template[0].cpu().numpy()
    write_npz(artifact_path(out, "align", "template"), vertices=template.astype(np.float32),
              faces=model.data.faces.astype(np.int32),
              betas=aligner.betas[0].cpu().numpy().astype(np.float32),
              frame_id=np.int64(frame_id))
    write_ply(artifact_path(out, "align", "template_mesh"), template, model.data.faces)


def load_fit(out: Path, frame_id: int, model: BodyModel) -> FitState:
    """The single-mesh fit of ``frame_id`` as written by ``clothcap align`` in ``out``."""
    ref = model.v_template
    with np.load(artifact_path(out, "align", "alignment", frame_id)) as data:
        t = lambda k: torch.as_tensor(data[k], dtype=ref.dtype, device=ref.device)[None]  # noqa
        return FitState.from_betas(t("betas"), t("pose"), t("transl"), free=t("vertices"))


@dataclass
class Tracking:
    """What one frame of the sequence hands the next: the last good fit ``previous`` (at
    index ``previous_index``), the good one before it if consecutive (``before``, for the
    constant-velocity prediction), a lost frame tracked since (``latest``), the stage-1
    frame's p95 scan-to-mesh distance (mm), the reference of the lost check and of the jump
    test, and how far the searches so far let the jump test be left out (``trust``)."""

    previous: FitState | None = None
    before: FitState | None = None
    previous_index: int = -10
    latest: FitState | None = None
    reference_p95: float = float("nan")
    trust: JumpTrust = JumpTrust()


def _load_template(out: Path, model: BodyModel, aligner: SingleMeshAligner) -> int | None:
    """Load ``OUT/alignment/template.npz`` into ``aligner``: its frame id, None if absent."""
    template = artifact_path(out, "align", "template")
    if not template.is_file():
        return None
    ref = model.v_template
    with np.load(template) as data:
        aligner.template = torch.as_tensor(data["vertices"], dtype=ref.dtype,
                                           device=ref.device)[None]
        aligner.betas = torch.as_tensor(data["betas"], dtype=ref.dtype, device=ref.device)[None]
        return int(data["frame_id"])


def _resume(out: Path, run: RunManifest, ids: list[int], model: BodyModel,
            aligner: SingleMeshAligner, force: bool) -> tuple[int, Tracking]:
    """Where an earlier run of the stage left off: the index to start at and the tracking
    state there; the cloth template is loaded into ``aligner``. A later chunk of a sequence
    split across array tasks holds chunk 0's template and its frames' alignments (copied:
    chunk 0 tracks the single mesh through the sequence), so it finds them all done."""
    seeded = is_seeded(out)
    template_frame = None if force else _load_template(out, model, aligner)
    if template_frame is None:
        if seeded:
            raise AlignmentError(f"{out}: a later chunk without the cloth template",
                                 expected="alignment/template.npz copied from chunk 0",
                                 fix="run the chunk through its plan (clothcap run --plan)")
        return 0, Tracking()
    start, good = resume_walk(run, ids, lambda i: _frame_done(out, i))
    if not good:
        if seeded:   # nothing to track from: align_frame says so
            return start, Tracking()
        # the template was written but its frame not (a run killed, or a disk that filled
        # up, in between): the template is unfinished work, made again from that frame
        aligner.template = aligner.betas = None
        return 0, Tracking()
    track = Tracking(load_fit(out, good[-1], model), previous_index=ids.index(good[-1]))
    if template_frame in ids and "metrics" in run.frame(template_frame):
        track.reference_p95 = run.frame(template_frame)["metrics"]["scan_to_mesh_p95_mm"]
    track.trust = resumed_trust([run.frame(i) for i in ids[:start]], aligner.config)
    if len(good) > 1 and ids.index(good[-2]) == track.previous_index - 1:
        track.before = load_fit(out, good[-2], model)
    return start, track


def _implausible(frame_id: int, reasons: list[str], config: Config, first: bool
                 ) -> AlignmentError:
    c = config.align
    return AlignmentError(
        f"frame {frame_id}: implausible fit", expected="finite parameters, mean scan-to-mesh "
        f"distances below {1e3 * c.max_mean_residual:.0f} mm (mesh) and "
        f"{1e3 * c.max_body_residual:.0f} mm (body model), scan points near at least "
        f"{100 * c.min_coverage:.0f}% of the mesh", got="; ".join(reasons),
        fix="check that the scan holds one whole person and that units and up axis are right"
        if first else "the body was lost in tracking: look at the frames before it (recorded "
        "lost) for a motion faster than the tracker holds")


def align_frame(out: Path, frame_id: int, index: int, points: torch.Tensor, model: BodyModel,
                config: Config, aligner: SingleMeshAligner, track: Tracking
                ) -> dict[str, Any]:
    """One frame of ``clothcap align``: stage 1 if ``aligner`` has no cloth template yet, else
    tracked from ``track``; judged, written, and ``track`` moved on. Returns the frame's
    ``run.json`` entry: its metrics, and for a stage-1 frame with regions its aligned mesh
    does not explain, ``lost`` (:func:`.checks.first_frame_lost`); raises
    :class:`AlignmentError` (implausible) or :class:`LostFrame`."""
    if len(points) < config.align.min_points:
        raise AlignmentError(f"frame {frame_id}: too few scan points",
                             expected=f"at least align.min_points = {config.align.min_points}",
                             got=str(len(points)), fix="check the scan (a partial export?)")
    first = aligner.template is None
    if first:
        state = aligner.fit_first_frame(points)
    elif track.previous is None:
        raise AlignmentError(f"frame {frame_id}: a later chunk's frame without its alignment",
                             expected="the alignments of its frames, copied from chunk 0 "
                                      "(which tracks the single mesh through the sequence)",
                             fix="run the chunk through its plan (clothcap run --plan)")
    else:   # constant velocity from the last two good frames (consecutive ones), carried
        # over the lost frames since the last (a squat at 4x speed: each lost frame's
        # start fell farther behind)
        state = aligner.track_frame(points, track.previous, seed=frame_id, before=track.before,
                                    latest=track.latest,
                                    frames_since=index - track.previous_index,
                                    jump_reference_mm=track.trust.reference(track.reference_p95))
    stats = fit_summary(aligner, state, points)
    reasons = implausible_fit(stats, state, config.align)
    if reasons:
        if first:  # no cloth template from an implausible fit
            aligner.template = aligner.betas = None
        raise _implausible(frame_id, reasons, config, first)
    if first:
        _write_template(out, model, aligner, frame_id)
    _write_frame(out, frame_id, model, state, stats)
    metrics = {k: float(stats[k]) for k in ("scan_to_mesh_mean_mm", "scan_to_mesh_median_mm",
                                            "scan_to_mesh_p95_mm", "scan_to_body_mean_mm",
                                            "coverage", "flipped_faces")}
    entry: dict[str, Any] = {"metrics": metrics}
    if state.report is not None:   # stage 1 judges the body model (loose cloth leaves points
        # far from it), tracking the posed cloth template C(A_bar, theta)
        metrics["body_far_share" if first else "far_share"] = float(state.report.far_share_all)
    if state.search is not None:   # why a frame took long, and the jump test's reference
        entry["search"] = state.search.as_dict()
        if math.isfinite(track.trust.reference(track.reference_p95)):
            entry["search"]["reference_mm"] = round(track.reference_p95, 2)
    if first:
        track.reference_p95 = stats["scan_to_mesh_p95_mm"]
        mesh_report, first_lost = first_frame_lost(aligner, state, points)
        metrics["mesh_far_share"] = float(mesh_report.far_share_all)
        if first_lost is not None:
            entry["lost"] = first_lost
    lost = lost_reason(config.align, state, stats, track.reference_p95)
    track.latest = state if lost is not None else None
    if lost is not None and not first:
        # written for inspection, recorded failed: later stages skip it, and the next
        # frame is tracked from the last good one
        track.trust = track.trust.after(None, True, config.align)
        raise LostFrame(frame_id, lost, metrics, entry.get("search"))
    track.trust = track.trust.after(entry.get("search"), False, config.align)
    track.before = track.previous if track.previous_index == index - 1 else None
    track.previous, track.previous_index = state, index
    return entry


@locks_output
def align_sequence(scan_dir: str | Path, out: str | Path, model: BodyModel, config: Config,
                   force: bool = False, workers: int = 1, fail_fast: bool = False
                   ) -> dict[str, Any]:
    """Run single-mesh alignment over a sequence folder (see the module docstring)."""
    out = Path(out)
    seq = windowed(load_sequence(scan_dir), out, aligning=True)
    force = force and not is_seeded(out)    # a later chunk's alignments are chunk 0's
    ids = [f.frame_id for f in seq.frames]
    run = RunManifest(out, "align", seq, model, config, force, seq.label_names)
    aligner = SingleMeshAligner(model, config.align)
    start, track = _resume(out, run, ids, model, aligner, force)
    run.write()

    def process(item: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        points = item["points"].to(device=model.v_template.device, dtype=model.v_template.dtype)
        entry = align_frame(out, item["frame_id"], ids.index(item["frame_id"]), points,
                            model, config, aligner, track)
        return entry, {"mean_mm": f"{entry['metrics']['scan_to_mesh_mean_mm']:.2f}"}

    results: dict[str, Any] = {"done": [], "failed": [], "skipped": ids[:start]}
    return drive_frames(run, seq, start, "align", process, results, workers, fail_fast,
                        lambda: aligner.template is None)


__all__ = ["Tracking", "align_frame", "align_sequence", "load_fit"]
