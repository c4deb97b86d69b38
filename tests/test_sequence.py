"""Sequence folders: import (generic, BUFF, 4D-DRESS), validation, the prefetching loader."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest
import torch

from clothcap_torch.cli import main
from clothcap_torch.io.dataset import ScanSequence, frame_loader
from clothcap_torch.io.scans import Scan, write_scan_ply
from clothcap_torch.io.sequence import (SequenceError, import_folder, load_sequence,
                                        validate_sequence)


def _person(n=500, seed=0, scale=1.0):
    """A 1.7 m tall blob of points standing on y = 0 (in metres * scale)."""
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(n, 3)) * [0.15, 0.4, 0.1]
    pts[:, 1] = np.linspace(0, 1.7, n)
    return Scan(points=(pts * scale).astype(np.float32),
                colors=rng.integers(0, 256, size=(n, 3)).astype(np.uint8))


@pytest.fixture
def generic_folder(tmp_path):
    folder = tmp_path / "capture"
    (folder / "scans").mkdir(parents=True)
    for frame in (3, 4, 7):  # gaps allowed
        write_scan_ply(folder / "scans" / f"{frame:06d}.ply", _person(seed=frame, scale=1000))
    return folder


def test_import_generic_folder_guesses_mm_and_keeps_gaps(generic_folder):
    manifest = import_folder(generic_folder)
    assert manifest["units"] == "mm" and [f["frame_id"] for f in manifest["frames"]] == [3, 4, 7]
    seq = load_sequence(generic_folder)
    assert seq.frames[2].time == pytest.approx(7 / 60)
    scan = seq.read_frame(1)
    assert scan.points[:, 1].max() == pytest.approx(1.7, abs=1e-4)  # metres now
    assert validate_sequence(generic_folder) == []


def test_import_buff_layout(tmp_path):
    folder = tmp_path / "shortlong_hips"
    folder.mkdir()
    for frame in (1, 2):
        write_scan_ply(folder / f"shortlong_hips.{frame:06d}.ply", _person(scale=1000))
    manifest = import_folder(folder)
    assert manifest["source"]["dataset"] == "BUFF" and manifest["units"] == "mm"
    assert manifest["frames"][0]["scan"]["path"] == "shortlong_hips.000001.ply"


def test_import_4ddress_take_with_labels_and_rotation(tmp_path):
    take = tmp_path / "00122" / "Inner" / "Take2"
    (take / "Meshes_pkl").mkdir(parents=True)
    (take / "Semantic" / "labels").mkdir(parents=True)
    scan = _person(n=300)
    rot = np.array([[0.0, 0, 1], [0, 1, 0], [-1, 0, 0]])
    with open(take / "basic_info.pkl", "wb") as handle:
        pickle.dump({"scan_frames": ["00011"], "rotation": rot}, handle)
    with open(take / "Meshes_pkl" / "mesh-f00011.pkl", "wb") as handle:
        pickle.dump({"vertices": scan.points, "faces": np.array([[0, 1, 2]]),
                     "colors": scan.colors}, handle)
    labels = np.arange(300) % 5
    with open(take / "Semantic" / "labels" / "label-f00011.pkl", "wb") as handle:
        pickle.dump({"scan_labels": labels}, handle)
    manifest = import_folder(take)
    assert manifest["source"]["dataset"] == "4D-DRESS" and manifest["units"] == "m"
    seq = load_sequence(take)
    frame = seq.read_frame(0)
    assert seq.frames[0].frame_id == 11 and np.array_equal(frame.labels, labels)
    assert np.allclose(frame.points, scan.points @ rot.T, atol=1e-6)
    assert seq.label_names[3] == "upper"


def _problems_after(folder, damage):
    import_folder(folder)
    damage(folder)
    return validate_sequence(folder)


def test_validate_reports_each_problem_with_a_fix(generic_folder):
    import_folder(generic_folder)
    scans = generic_folder / "scans"
    (scans / "000004.ply").unlink()                                       # missing frame
    write_scan_ply(scans / "000007.ply", Scan(points=np.full((5, 3), np.nan, np.float32)))
    write_scan_ply(scans / "000003.ply", Scan(points=np.zeros((0, 3), np.float32)))
    problems = validate_sequence(generic_folder)
    text = "\n".join(map(str, problems))
    assert len(problems) == 3, text
    assert "does not exist" in text and "NaN" in text and "empty" in text and "fix:" in text
    # the loader refuses the same frames with the same typed errors
    from clothcap_torch.io.scans import ScanError

    seq = load_sequence(generic_folder)
    for index, message in ((0, "empty"), (1, "does not exist"), (2, "NaN")):
        with pytest.raises(ScanError, match=message):
            seq.read_frame(index)


def test_validate_truncated_and_wrong_units(generic_folder):
    import_folder(generic_folder)
    data = (generic_folder / "scans" / "000003.ply").read_bytes()
    (generic_folder / "scans" / "000003.ply").write_bytes(data[:200])
    manifest = json.loads((generic_folder / "sequence.json").read_text())
    manifest["units"] = "m"                                              # mm data declared m
    (generic_folder / "sequence.json").write_text(json.dumps(manifest))
    problems = validate_sequence(generic_folder)
    text = "\n".join(map(str, problems))
    assert "could not be read" in text and "declare units 'mm'" in text


def test_validate_schema_invalid_manifest_and_cli_exit_codes(generic_folder, capsys):
    import_folder(generic_folder)
    assert main(["validate", str(generic_folder)]) == 0
    manifest = json.loads((generic_folder / "sequence.json").read_text())
    manifest["units"] = "inches"
    del manifest["fps"]
    (generic_folder / "sequence.json").write_text(json.dumps(manifest))
    problems = validate_sequence(generic_folder)
    assert len(problems) == 1 and "fps" in str(problems[0]) and "inches" in str(problems[0])
    from clothcap_torch.io.schema import SchemaError

    with pytest.raises(SchemaError, match="inches"):
        load_sequence(generic_folder)
    assert main(["validate", str(generic_folder)]) == 1
    assert "problem" in capsys.readouterr().err


def test_missing_manifest_and_empty_folder(tmp_path):
    with pytest.raises(SequenceError, match="clothcap import"):
        load_sequence(tmp_path)
    with pytest.raises(SequenceError, match="no scan files"):
        import_folder(tmp_path)


@pytest.mark.parametrize("workers", [0, 2])
def test_loader_yields_frames_in_order(generic_folder, workers):
    import_folder(generic_folder)
    dataset = ScanSequence(generic_folder)
    items = list(frame_loader(dataset, workers=workers))
    assert [item["frame_id"] for item in items] == [3, 4, 7]
    direct = dataset.sequence.read_frame(2)
    assert torch.equal(items[2]["points"], torch.from_numpy(direct.points))
    assert items[0]["colors"].dtype == torch.uint8
    assert [i["frame_id"] for i in frame_loader(dataset, workers=workers, start=1)] == [4, 7]
