"""Single-mesh alignment (paper 5.1): recovery of known parameters, accuracy on synthetic clothed
sequences, resumable outputs, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from clothcap_torch.body import load_body_model
from clothcap_torch.config import SynthConfig, load_config
from clothcap_torch.eval.alignment import evaluate_alignment
from clothcap_torch.io.scans import Scan, write_scan_ply
from clothcap_torch.io.schema import check_arrays, validate
from clothcap_torch.io.sequence import import_folder
from clothcap_torch.io.layout import stage_manifest
from clothcap_torch.io.layout import STAGES
from clothcap_torch.stages.align.driver import align_sequence
from clothcap_torch.stages.align.single_mesh import AlignmentError, SingleMeshAligner
from clothcap_torch.synth import synthesize
from clothcap_torch.synth.scanner import Surface, sample_surfaces

ARTIFACTS = STAGES["align"].artifacts


def _model_scan(model, betas, pose, transl, n=15_000, seed=0):
    """Points sampled uniformly on the posed body model itself (no clothes, no noise)."""
    with torch.no_grad():
        out = model(betas, pose, transl)
    data = model.data
    faces = data.faces[~data.interior_mask[data.faces].all(1)]
    verts = out.vertices[0].double().numpy()
    surf = Surface(verts, faces, 0, 0, 0, np.zeros(len(faces), bool), np.zeros(len(verts)),
                   1.0, verts)
    pts = sample_surfaces([surf], n, np.random.default_rng(seed)).points
    return torch.as_tensor(pts, dtype=torch.float32), out


def test_recovers_known_shape_and_pose_from_a_model_scan():
    model = load_body_model("open")
    gen = torch.Generator().manual_seed(0)
    betas = 0.8 * torch.randn(1, model.num_betas, generator=gen)
    pose = torch.as_tensor(model.pose_prior().mean, dtype=torch.float32)[None] \
        + 0.05 * torch.randn(1, 72, generator=gen)
    pose[0, :3] = torch.tensor([0.0, 1.0, 0.0])  # any facing
    transl = torch.tensor([[0.3, 0.9, -0.2]])
    points, truth = _model_scan(model, betas, pose, transl)
    aligner = SingleMeshAligner(model, load_config().align)
    state = aligner.fit_model(points)
    with torch.no_grad():
        fit = model(state.betas, state.pose, state.transl)
    v2v = (fit.vertices - truth.vertices).norm(dim=-1).mean() * 1e3
    mpjpe = (fit.joints - truth.joints).norm(dim=-1).mean() * 1e3
    # measured: v2v 4.84 / MPJPE 4.75 mm on 1 thread, 6.54 / 6.05 on 2 (no limb search; the
    # weak pose prior of issue 16); 3.6-4.1 mm with the old prior (0.002)
    assert v2v < 8.0 and mpjpe < 8.0, (float(v2v), float(mpjpe))
    assert abs(float(state.pose[0, 1]) - 1.0) < 0.02  # the facing was found


def test_frames_are_aligned_and_written(aligned):
    _seq, out, model, result = aligned
    assert result["done"] == [0, 1, 2, 3] and result["failed"] == []
    run = json.loads(stage_manifest(out, "align").read_text())
    validate(run, "run", "alignment/run.json")
    sizes = check_arrays(str(out / "alignment" / "template.npz"),
                         ARTIFACTS["template"]["arrays"], {"V": model.num_vertices})
    for frame in run["frames"]:
        assert frame["status"] == "done"
        path = out / "alignment" / "frames" / f"frame_{frame['frame_id']:06d}.npz"
        check_arrays(str(path), ARTIFACTS["alignment"]["arrays"], {"V": sizes["V"]})
    energies = json.loads((out / "alignment" / "frames" / "frame_000000_energies.json")
                          .read_text())
    # the model rounds carry the priors; the free-form rounds (pose held) the coupling
    assert {"data", "pose_prior", "shape_prior"} <= set(
        next(r for r in energies if r["phase"] == "model")["energies"])
    assert {"data", "coupling", "laplacian"} <= set(energies[-1]["energies"])
    # an A-pose first frame passes the paper's fit: no search of its candidates, only the
    # refit's (recorded, kept or not)
    phases = [r["phase"] for r in energies]
    assert "limb_search" not in phases and "refit" in phases


def test_alignment_accuracy_against_ground_truth(aligned):
    seq, out, model, _ = aligned
    metrics = evaluate_alignment(out, seq, model)
    for frame in metrics["frames"]:
        assert frame["scan_to_alignment_mean_mm"] < 3.0, frame
        assert frame["mpjpe_mm"] < 25.0, frame


def test_second_configuration_and_seed(tmp_path):
    seq = tmp_path / "seq"
    synthesize(seq, SynthConfig(garments="jersey_shortpants", frames=2, points=30_000, seed=7))
    model = load_body_model("open")
    align_sequence(seq, tmp_path / "out", model, load_config(), workers=0)
    metrics = evaluate_alignment(tmp_path / "out", seq, model)
    assert metrics["summary"]["scan_to_alignment_mean_mm"]["max"] < 3.0, metrics["summary"]
    assert metrics["summary"]["mpjpe_mm"]["max"] < 25.0, metrics["summary"]


def test_rerun_resumes_after_the_last_finished_frame(aligned):
    seq, out, model, _ = aligned
    last = out / "alignment" / "frames" / "frame_000003.npz"
    before = (out / "alignment" / "frames" / "frame_000001.ply").stat().st_mtime_ns
    last.unlink()
    result = align_sequence(seq, out, model, load_config(), workers=0)
    assert result["skipped"] == [0, 1, 2] and result["done"] == [3]
    assert (out / "alignment" / "frames" / "frame_000001.ply").stat().st_mtime_ns == before


def _single_frame(folder, points):
    write_scan_ply(folder / "frame_000000.ply", Scan(points=points.astype(np.float32)))
    import_folder(folder, units="m")


def test_nearly_empty_first_frame_is_an_error(tmp_path):
    pts = np.zeros((50, 3))
    pts[:, 1] = np.linspace(0, 1.7, 50)
    _single_frame(tmp_path, pts)
    with pytest.raises(AlignmentError, match="too few"):
        align_sequence(tmp_path, tmp_path / "out", load_body_model("open"), load_config(),
                       workers=0)


def test_far_from_origin_is_handled_and_upside_down_is_refused(tmp_path):
    model = load_body_model("open")
    pose = torch.as_tensor(model.pose_prior().mean, dtype=torch.float32)[None]
    points, _ = _model_scan(model, torch.zeros(1, model.num_betas), pose,
                            torch.tensor([[0.0, 0.85, 0.0]]), n=8000)
    far = tmp_path / "far"
    far.mkdir()
    _single_frame(far, points.numpy() + [40.0, 0.0, -25.0])
    result = align_sequence(far, far / "out", model, load_config(), workers=0)
    run = json.loads(stage_manifest(far / "out", "align").read_text())
    assert result["done"] == [0] and run["frames"][0]["metrics"]["scan_to_mesh_mean_mm"] < 3
    flipped = tmp_path / "flipped"
    flipped.mkdir()
    _single_frame(flipped, points.numpy() * [1.0, -1.0, 1.0] + [0.0, 1.7, 0.0])
    with pytest.raises(AlignmentError, match="implausible"):
        align_sequence(flipped, flipped / "out", model, load_config(), workers=0)
    run = json.loads(stage_manifest(flipped / "out", "align").read_text())
    assert run["frames"][0]["status"] == "failed" and "implausible" in run["frames"][0]["error"]


def test_lbfgs_rounds_undo_a_step_into_nan():
    """An energy undefined past x = 1.2 with its minimum beyond: the line search runs into
    NaN; the round gives back the start, finite, instead of NaN parameters."""
    from clothcap_torch.optim import make_lbfgs, run_lbfgs

    x = torch.tensor([0.5], dtype=torch.float64, requires_grad=True)
    optimizer = make_lbfgs([x], 20)
    terms, _, _ = run_lbfgs(optimizer, lambda: {"e": ((x - 3.0) ** 2).sum()
                                             + torch.log(1.2 - x).sum()})
    assert torch.isfinite(x).all() and math.isfinite(terms["e"])
    assert x.item() <= 1.2


def test_lbfgs_keeps_the_curvature_pairs_asked_for():
    """A quadratic in 6 unknowns with curvatures 1..10^5 (ill-conditioned, as undressing's
    D_dyna under its Laplacian), 20 LBFGS iterations keeping 1, 2 or 6 curvature pairs
    (``history``; undressing keeps ``retarget.undress_history``): measured 75.8, 19.1 and 8.8
    from 111,111 at the start, so the more pairs kept, the lower it ends."""
    from clothcap_torch.optim import make_lbfgs, run_lbfgs

    scales = torch.logspace(0, 5, 6, dtype=torch.float64)
    ends = []
    for history in (1, 2, 6):
        x = torch.ones(6, dtype=torch.float64, requires_grad=True)
        optimizer = make_lbfgs([x], 20, history)
        assert optimizer.defaults["history_size"] == history
        terms, _, _ = run_lbfgs(optimizer, lambda: {"e": (scales * x ** 2).sum()})
        ends.append(terms["e"])
    assert ends[2] < ends[1] < ends[0] < 1e-3 * float(scales.sum())
