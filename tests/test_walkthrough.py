"""docs/your-own-scans.md: its commands, as written, run on a synthetic sequence laid out like a
BUFF capture (``<name>.<%06d>.ply`` in mm, no sequence.json) and like a 4D-DRESS take
(``Meshes_pkl/mesh-f*.pkl`` in m with a rotation in ``basic_info.pkl`` and per-point labels);
then the outputs are checked against the generator's ground truth."""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import re
import shlex
from pathlib import Path

import numpy as np
import pytest

from clothcap_torch.cli import main
from clothcap_torch.config import SynthConfig
from clothcap_torch.io.layout import ground_truth_dir, ground_truth_path
from clothcap_torch.io.scans import write_scan_ply
from clothcap_torch.io.sequence import load_sequence
from clothcap_torch.synth import synthesize

DOC = Path(__file__).resolve().parents[1] / "docs" / "your-own-scans.md"
#: a turn about +Y by 90 degrees: the 4D-DRESS take's ``basic_info.pkl`` rotation
TAKE_ROTATION = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def _commands() -> list[str]:
    """The command lines of the document's tested bash blocks, in order."""
    blocks = re.findall(r"<!-- tested: walkthrough \(tests/test_walkthrough.py\) -->\s*"
                        r"```bash\n(.*?)```", DOC.read_text(), re.S)
    assert len(blocks) == 3, "the walkthrough's three tested blocks are missing"
    return [line for block in blocks for line in block.splitlines() if line.strip()]


def _as_buff(seq: Path, folder: Path) -> None:
    """The sequence's scans as a BUFF capture: ``<folder name>.<%06d>.ply``, mm, no labels."""
    sequence = load_sequence(seq)
    folder.mkdir()
    for index, frame in enumerate(sequence.frames):
        scan = sequence.read_frame(index)
        write_scan_ply(folder / f"{folder.name}.{frame.frame_id:06d}.ply", dataclasses.replace(
            scan, points=scan.points * 1000.0, labels=None))


def _as_4ddress(seq: Path, take: Path) -> None:
    """The sequence's scans as a 4D-DRESS take: pickled dicts in m, stored turned by the inverse
    of the take's rotation, with labels in 4D-DRESS's label set (upper, lower)."""
    sequence = load_sequence(seq)
    (take / "Meshes_pkl").mkdir(parents=True)
    (take / "Semantic" / "labels").mkdir(parents=True)
    with open(take / "basic_info.pkl", "wb") as handle:
        pickle.dump({"scan_frames": [f"{f.frame_id:05d}" for f in sequence.frames],
                     "rotation": TAKE_ROTATION}, handle)
    to_4ddress = {"skin": 0, "tshirt": 3, "longpants": 4}
    names = sequence.label_names
    for index, frame in enumerate(sequence.frames):
        scan = sequence.read_frame(index)
        name = f"f{frame.frame_id:05d}.pkl"
        with open(take / "Meshes_pkl" / f"mesh-{name}", "wb") as handle:
            pickle.dump({"vertices": scan.points.astype(np.float64) @ TAKE_ROTATION,
                         "colors": scan.colors}, handle)
        with np.load(ground_truth_path(ground_truth_dir(seq), frame.frame_id)) as truth:
            true = truth["labels"]            # -1: an outlier, no class
        labels = np.array([to_4ddress[names[k]] if k >= 0 else -1 for k in true])
        with open(take / "Semantic" / "labels" / f"label-{name}", "wb") as handle:
            pickle.dump({"scan_labels": labels}, handle)


@pytest.mark.parametrize("layout", ["BUFF", "4D-DRESS"])
def test_the_walkthrough_runs_on_a_buff_and_a_4ddress_layout(tmp_path, monkeypatch, layout):
    truth = tmp_path / "synthetic"
    synthesize(truth, SynthConfig(garments="tshirt_longpants", frames=2, points=6000, seed=5))
    scans, out = tmp_path / "subject_00032", tmp_path / "out"
    (_as_buff if layout == "BUFF" else _as_4ddress)(truth, scans)
    monkeypatch.setenv("SCANS", str(scans))
    monkeypatch.setenv("OUT", str(out))
    for line in _commands():
        argv = [os.path.expandvars(a) for a in shlex.split(line)]
        assert argv[0] == "clothcap", line
        assert main(argv[1:]) == 0, line
    manifest = json.loads((scans / "sequence.json").read_text())
    assert manifest["source"]["dataset"] == layout and manifest["fps"] == 30
    assert manifest["units"] == ("mm" if layout == "BUFF" else "m")
    assert (out / "check" / "frame0.png").stat().st_size > 1000
    run = json.loads((out / "run" / "run.json").read_text())
    assert [f["status"] for f in run["frames"]] == ["done", "done"]
    assert (out / "run" / "report" / "index.html").stat().st_size > 1000
    assert len(list((out / "run" / "retarget").rglob("*.ply"))) >= 2
    # the imported layout changed nothing: the outputs meet the generator's truth
    assert main(["evaluate", str(out / "run"), "--truth", str(truth)]) == 0
    metrics = json.loads((out / "run" / "metrics.json").read_text())
    assert metrics["alignment"]["summary"]["scan_to_alignment_mean_mm"]["max"] < 3
    assert metrics["alignment"]["summary"]["mpjpe_mm"]["max"] < 30
    assert metrics["segmentation"]["summary"]["accuracy"]["mean"] > 0.97
