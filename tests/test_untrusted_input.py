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


# ----- a frame's fit is judged on the body model and on coverage, NaN failing -------------
@pytest.fixture(scope="module")
def rest_fit():
    """The open model in its rest pose as a "fit", and scan points on its surface."""
    import torch
    import trimesh

    from clothcap_torch.body import load_body_model
    from clothcap_torch.config import AlignConfig
    from clothcap_torch.stages.align.single_mesh import FitState, SingleMeshAligner

    model = load_body_model("open")
    aligner = SingleMeshAligner(model, AlignConfig())
    P = model.num_joints * 3
    state = FitState.from_betas(torch.zeros(1, model.num_betas), torch.zeros(1, P),
                                torch.zeros(1, 3))
    with torch.no_grad():
        state.free = model(state.betas, state.pose, state.transl).vertices.clone()
    aligner.template = state.free.clone()
    aligner.betas = state.betas
    mesh = trimesh.Trimesh(state.free[0].numpy(), model.data.faces, process=False)
    points, _ = trimesh.sample.sample_surface(mesh, 20000, seed=0)
    return aligner, state, torch.as_tensor(points, dtype=torch.float32)


def test_fit_checks_pass_a_good_fit(rest_fit):
    from clothcap_torch.config import AlignConfig
    from clothcap_torch.stages.align.checks import fit_summary, implausible_fit

    aligner, state, points = rest_fit
    stats = fit_summary(aligner, state, points)
    assert stats["coverage"] > 0.95 and stats["scan_to_body_mean_mm"] < 1.0
    assert implausible_fit(stats, state, AlignConfig()) == []


def test_fit_checks_fail_a_few_points_nan_and_a_far_body(rest_fit):
    import copy

    import torch

    from clothcap_torch.config import AlignConfig
    from clothcap_torch.stages.align.checks import fit_summary, implausible_fit

    aligner, state, points = rest_fit
    config = AlignConfig()
    # ten points, fitted exactly by the mesh: the coverage gives it away
    head = points[points[:, 1].argsort(descending=True)[:10]]
    stats = fit_summary(aligner, state, head)
    reasons = implausible_fit(stats, state, config)
    assert stats["scan_to_mesh_mean_mm"] < 1.0 and any("% of the mesh" in r for r in reasons)
    # the free-form mesh on the scan, the body model 20 cm away from it
    shifted = copy.copy(state)
    shifted.transl = state.transl + torch.tensor([[0.2, 0.0, 0.0]])
    reasons = implausible_fit(fit_summary(aligner, shifted, points), shifted, config)
    assert any("body-model" in r for r in reasons)
    # NaN anywhere fails, whatever the thresholds
    broken = copy.copy(state)
    broken.free = state.free.clone()
    broken.free[0, 0, 0] = float("nan")
    stats = fit_summary(aligner, broken, points)
    assert any("non-finite vertices" in r for r in implausible_fit(stats, broken, config))
    nan_stats = {**fit_summary(aligner, state, points), "scan_to_mesh_mean_mm": float("nan")}
    assert implausible_fit(nan_stats, state, config)


# ----- degenerate frames and failed template frames in a run ------------------------------
def test_a_frame_of_ten_points_fails_instead_of_fitting_them(aligned, tmp_path):
    import shutil

    from clothcap_torch.io.scans import read_scan_raw

    seq, out, model, _ = aligned
    seq_copy, out_copy = tmp_path / "seq", tmp_path / "out"
    shutil.copytree(seq, seq_copy)
    shutil.copytree(out, out_copy)
    frames = json.loads((seq_copy / "sequence.json").read_text())["frames"]
    last = frames[-1]
    scan_path = seq_copy / last["scan"]["path"]
    scan = read_scan_raw(scan_path)
    write_scan_ply(scan_path, Scan(points=scan.points[:10], colors=scan.colors[:10]))
    run_path = out_copy / "alignment" / "run.json"
    doc = json.loads(run_path.read_text())
    doc["frames"][-1] = {"frame_id": last["frame_id"], "status": "pending"}
    run_path.write_text(json.dumps(doc))
    (out_copy / "alignment" / "frames" / f"frame_{last['frame_id']:06d}.npz").unlink()
    assert main(["align", str(seq_copy), "--out", str(out_copy)]) == 3
    entry = json.loads(run_path.read_text())["frames"][-1]
    assert entry["status"] == "failed" and "too few scan points" in entry["error"]
    assert "got 10" in entry["error"]


def test_a_failed_template_frame_stops_multi_cloth_with_a_typed_error(segmented, tmp_path,
                                                                      capsys):
    import shutil

    _, out, _ = segmented
    copy = tmp_path / "out"
    shutil.copytree(out, copy, ignore=shutil.ignore_patterns("garments"))
    assert main(["track-garments", str(copy), "--set",
                 "multi_cloth.max_mean_residual=0.0001"]) == 2
    err = capsys.readouterr().err
    assert "template frame" in err and "Traceback" not in err
    doc = json.loads((copy / "garments" / "run.json").read_text())
    assert doc["frames"][0]["status"] == "failed"
    assert all(f["status"] == "pending" for f in doc["frames"][1:])
    assert not (copy / "garments" / "template.npz").exists()


# ----- smaller ones ----------------------------------------------------------------------
def test_sbatch_values_cannot_inject_lines_and_paths_are_quoted(tmp_path):
    from pathlib import Path

    from clothcap_torch.batch import PlanError, sbatch_script

    plan = Path(tmp_path / "with space" / "plan.json")
    text = sbatch_script(plan, 2, "cpu,long", "1-04:00:00", 2, "8G", None, [])
    assert f'#SBATCH --output="{plan.parent}/logs/%A_%a.out"' in text
    assert "#SBATCH --partition=cpu,long" in text
    for partition, time_limit, mem in (("cpu\n#SBATCH --uid=0", "04:00:00", None),
                                       ("cpu", "04:00:00\nrm -rf ~", None),
                                       ("cpu", "04:00:00", "8G; touch x")):
        with pytest.raises(PlanError, match="expected a value matching"):
            sbatch_script(plan, 2, partition, time_limit, 2, mem, None, [])
    with pytest.raises(PlanError, match="line breaks"):
        sbatch_script(Path(tmp_path / 'a"b' / "plan.json"), 2, None, "04:00:00", 2, None,
                      None, [])


def test_evaluate_names_the_incomplete_stage(aligned, tmp_path, capsys):
    import shutil

    seq, out, _, _ = aligned
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    (copy / "alignment" / "frames" / "frame_000001.npz").unlink()
    assert main(["evaluate", str(copy), "--truth", str(seq)]) == 2
    err = capsys.readouterr().err
    assert "stage align of" in err and "incomplete" in err and "clothcap align" in err
    shutil.copytree(out, tmp_path / "out2")
    segment = tmp_path / "out2" / "segmentation" / "run.json"
    doc = json.loads((tmp_path / "out2" / "alignment" / "run.json").read_text())
    doc["frames"] = [{"frame_id": f["frame_id"], "status": "pending"} for f in doc["frames"]]
    segment.parent.mkdir(exist_ok=True)
    segment.write_text(json.dumps(doc))
    assert main(["evaluate", str(tmp_path / "out2"), "--truth", str(seq)]) == 2
    assert "stage segment of" in capsys.readouterr().err


def test_missing_obj_texture_and_a_folder_as_a_scan_are_named(tmp_path):
    from clothcap_torch.io.scans import ScanError

    scans = tmp_path / "objnotex" / "scans"
    scans.mkdir(parents=True)
    (scans / "m.mtl").write_text("newmtl mat0\nmap_Kd tex.png\n")
    (scans / "m.obj").write_text("mtllib m.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\n"
                                 "vt 0 1\nf 1/1 2/2 3/3\n")
    with pytest.raises(ScanError) as err:
        read_scan_raw(scans / "m.obj")
    assert f"texture {scans / 'tex.png'} does not exist" in str(err.value)
    assert "objnotex/scans/objnotex" not in str(err.value)
    (scans / "frame_000002.ply").mkdir()
    with pytest.raises(ScanError, match="is a folder, not a file"):
        read_scan_raw(scans / "frame_000002.ply")


def test_validate_takes_config_and_set(tmp_path, capsys):
    take = _take(tmp_path)
    import_folder(take)
    assert main(["validate", str(take), "--set", "align.max_points=5000"]) == 0
    assert main(["validate", str(take), "--set", "align.w_pose_prior=-1"]) == 2
    assert "align.w_pose_prior" in capsys.readouterr().err


_JACKET = """  - name: jacket
    type: tshirt
    prior:
      likely: [torso, upper_arm_l, upper_arm_r, forearm_l, forearm_r]
      agnostic: [neck, hips]
    rings:
      neck: [neck, head, torso]
      waist: [hips, thigh_l, thigh_r]
      sleeve_l: [forearm_l, hand_l]
      sleeve_r: [forearm_r, hand_r]
"""


def test_a_garment_the_scan_lacks_is_named_and_force_keeps_the_earlier_run(segmented,
                                                                           tmp_path, capsys):
    import importlib.resources
    import shutil

    _, out, _ = segmented
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    packaged = importlib.resources.files("clothcap_torch.configs") / "garments"
    text = (packaged / "tshirt_longpants.yaml").read_text()
    config = tmp_path / "with_jacket.yaml"
    config.write_text(text.replace("name: tshirt_longpants", "name: with_jacket") + _JACKET)
    kept = {p: p.read_bytes() for p in (copy / "segmentation").rglob("*") if p.is_file()}
    assert main(["segment", str(copy), "--garments", str(config), "--force"]) == 2
    err = capsys.readouterr().err
    assert "jacket" in err.split("got", 1)[1] and "may not be worn" in err
    assert {p: p.read_bytes() for p in (copy / "segmentation").rglob("*") if p.is_file()} \
        == kept
