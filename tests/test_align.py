"""Single-mesh alignment end to end on a tiny synthetic sequence (work in progress: issue 4).

What is asserted holds today; the recovery of beta/pose from a perturbed A-pose is not yet met
and is not claimed here.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from clothcap_torch.body import load_body_model
from clothcap_torch.config import SynthConfig, load_config
from clothcap_torch.eval.alignment import evaluate_alignment
from clothcap_torch.io.schema import check_arrays, validate
from clothcap_torch.stages.sequence import ARTIFACTS, align_sequence
from clothcap_torch.synth import synthesize


@pytest.fixture(scope="module")
def aligned(tmp_path_factory):
    root = tmp_path_factory.mktemp("align")
    seq = root / "seq"
    synthesize(seq, SynthConfig(garments="tshirt_longpants", frames=3, points=20_000, seed=2))
    out = root / "out"
    model = load_body_model("open")
    result = align_sequence(seq, out, model, load_config(), workers=0)
    return seq, out, model, result


def test_frames_are_aligned_and_written(aligned):
    seq, out, model, result = aligned
    assert result["done"] == [0, 1, 2] and result["failed"] == []
    run = json.loads((out / "run.json").read_text())
    validate(run, "run", "run.json")
    sizes = check_arrays(str(out / "alignment" / "template.npz"),
                         ARTIFACTS["template"]["arrays"], {"V": model.num_vertices})
    for frame in run["frames"]:
        assert frame["status"] == "done"
        path = out / "alignment" / "frames" / f"frame_{frame['frame_id']:06d}.npz"
        check_arrays(str(path), ARTIFACTS["alignment"]["arrays"], {"V": sizes["V"]})


def test_alignment_accuracy_against_ground_truth(aligned):
    seq, out, model, _ = aligned
    metrics = evaluate_alignment(out, seq, model)
    for frame in metrics["frames"]:
        assert frame["scan_to_alignment_mean_mm"] < 3.0, frame
        assert frame["mpjpe_mm"] < 35.0, frame


def test_rerun_resumes_after_the_last_finished_frame(aligned):
    seq, out, model, _ = aligned
    last = out / "alignment" / "frames" / "frame_000002.npz"
    before = (out / "alignment" / "frames" / "frame_000001.ply").stat().st_mtime_ns
    last.unlink()
    result = align_sequence(seq, out, model, load_config(), workers=0)
    assert result["skipped"] == [0, 1] and result["done"] == [2]
    assert (out / "alignment" / "frames" / "frame_000001.ply").stat().st_mtime_ns == before


def test_nearly_empty_first_frame_is_an_error(tmp_path):
    from clothcap_torch.io.scans import Scan, write_scan_ply
    from clothcap_torch.io.sequence import import_folder
    from clothcap_torch.stages.single_mesh import AlignmentError

    pts = np.zeros((50, 3), np.float32)
    pts[:, 1] = np.linspace(0, 1.7, 50)
    write_scan_ply(tmp_path / "frame_000000.ply", Scan(points=pts))
    import_folder(tmp_path, units="m")
    with pytest.raises(AlignmentError, match="too few"):
        align_sequence(tmp_path, tmp_path / "out", load_body_model("open"), load_config(),
                       workers=0)
