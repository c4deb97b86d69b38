"""The segmentation driver: every aligned frame of a sequence, in order, resumable
(``clothcap segment``), and what later stages read of its output."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ...body import BodyModel
from ...config import Config, GarmentConfig, load_garment_config
from ...errors import ClothCapError
from ...io.chunk import read_chunk, windowed
from ...io.layout import artifact_path, load_stage_run, stage_manifest
from ...io.schema import read_arrays
from ...io.sequence import load_sequence
from ...io.writer import locks_output, write_json, write_npz, write_ply
from ...segmentation.appearance import AppearancePool, ClassGMMs
from ...segmentation.geometry import BodyParameters, InnerBody, MinimalShape
from ...segmentation.palette import label_colours
from ..minimal_scan import mcs_of_scan, minimal_scan_source, scan_doubts
from ..runner import RunManifest, drive_frames, require_done
from .segmenter import FrameSegmentation, Segmenter, SegmentState


def segment_run(out: str | Path, model: BodyModel) -> tuple[Any, GarmentConfig, dict[int, str],
                                                             dict[str, Any]]:
    """What a later stage needs of ``clothcap segment``'s output in ``out``: the scan sequence,
    the garment configuration, the status of every frame and the segmentation's run.json."""
    out = Path(out)
    doc = load_stage_run(stage_manifest(out, "segment"), model,
                         f"clothcap segment {out} --garments CONFIG")
    used = json.loads(artifact_path(out, "segment", "garments").read_text())
    garments = load_garment_config(used.get("source", used["name"]))
    if list(garments.label_names) != used["labels"]:
        raise ClothCapError(f"the garment configuration {used.get('source')} changed since "
                            f"{out} was segmented", expected=str(used["labels"]),
                            got=str(list(garments.label_names)),
                            fix="segment again (clothcap segment --force)")
    seq = windowed(load_sequence(doc["input"]["manifest"]), out)
    return seq, garments, {f["frame_id"]: f["status"] for f in doc["frames"]}, doc


def _state_arrays(state: SegmentState, frame_id: int) -> dict[str, np.ndarray]:
    arrays = {**state.pool.to_arrays(), **state.reference.to_arrays("reference_"),
              **state.gmms.to_arrays("gmm_"),
              "vertex_labels": state.vertex_labels.astype(np.int16),
              "frame_id": np.int64(frame_id)}
    if state.inner is not None:
        arrays.update(state.inner.to_arrays())
    return arrays


def _load_state(path: Path) -> tuple[SegmentState, int]:
    with np.load(path) as data:
        arrays = dict(data)
    state = SegmentState(AppearancePool.from_arrays(arrays),
                         ClassGMMs.from_arrays(arrays, "reference_"),
                         ClassGMMs.from_arrays(arrays, "gmm_"),
                         arrays["vertex_labels"].astype(np.int64), InnerBody.from_arrays(arrays))
    return state, int(arrays["frame_id"])


def _write_frame(out: Path, frame_id: int, result: FrameSegmentation, vertices: np.ndarray,
                 faces: np.ndarray, garments: GarmentConfig) -> None:
    rings = {f"ring_{garment.name}__{name}": loop.astype(np.int32)
             for garment, found in zip(garments.garments, result.rings)
             for name, loop in found.named.items()}
    write_ply(artifact_path(out, "segment", "segmented_mesh", frame_id), vertices, faces,
              vertex_colors=label_colours(result.vertex_labels))
    write_npz(artifact_path(out, "segment", "segmentation", frame_id),
              vertex_labels=result.vertex_labels.astype(np.int16),
              point_labels=result.point_labels.astype(np.int16),
              vertex_probabilities=result.vertex_probabilities.astype(np.float32),
              point_probabilities=result.point_probabilities.astype(np.float16),
              point_ring=result.point_ring.astype(np.int16), **rings)


def minimal_shape(out: Path, seq: Any, mcs_scan: str | Path | None, source: str,
                  model: BodyModel, config: Config, clothed_betas: np.ndarray
                  ) -> tuple[MinimalShape, list[str]]:
    """The subject's minimally clothed shape, the inner body of the geometric evidence: the
    MCS of the minimally clothed scan ``source`` (:func:`..minimal_scan.mcs_of_scan`), written
    to ``OUT/segmentation/minimal_shape.npz`` where fitted now; and the first frame's warnings
    on it (:func:`..minimal_scan.scan_doubts`, against that frame's stage-1 betas
    ``clothed_betas`` (S,))."""
    rest, betas, stats, _ = mcs_of_scan(out, seq, mcs_scan, source, model, config, keep=True)
    shape = MinimalShape(rest[0].cpu().double().numpy(), betas[0].cpu().double().numpy())
    return shape, scan_doubts(model, config, source, stats, shape.betas, clothed_betas)


def _minimal_scan(seq: Any, mcs_scan: str | Path | None, config: Config) -> str | None:
    """The minimally clothed scan the segmentation's inner body comes from, or None (none
    given, or ``segment.inner_from_minimal_scan`` or the geometry off)."""
    cfg = config.segment
    return minimal_scan_source(seq, mcs_scan) \
        if cfg.w_geometry > 0 and cfg.inner_from_minimal_scan else None


@locks_output
def segment_sequence(out: str | Path, garments: str | Path, model: BodyModel, config: Config,
                     force: bool = False, workers: int = 1, fail_fast: bool = False,
                     mcs_scan: str | Path | None = None) -> dict[str, Any]:
    """Segment every aligned frame of ``out`` (the folder of ``clothcap align``).

    Writes ``OUT/segmentation/`` (see :data:`ARTIFACTS`) and its manifest
    ``OUT/segmentation/run.json``. Frames run in order, since each frame's appearance model
    comes from the earlier ones; a rerun resumes after the last finished frame. A frame whose
    result is doubtful (a ring not found, a class almost absent, low colour confidence) is done
    but carries ``warnings``; a frame that was not aligned, or whose scan cannot be read, fails.
    With a minimally clothed scan of the subject (``mcs_scan``, else the manifest's
    ``minimal_scan``) and ``segment.inner_from_minimal_scan``, the geometric evidence's inner
    body is that scan's MCS (:func:`minimal_shape`), fitted when the first frame is segmented.
    """
    out = Path(out)
    aligned = load_stage_run(stage_manifest(out, "align"), model,
                             f"clothcap align SCAN_DIR --out {out}")
    config_garments = load_garment_config(garments)
    seq = windowed(load_sequence(aligned["input"]["manifest"]), out)
    ids = [f.frame_id for f in seq.frames]
    status = {f["frame_id"]: f["status"] for f in aligned["frames"]}
    config_doc = {"name": config_garments.name, "labels": list(config_garments.label_names),
                  "ring_table": [list(r) for r in config_garments.ring_table],
                  "priors": {name: dict(prior.levels) for name, prior in
                             zip(config_garments.label_names, config_garments.priors)}}
    source = _minimal_scan(seq, mcs_scan, config)
    inputs = {"garments": config_doc, **({} if source is None else {"minimal_scan": source})}
    run = RunManifest(out, "segment", seq, model, config, force, config_garments.label_names,
                      inputs=inputs)
    segmenter = Segmenter(model, config_garments, config.segment)
    state: SegmentState | None = None
    start = 0
    state_path = artifact_path(out, "segment", "state")
    if not force and state_path.is_file():  # resume after the frame the state belongs to
        loaded, last = _load_state(state_path)
        if last in ids and all(run.frame(i)["status"] in ("done", "failed")
                               for i in ids[:ids.index(last) + 1]):
            state, start = loaded, ids.index(last) + 1
    chunk = read_chunk(out)
    if state is None and chunk is not None and chunk.seed is not None:
        # a later chunk starts from the appearance state chunk 0 ended with
        state, _ = _load_state(artifact_path(chunk.seed, "segment", "state"))
    run.write()
    faces = model.data.faces

    def process(item: dict[str, Any]) -> tuple[dict[str, Any], dict[str, str]]:
        nonlocal state
        frame_id = item["frame_id"]
        require_done(status, frame_id, "align")
        fit = read_arrays(artifact_path(out, "align", "alignment", frame_id),
                          ("vertices", "betas", "pose", "transl"),
                          f"clothcap align SCAN_DIR --out {out}")
        vertices = fit["vertices"].astype(np.float64)
        colors = item["colors"].numpy() if "colors" in item else None
        doubts: list[str] = []
        if state is None and source is not None and segmenter.minimal is None:
            segmenter.minimal, doubts = minimal_shape(   # the first frame's inner body
                out, seq, mcs_scan, source, model, config, fit["betas"].astype(np.float64))
        result, new_state = segmenter.segment(vertices, item["points"].numpy(), colors,
                                              state, frame_id, BodyParameters.of(fit))
        result.warnings.extend(doubts)
        if state is None:   # the configuration with the first frame that fits it
            write_json(artifact_path(out, "segment", "garments"),
                       {**config_doc, "source": str(garments)})
        _write_frame(out, frame_id, result, vertices, faces, config_garments)
        write_npz(state_path, **_state_arrays(new_state, frame_id))
        entry: dict[str, Any] = {"metrics": result.metrics}
        if result.warnings:
            entry["warnings"] = result.warnings
        state = new_state
        return entry, {"confidence": f"{result.metrics['confidence']:.3f}"}

    results: dict[str, Any] = {"done": [], "failed": [], "flagged": [], "skipped": ids[:start]}
    return drive_frames(run, seq, start, "segment", process, results, workers, fail_fast,
                        lambda: state is None)


__all__ = ["minimal_shape", "segment_run", "segment_sequence"]
