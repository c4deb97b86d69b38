"""Untrusted input (issue 18): files that try to run code, manifests that reach outside their
folder. Every case must end in a typed error, and the payload must never run."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

from clothcap_torch.body import read_body_model
from clothcap_torch.cli import main
from clothcap_torch.io.pickles import UntrustedPickleError
from clothcap_torch.io.scans import Scan, read_scan_raw, write_scan_ply
from clothcap_torch.io.sequence import SequenceError, import_folder, load_sequence
from conftest import make_smpl_arrays


class _Payload:
    """Unpickling this runs ``touch MARKER`` (what a malicious dataset file would do)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _dump(path, obj):
    with open(path, "wb") as handle:
        pickle.dump(obj, handle)


def _take(tmp_path):
    """A 4D-DRESS take folder with one frame, its labels and basic_info (all plain data)."""
    take = tmp_path / "take"
    (take / "Meshes_pkl").mkdir(parents=True)
    (take / "Semantic" / "labels").mkdir(parents=True)
    rng = np.random.default_rng(0)
    points = (rng.uniform(-1, 1, size=(400, 3)) * [0.15, 0.8, 0.1] + [0, 0.9, 0]).astype(np.float32)
    _dump(take / "Meshes_pkl" / "mesh-f00011.pkl",
          {"vertices": points, "faces": np.array([[0, 1, 2]]),
           "colors": np.full((400, 3), 128, np.uint8)})
    _dump(take / "Semantic" / "labels" / "label-f00011.pkl", {"scan_labels": np.zeros(400)})
    _dump(take / "basic_info.pkl", {"rotation": np.eye(3)})
    return take


def test_smpl_pkl_payload_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "ran"
    arrays = make_smpl_arrays()
    path = tmp_path / "SMPL_NEUTRAL.pkl"
    _dump(path, {**arrays, "v_template": _Payload(marker)})
    with pytest.raises(UntrustedPickleError, match="posix.system|os.system"):
        read_body_model(path)
    assert not marker.exists()


def test_smpl_npz_object_array_payload_is_refused(tmp_path):
    marker = tmp_path / "ran"
    arrays = make_smpl_arrays()
    path = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(path, **{**arrays, "J_regressor": arrays["J_regressor"].toarray(),
                      "v_template": np.array([_Payload(marker)], dtype=object)})
    with pytest.raises(UntrustedPickleError, match="system"):
        read_body_model(path)
    assert not marker.exists()


def test_npz_object_arrays_of_plain_data_still_load(tmp_path):
    """Object arrays of plain data (a pickled sparse regressor, as some SMPL npz hold) load."""
    import scipy.sparse

    arrays = make_smpl_arrays()
    path = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(path, **{**arrays, "J_regressor": np.array(arrays["J_regressor"], dtype=object)})
    data = read_body_model(path)
    assert np.allclose(data.J_regressor, scipy.sparse.csr_matrix(arrays["J_regressor"])
                       .toarray())


def test_4ddress_basic_info_payload_on_import(tmp_path, capsys):
    marker = tmp_path / "ran"
    take = _take(tmp_path)
    _dump(take / "basic_info.pkl", {"rotation": _Payload(marker)})
    assert main(["import", str(take)]) == 2
    assert "not plain data" in capsys.readouterr().err
    assert not marker.exists() and not (take / "sequence.json").exists()


@pytest.mark.parametrize("which", ["mesh", "labels", "atlas"])
def test_4ddress_frame_payloads_on_validate_and_read(tmp_path, capsys, which):
    marker = tmp_path / "ran"
    take = _take(tmp_path)
    import_folder(take)
    mesh = take / "Meshes_pkl" / "mesh-f00011.pkl"
    if which == "mesh":
        _dump(mesh, {"vertices": _Payload(marker), "faces": np.array([[0, 1, 2]])})
    elif which == "labels":
        _dump(take / "Semantic" / "labels" / "label-f00011.pkl",
              {"scan_labels": _Payload(marker)})
    else:   # no colours: the atlas beside the mesh is sampled
        points = np.zeros((3, 3), np.float32)
        _dump(mesh, {"vertices": points, "faces": np.array([[0, 1, 2]]),
                     "uvs": np.zeros((3, 2))})
        _dump(take / "Meshes_pkl" / "atlas-f00011.pkl", _Payload(marker))
    with pytest.raises(UntrustedPickleError):
        load_sequence(take).read_frame(0, check=False)
    assert main(["validate", str(take)]) == 1
    assert "not plain data" in capsys.readouterr().out
    assert not marker.exists()


def test_scan_pickle_payload_direct_read(tmp_path):
    marker = tmp_path / "ran"
    path = tmp_path / "mesh-f00001.pkl"
    _dump(path, [_Payload(marker)])
    with pytest.raises(UntrustedPickleError, match="system"):
        read_scan_raw(path)
    assert not marker.exists()


def test_manifest_root_must_stay_inside_its_folder(tmp_path, monkeypatch):
    data = tmp_path / "dataset"
    data.mkdir()
    rng = np.random.default_rng(0)
    points = (rng.uniform(-1, 1, size=(500, 3)) * [0.15, 0.8, 0.1] + [0, 0.9, 0]).astype(np.float32)
    write_scan_ply(data / "frame_000001.ply", Scan(points=points))
    manifest = import_folder(data, units="m", write=False)
    outside = tmp_path / "manifests"
    outside.mkdir()
    for root in ("/etc", str(data), "../dataset"):
        (outside / "sequence.json").write_text(json.dumps({**manifest, "root": root}))
        monkeypatch.delenv("CLOTHCAP_DATA_ROOTS", raising=False)
        with pytest.raises(SequenceError, match="outside the manifest's folder"):
            load_sequence(outside)
    # trusted explicitly: the dataset folder is listed
    monkeypatch.setenv("CLOTHCAP_DATA_ROOTS", str(data))
    seq = load_sequence(outside)
    assert seq.read_frame(0).num_points == 500
    (outside / "sequence.json").write_text(json.dumps({**manifest, "root": "/etc"}))
    with pytest.raises(SequenceError, match="outside"):
        load_sequence(outside)
    # a root inside the manifest's own folder needs no permission
    (outside / "sub").mkdir()
    (outside / "sequence.json").write_text(json.dumps({**manifest, "root": "sub"}))
    monkeypatch.delenv("CLOTHCAP_DATA_ROOTS")
    assert load_sequence(outside).root == outside / "sub"
