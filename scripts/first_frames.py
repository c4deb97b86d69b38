#!/usr/bin/env python
"""Stage 1 (any-pose single-mesh alignment) on a fixed set of first frames away from the A-pose,
against the generator's ground truth (issue 16: mean scan-to-mesh <= 3 mm and MPJPE <= 30 mm on
every frame).

The set: frame i (0-19) is seed 100 + i, motion ``MOTIONS[i % 5]`` of arm_raise, jumping_jack,
walk_turn, squat, arms_cross, from first pose ``POSES[i // 5]`` of t_pose, arms_down, mid_step,
a_pose, started 0.2-1.4 s into the motion and with a garment configuration drawn from the seed
(``--garments NAME``: all in one; the generator's facing is random too). Each frame is one
synthetic scan of ``--points`` points; stage 1 runs on it as ``clothcap align`` runs it (the
default settings, ``--set`` overrides), and the true (non-outlier) scan points are measured
against the aligned mesh A (mean, p95, and the share beyond 10 mm), the body model's joints
against the true joints (MPJPE), the regions the stage judged lost on its body model, and those
it records lost on the aligned mesh A (``clothcap align``'s ``lost`` entry of a stage-1 frame,
flagged ``align.lost``). Prints a table and saves JSON (which also holds each frame's refit
record: the two-way chamfer before and after it, and whether it was kept).

Usage: python scripts/first_frames.py [--frames 0-19] [--points 60000] [--threads 1]
           [--garments NAME] [--set align.KEY=VALUE ...] [--json first_frames.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from clothcap_torch.body import load_body_model
from clothcap_torch.config import RuntimeConfig, SynthConfig, load_config, load_garment_config
from clothcap_torch.geometry.metrics import scan_to_mesh
from clothcap_torch.io.layout import GROUND_TRUTH, ground_truth_dir, ground_truth_path
from clothcap_torch.io.sequence import load_sequence
from clothcap_torch.stages.align.checks import first_frame_lost
from clothcap_torch.stages.align.single_mesh import SingleMeshAligner
from clothcap_torch.synth import synthesize

MOTIONS = ("arm_raise", "jumping_jack", "walk_turn", "squat", "arms_cross")
POSES = ("t_pose", "arms_down", "mid_step", "a_pose")
GARMENTS = ("tshirt_longpants", "tshirt_shorts", "jersey_shortpants", "tshirt_skirt")
#: the goal of issue 16 for every first frame
GOAL_MEAN_MM, GOAL_MPJPE_MM = 3.0, 30.0


def frame_settings(index: int, points: int, garments: str | None = None) -> SynthConfig:
    """The generator's settings of first frame ``index`` of the set (``garments``: every frame
    in that configuration instead of the drawn one)."""
    seed = 100 + index
    rng = np.random.default_rng(seed)
    drawn = str(rng.choice(GARMENTS))
    return SynthConfig(garments=garments or drawn, frames=1, points=points, seed=seed,
                       motion=MOTIONS[index % 5], first_pose=POSES[(index // 5) % 4],
                       start=float(np.round(rng.uniform(0.2, 1.4), 2)))


def measure(index: int, points: int, overrides: list[str], garments: str | None = None
            ) -> dict:
    settings = frame_settings(index, points, garments)
    model = load_body_model("open")
    with tempfile.TemporaryDirectory() as tmp:
        synthesize(Path(tmp) / "seq", settings)
        seq = load_sequence(Path(tmp) / "seq")
        scan = seq.read_frame(0)
        with np.load(ground_truth_path(ground_truth_dir(Path(tmp) / "seq"),
                                       seq.frames[0].frame_id)) as gt:
            true_pose = torch.as_tensor(gt["pose"])[None]
            true_transl = torch.as_tensor(gt["transl"])[None]
            keep = torch.as_tensor(~gt["outlier"])
            true_labels = gt["labels"][~gt["outlier"]]
        with np.load(ground_truth_dir(Path(tmp) / "seq") / GROUND_TRUTH["subject"]) as subject:
            true_betas = torch.as_tensor(subject["betas"], dtype=torch.float32)[None]
    points_t = torch.as_tensor(scan.points)
    aligner = SingleMeshAligner(model, load_config(overrides=overrides).align)
    start = time.perf_counter()
    state = aligner.fit_first_frame(points_t)
    seconds = time.perf_counter() - start
    dist = scan_to_mesh(points_t[keep], state.free[0].detach(),
                        aligner.topology.surface_faces) * 1e3
    with torch.no_grad():
        fitted = model(state.betas, state.pose, state.transl).joints
        true = model(true_betas, true_pose, true_transl).joints
    mpjpe = float((fitted - true).norm(dim=-1).mean()) * 1e3
    mean = float(dist.mean())
    mesh_report, mesh_lost = first_frame_lost(aligner, state, points_t)
    names = load_garment_config(settings.garments).label_names
    refit = next((r.energies for r in state.history if r.phase == "refit"), None)
    by_class = {name: float(dist[true_labels == c].mean()) for c, name in enumerate(names)
                if (true_labels == c).any()}
    return {"frame": index, "seed": settings.seed, "motion": settings.motion,
            "first_pose": settings.first_pose, "start_s": settings.start,
            "garments": settings.garments, "mean_mm": mean,
            "p95_mm": float(np.quantile(dist, 0.95)),
            "beyond_10mm": float((dist > 10).mean()), "mean_mm_by_class": by_class,
            "mpjpe_mm": mpjpe,
            "lost": list(state.report.lost) if state.report is not None else [],
            "mesh_lost": mesh_lost["parts"] if mesh_lost is not None else [],
            "mesh_far_share": mesh_report.far_share,
            "refit_kept": bool(refit and refit.get("kept")), "refit": refit,
            "within_goal": bool(mean <= GOAL_MEAN_MM and mpjpe <= GOAL_MPJPE_MM),
            "seconds": seconds}


def frame_range(text: str) -> list[int]:
    first, _, last = text.partition("-")
    return list(range(int(first), int(last or first) + 1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=frame_range, default=frame_range("0-19"))
    parser.add_argument("--points", type=int, default=60_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--garments", default=None,
                        help="every frame in this configuration (default: drawn per frame)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        metavar="SECTION.KEY=VALUE")
    parser.add_argument("--json", type=Path, default=Path("first_frames.json"))
    args = parser.parse_args()
    RuntimeConfig(threads=args.threads).apply()
    rows = []
    print(f"{'frame':>5} {'motion':<13} {'first pose':<10} {'garments':<18} {'mean':>6} "
          f"{'p95':>6} {'>10mm':>6} {'MPJPE':>6} {'s':>6}  lost (body; mesh)  mean by class")
    for index in args.frames:
        row = measure(index, args.points, args.overrides, args.garments)
        rows.append(row)
        print(f"{index:5d} {row['motion']:<13} {row['first_pose']:<10} {row['garments']:<18} "
              f"{row['mean_mm']:6.2f} {row['p95_mm']:6.1f} {row['beyond_10mm']:6.3f} "
              f"{row['mpjpe_mm']:6.1f} {row['seconds']:6.1f}  {','.join(row['lost']) or '-'}; "
              f"{','.join(row['mesh_lost']) or '-'}  " +
              " ".join(f"{k} {v:.1f}" for k, v in row["mean_mm_by_class"].items()),
              flush=True)
        args.json.write_text(json.dumps({"points": args.points, "overrides": args.overrides,
                                         "frames": rows}, indent=1))
    within = sum(r["within_goal"] for r in rows)
    print(f"within the goal (mean <= {GOAL_MEAN_MM} mm, MPJPE <= {GOAL_MPJPE_MM} mm): "
          f"{within} of {len(rows)}; saved {args.json}")


if __name__ == "__main__":
    main()
