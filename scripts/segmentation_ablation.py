#!/usr/bin/env python
"""Segmentation ablations on aligned synthetic sequences (the paper's Fig. 6 comparison and
issue 17's evidence beyond colour).

For each OUT folder of ``clothcap align`` on a ``clothcap synth`` sequence, segments every frame
in memory with

  colour      the paper's MRF: colour and the garment prior (no geometry, boundary or time);
  +geometry   colour plus the scan's offset from the inner body (segment.w_geometry);
  +boundary   +geometry, and Potts weights lowered across offset steps (segment.w_boundary);
  +time       +geometry, and the previous frame's labels as a prior (segment.w_time);
  full        the default settings (configs/default.yaml);
  no_level    full, the offsets from the inner body itself (no skin level,
              segment.skin_level_smoothing 0);
  no_prior    full, with the garment prior's costs set to zero;
  gmm_only    every scan point labelled by its colour alone (argmax of full's GMMs);
  no_refine   full, scan points labelled by their nearest vertex only;

and prints, per variant, the accuracy (share of true, non-outlier scan points labelled right;
min and mean over frames), the least class IoU over frames and classes, the fewest rings the
segmenter named in a frame and the least label evidence (``label_evidence_<garment>``: how much
besides the prior tells a garment from skin), as a table, saved as JSON. ``--variants`` picks some.
With ``--minimal-scan`` the variants with geometry take the sequence's minimally clothed scan's
MCS as the inner body, as ``clothcap segment`` does where the manifest names one
(``segment.inner_from_minimal_scan``); without it, the model fitted from inside (a capture with
no minimally clothed scan).

Usage: python scripts/segmentation_ablation.py OUT [OUT ...] --garments NAME [NAME ...]
           [--variants colour full ...] [--minimal-scan] [--json segmentation_ablation.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from clothcap_torch.body import load_body_model
from clothcap_torch.config import load_config, load_garment_config
from clothcap_torch.io.sequence import load_sequence
from clothcap_torch.segmentation.appearance import colour_features
from clothcap_torch.segmentation.geometry import BodyParameters, MinimalShape
from clothcap_torch.stages.minimal_scan import mcs_of_scan, minimal_scan_source
from clothcap_torch.stages.segment.segmenter import Segmenter
from clothcap_torch.io.layout import stage_manifest


def _scores(labels: np.ndarray, truth: np.ndarray, classes: int) -> tuple[float, float]:
    """Accuracy and the least class IoU of ``labels`` against ``truth`` (-1: outlier)."""
    keep = truth >= 0
    accuracy = float((labels[keep] == truth[keep]).mean())
    ious = []
    for c in range(classes):
        union = ((labels == c) | (truth == c))[keep].sum()
        ious.append(((labels == c) & (truth == c))[keep].sum() / union if union else 1.0)
    return accuracy, float(np.min(ious))


def variants(base) -> dict:
    """The ablation's settings, from the default ``segment`` config ``base``."""
    plain = dataclasses.replace(base, w_geometry=0.0, w_boundary=0.0, w_time=0.0)
    geometry = dataclasses.replace(plain, w_geometry=base.w_geometry or 1.0)
    return {"colour": plain, "+geometry": geometry,
            "+boundary": dataclasses.replace(geometry, w_boundary=base.w_boundary or 2.0),
            "+time": dataclasses.replace(geometry, w_time=base.w_time or 1.0),
            "full": base, "no_level": dataclasses.replace(base, skin_level_smoothing=0.0),
            "no_prior": dataclasses.replace(base, prior_costs=(0.0, 0.0, 0.0)),
            "no_refine": dataclasses.replace(base, boundary_neighbours=1)}


def ablate(out: Path, garments: str, names: list[str], minimal_scan: bool = False
           ) -> dict[str, dict[str, float]]:
    run = json.loads(stage_manifest(out, "align").read_text())
    seq = load_sequence(run["input"]["manifest"])
    model = load_body_model("open")
    config = load_garment_config(garments)
    settings_of = variants(load_config().segment)
    minimal = None
    if minimal_scan:
        if seq.minimal_scan is None:
            raise SystemExit(f"{out}: --minimal-scan, but its sequence has no minimal_scan")
        rest, betas, _, _ = mcs_of_scan(out, seq, None, minimal_scan_source(seq, None), model,
                                        load_config())   # the segmentation's, if it made one
        minimal = MinimalShape(rest[0].double().numpy(), betas[0].double().numpy())
    scores: dict[str, list[tuple[float, float, float]]] = {name: [] for name in names}
    for name in names:
        settings = settings_of["full" if name == "gmm_only" else name]
        segmenter = Segmenter(model, config, settings, minimal=minimal)
        state = None
        for index, entry in enumerate(seq.frames):
            scan = seq.read_frame(index)
            with np.load(out / "alignment" / "frames" / f"frame_{entry.frame_id:06d}.npz") as f:
                vertices = f["vertices"].astype(np.float64)
                body = BodyParameters.of(f)
            with np.load(seq.ground_truth / "frames" / f"frame_{entry.frame_id:06d}.npz") as g:
                truth = g["labels"].astype(np.int64)
            result, state = segmenter.segment(vertices, scan.points, scan.colors, state,
                                              entry.frame_id, body)
            labels = result.point_labels if name != "gmm_only" else np.argmax(
                state.gmms.posterior(colour_features(scan.colors)), 1)
            evidence = min(v for k, v in result.metrics.items()
                           if k.startswith("label_evidence_"))
            scores[name].append((*_scores(labels, truth, segmenter.num_classes),
                                 result.metrics["rings_found"], evidence))
    return {name: {"accuracy_min": min(a for a, *_ in s),
                   "accuracy_mean": float(np.mean([a for a, *_ in s])),
                   "iou_min": min(m for _, m, *_ in s), "rings_named_min": min(r[2] for r in s),
                   "evidence_min": min(r[3] for r in s),
                   "frames": len(s)} for name, s in scores.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("outs", type=Path, nargs="+")
    parser.add_argument("--garments", nargs="+", required=True)
    parser.add_argument("--variants", nargs="+", default=["colour", "+geometry", "+boundary",
                                                           "+time", "full", "gmm_only"],
                        choices=[*variants(load_config().segment), "gmm_only"])
    parser.add_argument("--minimal-scan", action="store_true",
                        help="the sequences' minimally clothed scans' MCS as the inner body")
    parser.add_argument("--json", type=Path, default=Path("segmentation_ablation.json"))
    args = parser.parse_args(argv)
    if len(args.garments) != len(args.outs):
        parser.error("give one --garments name per OUT folder")
    results = {str(out): {"garments": g, **ablate(out, g, args.variants, args.minimal_scan)}
               for out, g in zip(args.outs, args.garments)}
    print(f"{'sequence':<40} {'variant':<10} {'acc min':>8} {'acc mean':>9} {'IoU min':>8} "
          f"{'rings':>6} {'evidence':>9}")
    for out, res in results.items():
        for name in args.variants:
            r = res[name]
            print(f"{out[-40:]:<40} {name:<10} {r['accuracy_min']:>8.4f} "
                  f"{r['accuracy_mean']:>9.4f} {r['iou_min']:>8.4f} "
                  f"{r['rings_named_min']:>6.0f} {r['evidence_min']:>9.3f}")
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"saved {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
