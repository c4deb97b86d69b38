"""The whole pipeline over one sequence (``clothcap run``) and the Python API of its steps.

``run(scan_dir, garments, out)`` chains the stages, each resumable on its own:

1. ``align``: single-mesh alignment and tracking (paper 5.1), ``OUT/alignment/run.json``;
2. ``segment``: garment segmentation (5.2), ``OUT/segmentation/run.json``;
3. ``track_garments``: multi-cloth alignment (5.3), ``OUT/garments/run.json``;
4. ``undress``: the minimally clothed shape, undressed shapes and displacements (5.4),
   ``OUT/undress/run.json`` (``clothcap retarget`` then dresses other bodies from it).

After every stage it writes ``OUT/run.json`` (``data_schema/run.schema.json``): the resolved
configuration, package and body model versions and hashes, the stages' artifacts (as
``<stage>.<name>``) and, per frame, the pipeline's status (done when every stage finished it;
failed with the stage and the reason otherwise) with every stage's metrics as
``<stage>.<metric>``; its ``pipeline``
entry has the time, frames per second and outcome of each stage. The folder is locked while the
run writes it (:func:`clothcap_torch.io.writer.output_lock`), and a folder made with other
inputs or another configuration is refused unless ``force``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from .body import BodyModel, load_body_model
from .config import Config, load_config, load_garment_config
from .eval.quality import flag_summary, quality_flags
from .io.schema import validate
from .io.sequence import load_sequence
from .io.writer import locks_output, write_json
from .io.layout import STAGE_MANIFESTS, artifact_path, stage_manifest
from .io.layout import STAGES as LAYOUT
from .stages.runner import file_sha256, refuse_other_run

#: The stages ``run`` chains, in order: every registered stage with a manifest.
STAGES = tuple(name for name, layout in LAYOUT.items() if layout.manifest is not None)


@dataclass
class StageResult:
    """What one stage did to a sequence: frame ids finished now, failed, skipped (finished by
    an earlier run) and flagged (finished with warnings), its wall time and its manifest."""

    stage: str
    out: Path
    done: list[int] = field(default_factory=list)
    failed: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)
    flagged: list[int] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def manifest(self) -> Path:
        return stage_manifest(self.out, self.stage)

    @property
    def frames_per_second(self) -> float | None:
        return len(self.done) / self.seconds if self.done and self.seconds > 0 else None

    def record(self) -> dict[str, Any]:
        fps = self.frames_per_second
        return {"stage": self.stage, "done": len(self.done), "failed": self.failed,
                "skipped": len(self.skipped), "flagged": self.flagged,
                "seconds": round(self.seconds, 3),
                "frames_per_second": None if fps is None else round(fps, 4),
                "manifest": STAGE_MANIFESTS[self.stage]}


@dataclass
class RunResult:
    """The pipeline's outcome: per-stage results and the per-frame status of ``OUT/run.json``."""

    out: Path
    stages: list[StageResult]
    frames: list[dict[str, Any]]

    @property
    def manifest(self) -> Path:
        return self.out / "run.json"

    @property
    def failed(self) -> list[int]:
        return [f["frame_id"] for f in self.frames if f["status"] == "failed"]

    @property
    def ok(self) -> bool:
        return not self.failed

    @property
    def flagged(self) -> list[int]:
        """Frames with a quality flag (:mod:`clothcap_torch.eval.quality`), failed included."""
        return [f["frame_id"] for f in self.frames if f.get("flags")]

    def flag_lines(self) -> list[str]:
        """One line per flagged frame, its flags and their figures."""
        return flag_summary({f["frame_id"]: f.get("flags", []) for f in self.frames})


def _setup(config: Config | None, model: BodyModel | None) -> tuple[Config, BodyModel]:
    config = load_config() if config is None else config
    if model is None:
        device = config.runtime.apply()
        model = load_body_model(config.body.model, num_betas=config.body.num_betas,
                                dtype=config.runtime.torch_dtype, device=device)
    return config, model


def _stage(stage: str, out: Path, call: Callable[[], dict[str, Any]]) -> StageResult:
    began = time.perf_counter()
    result = call()
    return StageResult(stage, out, list(result["done"]), list(result["failed"]),
                       list(result.get("skipped", [])), list(result.get("flagged", [])),
                       time.perf_counter() - began)


def align(scan_dir: str | Path, out: str | Path, config: Config | None = None,
          model: BodyModel | None = None, force: bool = False, workers: int = 1,
          fail_fast: bool = False) -> StageResult:
    """Single-mesh alignment and tracking of the scan folder ``scan_dir`` (paper 5.1)."""
    from .stages.align.driver import align_sequence

    config, model = _setup(config, model)
    out = Path(out)
    return _stage("align", out, lambda: align_sequence(scan_dir, out, model, config, force,
                                                       workers, fail_fast))


def segment(out: str | Path, garments: str | Path, config: Config | None = None,
            model: BodyModel | None = None, force: bool = False, workers: int = 1,
            fail_fast: bool = False, mcs_scan: str | Path | None = None) -> StageResult:
    """Garment segmentation of the aligned sequence in ``out`` (paper 5.2); ``garments`` is a
    packaged configuration name or a YAML file; the body under the cloth from the minimally
    clothed scan ``mcs_scan``, else the sequence's ``minimal_scan``, where there is one."""
    from .stages.segment.driver import segment_sequence

    config, model = _setup(config, model)
    out = Path(out)
    return _stage("segment", out, lambda: segment_sequence(out, garments, model, config, force,
                                                           workers, fail_fast, mcs_scan))


def track_garments(out: str | Path, config: Config | None = None,
                   model: BodyModel | None = None, force: bool = False, workers: int = 1,
                   fail_fast: bool = False) -> StageResult:
    """Multi-cloth alignment of the segmented sequence in ``out`` (paper 5.3)."""
    from .stages.garments.driver import track_garments_sequence

    config, model = _setup(config, model)
    out = Path(out)
    return _stage("track_garments", out, lambda: track_garments_sequence(
        out, model, config, force, workers, fail_fast))


def undress(out: str | Path, config: Config | None = None, model: BodyModel | None = None,
            mcs_scan: str | Path | None = None, force: bool = False, workers: int = 1,
            fail_fast: bool = False) -> StageResult:
    """Minimally clothed and undressed shapes, D_dyna and D_cloth of the multi-cloth alignment
    in ``out`` (paper 5.4); the MCS from ``mcs_scan``, else the sequence's ``minimal_scan``,
    else estimated from the sequence."""
    from .stages.undress import undress_sequence

    config, model = _setup(config, model)
    out = Path(out)
    return _stage("undress", out, lambda: undress_sequence(
        out, model, config, mcs_scan=mcs_scan, force=force, workers=workers,
        fail_fast=fail_fast))


def retarget(out: str | Path, target: str = "self", poses: str = "captured",
             config: Config | None = None, model: BodyModel | None = None,
             name: str | None = None, seed: int = 0, frames: list[int] | None = None,
             force: bool = False) -> dict[str, Any]:
    """Dress ``target`` (``self``, ``random:N``, a betas ``.npz`` or a body mesh) in the
    garments captured in ``out`` (after ``undress``; paper Eq. 24-25), with the captured poses
    or a pose file; see :func:`clothcap_torch.stages.dress.retarget`."""
    from .stages.dress import retarget as dress

    config, model = _setup(config, model)
    return dress(out, model, config, target=target, poses=poses, name=name, seed=seed,
                 force=force, frames=frames)


def dress_population(out: str | Path, n: int = 50, seed: int = 0,
                     frames: list[int] | None = None, name: str | None = None,
                     config: Config | None = None, model: BodyModel | None = None,
                     force: bool = False) -> dict[str, Any]:
    """Dress ``n`` sampled adult bodies in the garments captured in ``out`` (paper Fig. 15) at
    the captured ``frames`` (default: the first undressed one), into
    ``OUT/retarget/<name>/`` with a front-view ``contact_sheet.png`` of the first frame."""
    from .stages.dress import Dresser
    from .stages.dress import retarget as dress
    from .viz.preview import contact_sheet, save_png

    config, model = _setup(config, model)
    if frames is None:
        frames = Dresser(out, model, config).frame_ids[:1]
    name = name or f"population_{n}"
    result = dress(out, model, config, target=f"random:{n}", name=name, seed=seed, force=force,
                   frames=frames)
    garments = json.loads(artifact_path(out, "retarget", "summary", name=name).read_text()
                          )["garments"]
    sheet = artifact_path(out, "retarget", "contact_sheet", name=name)
    save_png(sheet, contact_sheet(Path(out), name, result["targets"], frames[0], garments,
                                  columns=min(n, 10)))
    return {**result, "contact_sheet": str(sheet)}


def _frame_status(docs: dict[str, dict[str, Any]], stages: tuple[str, ...] = STAGES
                  ) -> list[dict[str, Any]]:
    """Per frame of the stages' manifests ``docs``: done when every stage in ``stages``
    finished it, else failed (the first stage that failed it and why) or pending (also where
    a stage has no manifest yet: it has not run); the seconds and their timing split summed,
    the metrics prefixed."""
    by_id = {stage: {f["frame_id"]: f for f in docs[stage]["frames"]} if stage in docs else {}
             for stage in stages}
    frames = []
    for entry in docs["align"]["frames"]:
        frame_id = entry["frame_id"]
        record: dict[str, Any] = {"frame_id": frame_id, "status": "done", "seconds": 0.0,
                                  "metrics": {}}
        for stage in stages:
            own = by_id[stage].get(frame_id)
            if own is None or own["status"] == "pending":
                record["status"] = "pending"
                break
            if own["status"] == "failed":
                record.update(status="failed", stage=stage, error=own.get("error", ""))
                break
            record["stage"] = stage
            record["seconds"] += own.get("seconds", 0.0)
            for part, value in own.get("timing", {}).items():
                timing = record.setdefault("timing", {})
                timing[part] = round(timing.get(part, 0.0) + value, 4)
            record["metrics"].update({f"{stage}.{k}": v
                                      for k, v in own.get("metrics", {}).items()})
            if own.get("warnings"):
                record.setdefault("warnings", []).extend(f"{stage}: {w}"
                                                         for w in own["warnings"])
        record["seconds"] = round(record["seconds"], 3)
        frames.append(record)
    return frames


def _write_manifest(out: Path, scan_dir: Path, garments: str, model: BodyModel,
                    config: Config, stages: list[StageResult], attempted: list[str],
                    began: float) -> RunResult:
    """``OUT/run.json`` from the manifests of the ``attempted`` stages (those that finished,
    ``stages``, and one that raised); a frame is done only when every stage of the pipeline
    finished it."""
    names = [s for s in attempted if stage_manifest(out, s).is_file()]
    docs = {s: json.loads(stage_manifest(out, s).read_text()) for s in names}
    base = docs["align"]
    artifacts: dict[str, Any] = {}
    for stage in names:
        artifacts.update({f"{stage}.{k}": v for k, v in docs[stage]["artifacts"].items()})
    frames = _frame_status(docs)
    flags = quality_flags(docs, config.quality)
    for record in frames:
        if flags.get(record["frame_id"]):
            record["flags"] = flags[record["frame_id"]]
    doc = {"schema_version": "1.0", "software": base["software"],
           "input": {**base["input"], "scan_dir": str(scan_dir.resolve()),
                     "garments": garments},
           "config": config.to_dict(), "coordinate_frame": base["coordinate_frame"],
           "fps": base["fps"], "body_model": base["body_model"], "stages": names,
           "frames": frames, "artifacts": artifacts,
           "quality": {"flagged": [f["frame_id"] for f in frames if f.get("flags")]},
           "pipeline": {"seconds": round(time.perf_counter() - began, 3),
                        "stages": [s.record() for s in stages]}}
    if "label_set" in docs[names[-1]]:
        doc["label_set"] = docs[names[-1]]["label_set"]
    validate(doc, "run", str(out / "run.json"))
    write_json(out / "run.json", doc)
    return RunResult(out, stages, frames)


def _check_colours(seq: Any) -> None:
    """Segmentation needs colours: a sequence whose first frame has none fails before the
    alignment spends its time (the first frame read as stored, without the scan checks)."""
    from .segmentation.appearance import SegmentationError

    scan = seq.read_frame(0, check=False)
    if scan.colors is None:
        raise SegmentationError(f"{seq.manifest}: frame {seq.frames[0].frame_id} has no "
                                "colours", expected="per-point or texture colours (the "
                                "segmentation's appearance model needs them)",
                                got=f"{scan.path}: points without colours",
                                fix="re-export the scans with colours, or run `clothcap "
                                    "align` alone")


@locks_output
def run(scan_dir: str | Path, garments: str | Path, out: str | Path,
        config: Config | None = None, model: BodyModel | None = None, force: bool = False,
        workers: int = 1, fail_fast: bool = False,
        progress: Callable[[StageResult], None] | None = None,
        mcs_scan: str | Path | None = None) -> RunResult:
    """Every stage over the scan folder ``scan_dir`` into ``out`` (see the module
    docstring); ``progress`` is called with each stage's result as it ends; ``mcs_scan`` a
    minimally clothed scan of the subject for ``segment`` and ``undress``."""
    config, model = _setup(config, model)
    scan_dir, out = Path(scan_dir), Path(out)
    load_garment_config(garments)          # an unknown configuration fails before any work
    seq = load_sequence(scan_dir)
    _check_colours(seq)
    manifest = out / "run.json"
    if manifest.is_file() and not force:
        existing = json.loads(manifest.read_text())
        refuse_other_run(manifest, existing, {"sha256": file_sha256(seq.manifest),
                                              "garments": str(garments)}, model,
                         config.to_dict(),
                         tuple(s for st in STAGES for s in LAYOUT[st].config_sections))
    began = time.perf_counter()
    steps: dict[str, Callable[[], StageResult]] = {
        "align": lambda: align(scan_dir, out, config, model, force, workers, fail_fast),
        "segment": lambda: segment(out, garments, config, model, force, workers, fail_fast,
                                   mcs_scan),
        "track_garments": lambda: track_garments(out, config, model, force, workers,
                                                 fail_fast),
        "undress": lambda: undress(out, config, model, mcs_scan, force, workers, fail_fast)}
    results: list[StageResult] = []
    attempted: list[str] = []
    written: RunResult | None = None
    for stage in STAGES:
        attempted.append(stage)
        try:
            results.append(steps[stage]())
        finally:   # also when a stage raises (--fail-fast): the stages that finished count
            if stage_manifest(out, "align").is_file():
                written = _write_manifest(out, scan_dir, str(garments), model, config,
                                          results, attempted, began)
        if progress is not None:
            progress(results[-1])
    return written   # set: align either returned or raised


__all__ = ["RunResult", "STAGES", "StageResult", "align", "dress_population", "retarget", "run",
           "segment",
           "track_garments", "undress"]
