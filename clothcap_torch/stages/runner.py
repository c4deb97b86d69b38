"""The run machinery every stage shares: its manifest (``run.json``), the frame loop with resume
and per-frame failure handling, and the fingerprints that refuse a resume over other inputs or
another configuration.

Each stage (align, segment, track-garments, undress) declares its files in
:mod:`clothcap_torch.io.layout` and runs its frames through :func:`drive_frames`: frames come
through the prefetching loader in order, and each is recorded done (with its metrics) or
failed (with the reason) in the stage's manifest, which is written atomically after every
frame, so a killed run resumes at the first unfinished frame (:func:`resume_walk`)."""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any, Callable

from tqdm import tqdm

from .. import __version__
from ..body import BodyModel
from ..config import Config
from ..errors import ClothCapError
from ..io.dataset import ScanSequence, frame_loader
from ..io.layout import STAGES, stage_manifest
from ..io.schema import validate
from ..io.sequence import FrameEntry
from ..io.writer import OutputError, write_json
from ..timing import frame_clock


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


class RunManifest:
    """The ``run.json`` of ``stage`` in ``out``: created or resumed, updated atomically after
    every frame.

    ``inputs`` (the scan manifest's hash, plus what else the stage depends on, e.g. the garment
    configuration), the body model and the stage's configuration sections must equal those of
    an existing manifest, unless ``force``. The frames are those of ``sequence``; the label set
    ``label_names`` (the garment configuration's, or the scans').
    """

    def __init__(self, out: Path, stage: str, sequence: Any, model: BodyModel, config: Config,
                 force: bool, label_names: tuple[str, ...] | None = None,
                 inputs: dict[str, Any] | None = None) -> None:
        layout = STAGES[stage]
        self.path = stage_manifest(out, stage)
        sha = file_sha256(sequence.manifest)
        inputs = {"manifest": str(Path(sequence.manifest).resolve()), "sha256": sha,
                  **(inputs or {})}
        existing = json.loads(self.path.read_text()) if self.path.is_file() else None
        if existing is not None and not force:
            refuse_other_run(self.path, existing, inputs, model, config.to_dict(),
                             layout.config_sections)
        status = {f["frame_id"]: f for f in existing["frames"]} if existing and not force else {}
        self.doc: dict[str, Any] = {
            "schema_version": "1.0",
            "software": {"name": "clothcap_torch", "version": __version__},
            "input": inputs,
            "config": config.to_dict(),
            "coordinate_frame": {"units": "m", "up_axis": "+y"},
            "fps": sequence.fps,
            "body_model": {"name": model.name, "fingerprint": model.data.fingerprint(),
                           "num_betas": model.num_betas, "joints": model.num_joints},
            "stages": [stage],
            "frames": [status.get(f.frame_id, {"frame_id": f.frame_id, "status": "pending"})
                       for f in sequence.frames],
            "artifacts": layout.artifacts,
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
    ``run`` as done (with its seconds, the wait for its scan included, their ``timing`` split
    by :mod:`clothcap_torch.timing`, and ``entry``: metrics, warnings) or, on a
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
    waited = time.perf_counter()   # since the last frame: the wait for the next scan
    try:
        for item in loader:
            frame_id = item["frame_id"]
            began = time.perf_counter()
            try:
                if "error" in item:         # the scan could not be read
                    raise ClothCapError(item["error"])
                with frame_clock() as clock:
                    clock.add("reading", began - waited)   # the wait for the scan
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
                seconds = time.perf_counter() - waited
                run.set(frame_id, status="done", stage=stage, seconds=round(seconds, 3),
                        timing=clock.split(seconds),
                        input=frame_fingerprint(entries[frame_id]), **entry)
                results["done"].append(frame_id)
                if "warnings" in entry and "flagged" in results:
                    results["flagged"].append(frame_id)
                bar.set_postfix(**postfix)
            bar.update(1)
            waited = time.perf_counter()
    finally:
        bar.close()
    return results


#: How a stage's frames are named in the error of a later stage that needs them: (what the
#: stage made, the name of its status).
_UPSTREAM_NAMES = {"align": ("alignment", "alignment"),
                   "segment": ("segmentation", "segmentation"),
                   "track_garments": ("multi-cloth alignment", "track-garments")}


def require_done(status: dict[int, str], frame_id: int, upstream: str,
                 error: type[ClothCapError] = ClothCapError) -> None:
    """Raise ``error`` unless frame ``frame_id`` is done in the earlier stage ``upstream``
    (``status``: frame id -> status of that stage's manifest)."""
    if status.get(frame_id) != "done":
        made, named = _UPSTREAM_NAMES[upstream]
        raise error(f"frame {frame_id} has no {made}",
                    got=f"{named} status {status.get(frame_id)}",
                    fix=f"rerun `clothcap {STAGES[upstream].command}` for it")


def resume_walk(run: RunManifest, frame_ids: list[int], finished: Callable[[int], bool]
                ) -> tuple[int, list[int]]:
    """Where a resumed stage starts: ``(start, good)``, with ``start`` the index of the first
    frame of ``frame_ids`` that is neither failed nor done with its outputs on disk
    (``finished(frame_id)``), and ``good`` the done frames before it, in order (the state to
    go on from is the last of them)."""
    start, good = 0, []
    for frame_id in frame_ids:
        status = run.frame(frame_id)["status"]
        if status == "done" and finished(frame_id):
            good.append(frame_id)
        elif status != "failed":
            break
        start += 1
    return start, good


__all__ = ["RunManifest", "config_changes", "drive_frames", "file_sha256", "frame_fingerprint",
           "inputs_changed", "refuse_changed_inputs", "refuse_other_run", "require_done",
           "resume_walk"]
