"""The single-mesh alignment driver: a whole sequence, resumable (``clothcap align``).

Frames come through the prefetching loader in order. The first frame (the A-pose) runs stage 1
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

import hashlib
import json
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from .. import __version__
from ..body import BodyModel
from ..config import Config
from ..errors import ClothCapError
from ..io.dataset import ScanSequence, frame_loader
from ..io.layout import stage_manifest
from ..io.schema import validate
from ..io.sequence import FrameEntry, load_sequence
from ..io.writer import OutputError, locks_output, write_json, write_npz, write_ply
from .single_mesh import (AlignmentError, FitState, LostFrame, SingleMeshAligner, fit_summary,
                          implausible_fit)

FRAME = "frame_{frame:06d}"
ARTIFACTS: dict[str, dict[str, Any]] = {
    "template": {"path": "alignment/template.npz", "format": "npz",
                 "description": "cloth template A_bar in the rest pose (Eq. 8)",
                 "arrays": {"vertices": {"dtype": "float32", "shape": ["V", 3]},
                            "faces": {"dtype": "int32", "shape": ["F", 3]},
                            "betas": {"dtype": "float32", "shape": ["S"]},
                            "frame_id": {"dtype": "int64", "shape": []}}},
    "aligned_mesh": {"path": f"alignment/frames/{FRAME}.ply", "format": "ply",
                     "description": "the free-form mesh A_k"},
    "alignment": {"path": f"alignment/frames/{FRAME}.npz", "format": "npz",
                  "description": "body parameters, A_k and fit statistics (mm)",
                  "arrays": {"betas": {"dtype": "float32", "shape": ["S"]},
                             "pose": {"dtype": "float32", "shape": ["P"]},
                             "transl": {"dtype": "float32", "shape": [3]},
                             "vertices": {"dtype": "float32", "shape": ["V", 3]},
                             "scan_to_mesh_mean_mm": {"dtype": "float64", "shape": []},
                             "scan_to_mesh_p95_mm": {"dtype": "float64", "shape": []},
                             "flipped_faces": {"dtype": "int64", "shape": []}}},
    "energies": {"path": f"alignment/frames/{FRAME}_energies.json", "format": "json",
                 "description": "per-round energies of the fit"},
    "body_mesh": {"path": f"body/frames/{FRAME}.ply", "format": "ply",
                  "description": "the posed body model M(beta, theta_k)"},
}


#: The configuration sections whose values each stage's outputs depend on: resuming a stage
#: with other values would mix two configurations in one output, so it is refused.
STAGE_CONFIG = {"align": ("body", "align"), "segment": ("segment",),
                "track_garments": ("multi_cloth",), "undress": ("align", "retarget")}


def config_changes(old: dict[str, Any], new: dict[str, Any], sections: tuple[str, ...]
                   ) -> list[str]:
    """``section.key: old -> new`` for every value of ``sections`` that differs."""
    changes = []
    for section in sections:
        a, b = old.get(section, {}), new.get(section, {})
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                changes.append(f"{section}.{key}: {a.get(key)!r} -> {b.get(key)!r}")
    return changes


def refuse_other_run(path: Path, existing: dict[str, Any], inputs: dict[str, Any],
                     model: BodyModel, config: dict[str, Any], sections: tuple[str, ...]
                     ) -> None:
    """Raise unless the manifest ``existing`` at ``path`` was written for the same ``inputs``
    (bar the manifest's location), body model and ``sections`` of the configuration."""
    changed = [f"{k} {str(existing['input'].get(k))[:40]} -> {str(inputs[k])[:40]}"
               for k in inputs if k != "manifest" and existing["input"].get(k) != inputs[k]]
    if existing["body_model"]["fingerprint"] != model.data.fingerprint():
        changed.append(f"body model {existing['body_model']['name']} -> {model.name}")
    as_saved = json.loads(json.dumps(config))      # tuples as the manifest holds them: lists
    changed += config_changes(existing.get("config", {}), as_saved, sections)
    if changed:
        raise ClothCapError(f"{path} belongs to another run",
                            expected="the inputs, body model and configuration it was made with",
                            got="; ".join(changed[:6]) + (" ..." if len(changed) > 6 else ""),
                            fix="choose another --out, or pass --force to start over")


def file_sha256(path: Path) -> str:
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def _frame_files(entry: FrameEntry) -> dict[str, Path]:
    files = {"scan": entry.scan, "texture": entry.texture, "labels": entry.labels}
    return {role: path for role, path in files.items() if path is not None}


def frame_fingerprint(entry: FrameEntry) -> dict[str, dict[str, Any]]:
    """What a frame's outputs were made from: size, mtime and SHA-256 of each of its input
    files (scan, texture, labels; ``{"missing": true}`` for one that is not there)."""
    record: dict[str, dict[str, Any]] = {}
    for role, path in _frame_files(entry).items():
        try:
            stat = path.stat()
            record[role] = {"size": stat.st_size, "mtime_ns": stat.st_mtime_ns,
                            "sha256": file_sha256(path)}
        except OSError:
            record[role] = {"missing": True}
    return record


def inputs_changed(recorded: dict[str, dict[str, Any]], entry: FrameEntry) -> list[str]:
    """The input files of ``entry`` that differ from ``recorded`` (:func:`frame_fingerprint`).
    A file of the same size and mtime is taken as unchanged without reading it; otherwise its
    SHA-256 decides (a copied dataset has new mtimes and the same contents)."""
    files = _frame_files(entry)
    changed = sorted(set(files) ^ set(recorded))
    for role in set(files) & set(recorded):
        old = recorded[role]
        try:
            stat = files[role].stat()
        except OSError:
            if not old.get("missing"):
                changed.append(role)
            continue
        if old.get("missing") or old.get("size") != stat.st_size:
            changed.append(role)
        elif old.get("mtime_ns") != stat.st_mtime_ns and \
                old.get("sha256") != file_sha256(files[role]):
            changed.append(role)
    return changed


def refuse_changed_inputs(run: RunManifest, frames: Any) -> None:
    """Raise if a frame that ``run`` records as finished or failed was made from input files
    that have changed since: its outputs (and every later tracked frame's) would be stale."""
    changed = []
    for entry in frames:
        record = run.frame(entry.frame_id)
        if record["status"] in ("done", "failed") and "input" in record:
            roles = inputs_changed(record["input"], entry)
            if roles:
                changed.append(f"frame {entry.frame_id} ({', '.join(roles)})")
    if changed:
        raise ClothCapError(f"{run.path}: input files changed since their frames were made",
                            expected="the scans, textures and labels the outputs came from",
                            got="changed: " + ", ".join(changed[:8])
                            + (" ..." if len(changed) > 8 else ""),
                            fix="put the original files back, or pass --force to redo the "
                                "stage from the new files")


def _path(out: Path, artifact: str, frame_id: int | None = None) -> Path:
    pattern = ARTIFACTS[artifact]["path"]
    return out / (pattern.format(frame=frame_id) if frame_id is not None else pattern)


class RunManifest:
    """A stage's ``run.json``: created or resumed, updated atomically after every frame.

    ``inputs`` (the scan manifest's hash, plus what else the stage depends on, e.g. the garment
    configuration) must equal those of an existing manifest at ``path``, unless ``force``.
    """

    def __init__(self, path: Path, manifest_path: Path, frame_ids: list[int], fps: float,
                 label_names: tuple[str, ...] | None, model: BodyModel, config: Config,
                 force: bool, stage: str = "align",
                 artifacts: dict[str, dict[str, Any]] | None = None,
                 inputs: dict[str, Any] | None = None,
                 config_sections: tuple[str, ...] | None = None) -> None:
        self.path = path
        sha = file_sha256(manifest_path)
        inputs = {"manifest": str(Path(manifest_path).resolve()), "sha256": sha, **(inputs or {})}
        existing = json.loads(self.path.read_text()) if self.path.is_file() else None
        if existing is not None and not force:
            refuse_other_run(self.path, existing, inputs, model, config.to_dict(),
                             config_sections or STAGE_CONFIG[stage])
        status = {f["frame_id"]: f for f in existing["frames"]} if existing and not force else {}
        self.doc: dict[str, Any] = {
            "schema_version": "1.0",
            "software": {"name": "clothcap_torch", "version": __version__},
            "input": inputs,
            "config": config.to_dict(),
            "coordinate_frame": {"units": "m", "up_axis": "+y"},
            "fps": fps,
            "body_model": {"name": model.name, "fingerprint": model.data.fingerprint(),
                           "num_betas": model.num_betas, "joints": model.num_joints},
            "stages": [stage],
            "frames": [status.get(i, {"frame_id": i, "status": "pending"}) for i in frame_ids],
            "artifacts": ARTIFACTS if artifacts is None else artifacts,
        }
        if label_names:
            self.doc["label_set"] = {"names": list(label_names)}
        self.index = {f["frame_id"]: k for k, f in enumerate(self.doc["frames"])}
        # --force over an earlier run: its manifest is replaced only once a frame of this
        # run is recorded, so a restart that stops at once (a configuration that does not
        # fit the scans) leaves the earlier run as it was
        self.replacing = force and existing is not None
        self.recorded = False

    def frame(self, frame_id: int) -> dict[str, Any]:
        return self.doc["frames"][self.index[frame_id]]

    def set(self, frame_id: int, **entry: Any) -> None:
        self.doc["frames"][self.index[frame_id]] = {"frame_id": frame_id, **entry}
        self.recorded = True
        self.write()

    @property
    def untouched(self) -> bool:
        """Nothing of this run is on disk yet (a --force restart before its first frame)."""
        return self.replacing and not self.recorded

    def write(self) -> None:
        validate(self.doc, "run", str(self.path))
        if not self.untouched:
            write_json(self.path, self.doc)


def drive_frames(run: RunManifest, sequence: Any, start: int, stage: str,
                 process: Callable[[dict[str, Any]], tuple[dict[str, Any], dict[str, str]]],
                 results: dict[str, Any], workers: int = 1, fail_fast: bool = False,
                 cannot_go_on: Callable[[], bool] = lambda: False) -> dict[str, Any]:
    """The frame loop every stage shares: frames from index ``start`` through the prefetching
    loader, one progress bar, ``process(item) -> (entry, postfix)`` per frame recorded in
    ``run`` as done (with its seconds and ``entry``: metrics, warnings) or, on a
    ``ClothCapError``, as failed with the reason. A failure is raised on when ``fail_fast`` or
    ``cannot_go_on()`` (no template to track from yet); otherwise the loop goes on. An output
    that cannot be written (:class:`OutputError`: a full disk, a read-only folder) is never a
    frame's failure: it stops the run, and a rerun resumes at that frame. Frame ids
    are appended to ``results["done"]`` / ``["failed"]`` (and ``["flagged"]``, if the stage
    keeps one, for entries with warnings)."""
    total = len(sequence.frames)
    refuse_changed_inputs(run, sequence.frames)
    entries = {entry.frame_id: entry for entry in sequence.frames}
    bar = tqdm(total=total, initial=start, desc=stage.replace("_", "-"), unit="frame")
    loader = frame_loader(ScanSequence(sequence, keep_going=True), workers=workers,
                          start=start) \
        if start < total else []
    try:
        for item in loader:
            frame_id = item["frame_id"]
            began = time.perf_counter()
            try:
                if "error" in item:         # the scan could not be read
                    raise ClothCapError(item["error"])
                entry, postfix = process(item)
            except OutputError:
                raise
            except ClothCapError as exc:
                if run.untouched and (fail_fast or cannot_go_on()):
                    raise      # the earlier run's outputs stay as they were
                run.set(frame_id, status="failed", stage=stage, error=str(exc),
                        input=frame_fingerprint(entries[frame_id]),
                        **getattr(exc, "record", {}))
                results["failed"].append(frame_id)
                if fail_fast or cannot_go_on():
                    raise
            else:
                run.set(frame_id, status="done", stage=stage,
                        seconds=round(time.perf_counter() - began, 3),
                        input=frame_fingerprint(entries[frame_id]), **entry)
                results["done"].append(frame_id)
                if "warnings" in entry and "flagged" in results:
                    results["flagged"].append(frame_id)
                bar.set_postfix(**postfix)
            bar.update(1)
    finally:
        bar.close()
    return results


def _frame_done(out: Path, frame_id: int) -> bool:
    return all(_path(out, a, frame_id).is_file() for a in ("aligned_mesh", "alignment",
                                                           "body_mesh", "energies"))


def _write_frame(out: Path, frame_id: int, model: BodyModel, aligner: SingleMeshAligner,
                 state: FitState, stats: dict[str, Any]) -> None:
    faces = model.data.faces
    free = state.free[0].detach().cpu().numpy()
    with torch.no_grad():
        body = model(state.betas, state.pose, state.transl).vertices[0].cpu().numpy()
    write_ply(_path(out, "aligned_mesh", frame_id), free, faces)
    write_ply(_path(out, "body_mesh", frame_id), body, faces)
    write_json(_path(out, "energies", frame_id),
               [asdict(r) for r in state.history])
    # the npz last: its presence marks the frame finished
    write_npz(_path(out, "alignment", frame_id),
              betas=state.betas[0].detach().cpu().numpy().astype(np.float32),
              pose=state.pose[0].detach().cpu().numpy().astype(np.float32),
              transl=state.transl[0].detach().cpu().numpy().astype(np.float32),
              vertices=free.astype(np.float32),
              scan_to_mesh_mean_mm=np.float64(stats["scan_to_mesh_mean_mm"]),
              scan_to_mesh_p95_mm=np.float64(stats["scan_to_mesh_p95_mm"]),
              flipped_faces=np.int64(stats["flipped_faces"]))


def _load_state(out: Path, frame_id: int, model: BodyModel) -> FitState:
    ref = model.v_template
    with np.load(_path(out, "alignment", frame_id)) as data:
        t = lambda k: torch.as_tensor(data[k], dtype=ref.dtype, device=ref.device)[None]  # noqa
        return FitState.from_betas(t("betas"), t("pose"), t("transl"), free=t("vertices"))


@locks_output
def align_sequence(scan_dir: str | Path, out: str | Path, model: BodyModel, config: Config,
                   force: bool = False, workers: int = 1, fail_fast: bool = False
                   ) -> dict[str, Any]:
    """Run single-mesh alignment over a sequence folder (see the module docstring)."""
    out = Path(out)
    seq = load_sequence(scan_dir)
    ids = [f.frame_id for f in seq.frames]
    run = RunManifest(stage_manifest(out, "align"), seq.manifest, ids, seq.fps,
                      seq.label_names, model, config, force)
    aligner = SingleMeshAligner(model, config.align)
    device = model.v_template.device
    start_index = 0
    previous: FitState | None = None
    before: FitState | None = None     # the good frame before ``previous``, if consecutive
    previous_index = -10
    latest: FitState | None = None     # a lost frame tracked since ``previous``
    reference_p95 = float("nan")       # the stage-1 frame's p95 scan-to-mesh distance, mm
    template = _path(out, "template")
    if not force and template.is_file():
        with np.load(template) as data:
            aligner.template = torch.as_tensor(data["vertices"], dtype=model.v_template.dtype,
                                               device=device)[None]
            aligner.betas = torch.as_tensor(data["betas"], dtype=model.v_template.dtype,
                                            device=device)[None]
            template_frame = int(data["frame_id"])
        if template_frame in ids and "metrics" in run.frame(template_frame):
            reference_p95 = run.frame(template_frame)["metrics"]["scan_to_mesh_p95_mm"]
        done = [i for i in ids if run.frame(i)["status"] == "done" and _frame_done(out, i)]
        for i in ids:  # resume after the last frame that finished in order
            if run.frame(i)["status"] not in ("done", "failed") or (
                    run.frame(i)["status"] == "done" and i not in done):
                break
            start_index += 1
        good = [i for i in ids[:start_index] if i in done]
        if not good:
            # the template was written but its frame not (a run killed, or a disk that filled
            # up, in between): the template is unfinished work, made again from that frame
            aligner.template = aligner.betas = None
            reference_p95, start_index = float("nan"), 0
        else:
            previous = _load_state(out, good[-1], model)
            previous_index = ids.index(good[-1])
            if len(good) > 1 and ids.index(good[-2]) == previous_index - 1:
                before = _load_state(out, good[-2], model)
    run.write()

    def process(item: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        nonlocal previous, before, previous_index, latest, reference_p95
        frame_id = item["frame_id"]
        index = ids.index(frame_id)
        points = item["points"].to(device=device, dtype=model.v_template.dtype)
        if len(points) < config.align.min_points:
            raise AlignmentError(f"frame {frame_id}: too few scan points",
                                 expected=f"at least align.min_points = "
                                 f"{config.align.min_points}", got=str(len(points)),
                                 fix="check the scan (a partial export?)")
        first = aligner.template is None
        if first:
            state = aligner.fit_first_frame(points)
        else:   # constant velocity from the last two good frames (consecutive ones), carried
            # over the lost frames since the last (a squat at 4x speed: each lost frame's
            # start fell farther behind)
            state = aligner.track_frame(points, previous, seed=frame_id, before=before,
                                        latest=latest, frames_since=index - previous_index,
                                        reference_p95_mm=reference_p95)
        stats = fit_summary(aligner, state, points)
        reasons = implausible_fit(stats, state, config.align)
        if reasons:
            if first:  # no cloth template from an implausible fit
                aligner.template = aligner.betas = None
            raise AlignmentError(
                f"frame {frame_id}: implausible fit", expected="finite parameters, mean "
                f"scan-to-mesh distances below {1e3 * config.align.max_mean_residual:.0f} mm "
                f"(mesh) and {1e3 * config.align.max_body_residual:.0f} mm (body model), scan "
                f"points near at least {100 * config.align.min_coverage:.0f}% of the mesh",
                got="; ".join(reasons),
                fix="check that the scan holds one whole person and that units and up axis "
                "are right" if first else "the body was lost in tracking: look at the frames "
                "before it (recorded lost) for a motion faster than the tracker holds")
        if first:
            write_npz(template, vertices=aligner.template[0].cpu().numpy().astype(
                np.float32), faces=model.data.faces.astype(np.int32),
                betas=aligner.betas[0].cpu().numpy().astype(np.float32),
                frame_id=np.int64(frame_id))
            write_ply(out / "alignment" / "template.ply",
                      aligner.template[0].cpu().numpy(), model.data.faces)
        _write_frame(out, frame_id, model, aligner, state, stats)
        metrics = {k: float(stats[k]) for k in ("scan_to_mesh_mean_mm",
                                                "scan_to_mesh_median_mm",
                                                "scan_to_mesh_p95_mm", "scan_to_body_mean_mm",
                                                "coverage", "flipped_faces")}
        if state.report is not None:
            metrics["far_share"] = float(state.report.far_share_all)
        if first:
            reference_p95 = stats["scan_to_mesh_p95_mm"]
        lost = aligner.lost_reason(state, stats, reference_p95)
        latest = state if lost is not None else None
        if lost is not None and not first:
            # written for inspection, recorded failed: later stages skip it, and the next
            # frame is tracked from the last good one
            raise LostFrame(frame_id, lost, metrics)
        before = previous if previous_index == index - 1 else None
        previous, previous_index = state, index
        return {"metrics": metrics}, {"mean_mm": f"{metrics['scan_to_mesh_mean_mm']:.2f}"}

    results: dict[str, Any] = {"done": [], "failed": [], "skipped": ids[:start_index]}
    return drive_frames(run, seq, start_index, "align", process, results, workers, fail_fast,
                        lambda: aligner.template is None)
