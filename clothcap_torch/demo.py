"""``clothcap demo``: the main job on the embedded default, grown stage by stage.

The embedded default is a synthetic clothed 4D sequence made from the open body model
(``clothcap synth`` with the ``demo`` settings). Stages so far: synthesise the sequence (scan
folder + ground truth), validate it as any input folder is validated, render previews of its
first frame, run the pipeline on it (``clothcap run``: single-mesh alignment, paper 5.1; garment
segmentation, 5.2; one tracked mesh per garment, 5.3; the minimally clothed and undressed
shapes, 5.4, from the sequence's minimally clothed scan), evaluate every stage against the
ground truth, dress a few sampled bodies in the captured garments (5.4, Eq. 24-25) and write
the report page. Finished frames are kept, so a killed demo resumes where it stopped.

Output::

    OUT/sequence/          the synthetic scan folder (sequence.json, scans/, ground_truth/)
    OUT/preview/frame_000000_scan.png, frame_000000_labels.png (true labels),
                frame_000000_segmentation.png (the labels found),
                frame_000000_parts.png (the tracked garment meshes over the scan)
    OUT/report/index.html  the report page: metrics, previews, the garments in 3D
    OUT/run/               the run (run.json): the alignment (alignment/, body/), its
                           segmentation (segmentation/), the garment meshes (garments/), the
                           undressed shapes and displacement maps (undress/), the dressed
                           bodies (retarget/population/, contact_sheet.png) and metrics.json
    OUT/body_info.json     the body model used
    OUT/demo.json          what ran, with the configuration and the metrics' summary
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from . import __version__
from .body import load_body_model
from .body.info import body_info
from .config import Config
from .errors import ClothCapError
from .eval.alignment import evaluate_alignment
from .eval.garments import evaluate_garments
from .eval.undress import evaluate_undress
from .eval.segmentation import evaluate_segmentation
from .io.layout import artifact_path, ground_truth_path
from .io.sequence import load_sequence, validate_sequence
from .io.writer import write_json
from .pipeline import dress_population, run
from .segmentation.palette import label_colours
from .synth import synthesize
from .viz.preview import parts_over_scan, preview_image, preview_meshes, save_png
from .viz.report import write_report


POPULATION = 6   # sampled bodies the demo dresses
RUN = "run"      # the folder of the pipeline's outputs under the demo's OUT


def run_demo(out: Path, config: Config, force: bool = False) -> dict[str, Any]:
    config.runtime.apply()
    out = Path(out)
    model = load_body_model(config.body.model, num_betas=config.body.num_betas)
    info = body_info(model)
    write_json(out / "body_info.json", info)
    demo = config.demo
    settings = dataclasses.replace(config.synth, garments=demo.garments, frames=demo.frames,
                                   points=demo.points, seed=demo.seed, fps=demo.fps,
                                   speed=demo.speed)
    seq_dir = out / "sequence"
    with tqdm(total=demo.frames, desc="synth", unit="frame") as bar:
        synth = synthesize(seq_dir, settings, force=force, progress=lambda k: bar.update(1))
    problems = validate_sequence(seq_dir)
    if problems:
        raise ClothCapError("the synthetic demo sequence does not validate",
                            got="; ".join(map(str, problems[:5])))
    seq = load_sequence(seq_dir)
    scan = seq.read_frame(0)
    with np.load(ground_truth_path(seq.ground_truth, seq.frames[0].frame_id)) as gt:
        labels = gt["labels"].astype(np.int32)
    save_png(out / "preview" / "frame_000000_scan.png", preview_image(scan.points, scan.colors))
    save_png(out / "preview" / "frame_000000_labels.png",
             preview_image(scan.points, label_colours(labels)))
    result = run(seq_dir, demo.garments, out / RUN, config, model, force=force)
    aligned, segmented, tracked, undressed = result.stages
    with np.load(artifact_path(out / RUN, "segment", "segmentation",
                               seq.frames[0].frame_id)) as seg:
        found = seg["point_labels"].astype(np.int32)
    save_png(out / "preview" / "frame_000000_segmentation.png",
             preview_image(scan.points, label_colours(found)))
    meshes, veil = parts_over_scan(scan.points, out / RUN, 0)
    save_png(out / "preview" / "frame_000000_parts.png", preview_meshes(meshes, veil))
    metrics = {"alignment": evaluate_alignment(out / RUN, seq_dir, model),
               "segmentation": evaluate_segmentation(out / RUN, seq_dir),
               "garments": evaluate_garments(out / RUN, seq_dir, model),
               "undress": evaluate_undress(out / RUN, seq_dir, model)}
    write_json(out / RUN / "metrics.json", metrics)
    dressed = dress_population(out / RUN, POPULATION, frames=[0], name="population",
                               config=config, model=model, force=force)
    report = write_report(out / RUN, model, report_dir=out / "report", config=config)
    summary = {
        "clothcap_torch": __version__,
        "stages": ["synth", "validate", "preview", "align", "segment", "track_garments",
                   "undress", "evaluate", "retarget", "report"],
        "body_model": {"name": model.name, "fingerprint": info["fingerprint"]},
        "config": config.to_dict(),
        "sequence": str(seq_dir),
        "frames": demo.frames,
        "frames_written": synth["written"],
        "frames_skipped": [k for k in range(demo.frames) if k not in synth["written"]],
        "run": str(result.manifest),
        **{s.stage: s.record() for s in (aligned, segmented, tracked, undressed)},
        "retarget": dressed,
        "report": report["html"],
        "metrics": {stage: m["summary"] for stage, m in metrics.items()},
    }
    write_json(out / "demo.json", summary)
    return summary
