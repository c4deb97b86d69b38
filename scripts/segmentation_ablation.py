#!/usr/bin/env python
"""Segmentation ablations on aligned synthetic sequences (the paper's Fig. 6 comparison).

For each OUT folder of ``clothcap align`` on a ``clothcap synth`` sequence, segments every frame
in memory with

  full        the MRF of paper 5.2 with the default settings;
  no_prior    the same MRF with the garment prior's costs set to zero (appearance + Potts);
  gmm_only    every scan point labelled by its colour alone (argmax of the same GMMs);
  no_refine   the full MRF, scan points labelled by their nearest vertex only;

and prints accuracy (share of true, non-outlier scan points labelled right; min over frames)
and mean IoU (min over frames) as a table, saved as JSON.

Usage: python scripts/segmentation_ablation.py OUT [OUT ...] --garments NAME [NAME ...]
           [--json segmentation_ablation.json]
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
from clothcap_torch.stages.segment import Segmenter
from clothcap_torch.stages.sequence import stage_manifest


def _scores(labels: np.ndarray, truth: np.ndarray, classes: int) -> tuple[float, float]:
    keep = truth >= 0
    accuracy = float((labels[keep] == truth[keep]).mean())
    ious = []
    for c in range(classes):
        union = ((labels == c) | (truth == c))[keep].sum()
        ious.append(((labels == c) & (truth == c))[keep].sum() / union if union else 1.0)
    return accuracy, float(np.mean(ious))


def ablate(out: Path, garments: str) -> dict[str, dict[str, float]]:
    run = json.loads(stage_manifest(out, "align").read_text())
    seq = load_sequence(run["input"]["manifest"])
    model = load_body_model("open")
    config = load_garment_config(garments)
    base = load_config().segment
    variants = {"full": base, "no_prior": dataclasses.replace(base, prior_costs=(0.0, 0.0, 0.0)),
                "no_refine": dataclasses.replace(base, boundary_neighbours=1)}
    scores: dict[str, list[tuple[float, float]]] = {name: [] for name in
                                                    (*variants, "gmm_only")}
    for name, settings in variants.items():
        segmenter = Segmenter(model, config, settings)
        state = None
        for index, entry in enumerate(seq.frames):
            scan = seq.read_frame(index)
            with np.load(out / "alignment" / "frames" / f"frame_{entry.frame_id:06d}.npz") as f:
                vertices = f["vertices"].astype(np.float64)
            with np.load(seq.ground_truth / "frames" / f"frame_{entry.frame_id:06d}.npz") as g:
                truth = g["labels"].astype(np.int64)
            result, state = segmenter.segment(vertices, scan.points, scan.colors, state,
                                              entry.frame_id)
            scores[name].append(_scores(result.point_labels, truth, segmenter.num_classes))
            if name == "full":
                colour_only = np.argmax(state.gmms.posterior(colour_features(scan.colors)), 1)
                scores["gmm_only"].append(_scores(colour_only, truth, segmenter.num_classes))
    return {name: {"accuracy_min": min(a for a, _ in s), "accuracy_mean": float(np.mean(
        [a for a, _ in s])), "mean_iou_min": min(m for _, m in s), "frames": len(s)}
        for name, s in scores.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("outs", type=Path, nargs="+")
    parser.add_argument("--garments", nargs="+", required=True)
    parser.add_argument("--json", type=Path, default=Path("segmentation_ablation.json"))
    args = parser.parse_args(argv)
    if len(args.garments) != len(args.outs):
        parser.error("give one --garments name per OUT folder")
    results = {str(out): {"garments": g, **ablate(out, g)}
               for out, g in zip(args.outs, args.garments)}
    print(f"{'sequence':<40} {'variant':<10} {'acc min':>8} {'acc mean':>9} {'mIoU min':>9}")
    for out, res in results.items():
        for name in ("full", "no_refine", "no_prior", "gmm_only"):
            r = res[name]
            print(f"{out[-40:]:<40} {name:<10} {r['accuracy_min']:>8.4f} "
                  f"{r['accuracy_mean']:>9.4f} {r['mean_iou_min']:>9.4f}")
    args.json.write_text(json.dumps(results, indent=2) + "\n")
    print(f"saved {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
