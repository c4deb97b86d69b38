"""SMPL-family files: chumpy pickles, npz, SMPL-X npz, and bad files."""

from __future__ import annotations

import copyreg
import importlib.util
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch

from clothcap_torch.body import load_body_model, read_body_model
from clothcap_torch.body.loaders import save_body_model_npz
from clothcap_torch.body.parts import PART_INDEX
from clothcap_torch.errors import BodyModelFileError
from conftest import make_smpl_arrays


class _FakeCh:
    """What a chumpy.Ch pickles as: an object whose state dict keeps the array in 'x'."""

    def __init__(self, x):
        self.x = x
        self._dirty_vars = set()

    def __reduce_ex__(self, protocol):
        return (copyreg._reconstructor, (type(self), object, None), self.__dict__)


def _fake_module(name, **members):
    module = types.ModuleType(name)
    for key, value in members.items():
        value.__module__ = name
        setattr(module, key, value)
    return module


class _OldCsc:
    """scipy.sparse.csc.csc_matrix as pickled by the scipy of the official SMPL files."""

    def __init__(self, matrix):
        self.__dict__.update({"_shape": matrix.shape, "maxprint": 50, "format": "csc",
                              "data": matrix.data, "indices": matrix.indices,
                              "indptr": matrix.indptr})

    def __reduce_ex__(self, protocol):
        return (copyreg._reconstructor, (type(self), object, None), self.__dict__)


def write_chumpy_pickle(path, arrays):
    """Write ``arrays`` the way the official SMPL pkl stores them: chumpy Ch objects for the
    big arrays and an old-layout scipy.sparse.csc matrix for J_regressor."""
    _FakeCh.__name__ = _FakeCh.__qualname__ = "Ch"
    _OldCsc.__name__ = _OldCsc.__qualname__ = "csc_matrix"
    fakes = {"chumpy": _fake_module("chumpy"), "chumpy.ch": _fake_module("chumpy.ch", Ch=_FakeCh),
             "scipy.sparse.csc": _fake_module("scipy.sparse.csc", csc_matrix=_OldCsc)}
    saved = {name: sys.modules.get(name) for name in fakes}
    sys.modules.update(fakes)
    try:
        payload = dict(arrays)
        for key in ("v_template", "shapedirs", "posedirs"):
            payload[key] = _FakeCh(arrays[key])
        payload["J"] = _FakeCh(arrays["J_regressor"] @ arrays["v_template"])
        payload["J_regressor"] = _OldCsc(scipy.sparse.csc_matrix(arrays["J_regressor"]))
        with open(path, "wb") as handle:
            pickle.dump(payload, handle, protocol=2)
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module


def _numpy_smpl(arrays, betas, pose):
    """An independent float64 SMPL forward in plain numpy (homogeneous chain)."""
    from scipy.spatial.transform import Rotation

    reg = arrays["J_regressor"]
    reg = reg.toarray() if scipy.sparse.issparse(reg) else reg
    parents = arrays["kintree_table"][0].astype(np.int64)
    v_shaped = arrays["v_template"] + arrays["shapedirs"] @ betas
    joints = reg @ v_shaped
    rots = Rotation.from_rotvec(pose.reshape(-1, 3)).as_matrix()
    feats = (rots[1:] - np.eye(3)).reshape(-1)
    v_posed = v_shaped + arrays["posedirs"] @ feats
    K = len(parents)
    chain = []
    for k in range(K):
        local = np.eye(4)
        local[:3, :3] = rots[k]
        local[:3, 3] = joints[k] - (joints[parents[k]] if k else 0)
        chain.append(local if k == 0 else chain[parents[k]] @ local)
    G = np.stack([c @ np.block([[np.eye(3), -joints[k][:, None]], [np.zeros((1, 3)), 1]])
                  for k, c in enumerate(chain)])
    T = np.einsum("vk,kij->vij", arrays["weights"], G)
    homog = np.concatenate([v_posed, np.ones((len(v_posed), 1))], 1)
    return np.einsum("vij,vj->vi", T, homog)[:, :3]


@pytest.fixture
def smpl_files(tmp_path):
    arrays = make_smpl_arrays()
    pkl = tmp_path / "basicmodel_neutral_lbs_10_207_0_v1.1.0.pkl"
    write_chumpy_pickle(pkl, arrays)
    npz = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(npz, **{**arrays, "J_regressor": arrays["J_regressor"].toarray()})
    return arrays, pkl, npz


def test_chumpy_pickle_reads_without_chumpy(smpl_files):
    arrays, pkl, npz = smpl_files
    assert importlib.util.find_spec("chumpy") is None
    data = read_body_model(pkl)
    assert data.num_vertices == 120 and data.num_joints == 24 and data.num_betas == 10
    assert data.parents[0] == -1 and data.rest_pose == "T"
    np.testing.assert_array_equal(data.v_template, arrays["v_template"])
    np.testing.assert_allclose(data.J_regressor, arrays["J_regressor"].toarray())


def test_pkl_and_npz_routes_agree_with_numpy_reference(smpl_files):
    arrays, pkl, npz = smpl_files
    rng = np.random.default_rng(3)
    betas, pose = rng.normal(size=10), 0.4 * rng.normal(size=72)
    ref = _numpy_smpl(arrays, betas, pose)
    outs = []
    for path in (pkl, npz):
        model = load_body_model(path, dtype=torch.float64)
        out = model(torch.as_tensor(betas)[None], torch.as_tensor(pose)[None]).vertices[0]
        outs.append(out.numpy())
    assert np.abs(outs[0] - outs[1]).max() == 0.0
    assert np.abs(outs[0] - ref).max() < 1e-12


def test_npz_with_pickled_sparse_regressor(tmp_path):
    arrays = make_smpl_arrays()
    path = tmp_path / "SMPL_MALE.npz"
    np.savez(path, **arrays)  # J_regressor stored as a pickled sparse object
    data = read_body_model(path)
    np.testing.assert_allclose(data.J_regressor, arrays["J_regressor"].toarray())


def test_smplx_style_npz(tmp_path):
    arrays = make_smpl_arrays(num_vertices=200, num_betas=400, num_joints=55, seed=4)
    V = 200
    # SMPL-X npz stores posedirs as (P, 3V) and the kintree with -1 for the root
    arrays["posedirs"] = arrays["posedirs"].reshape(V * 3, -1).T.copy()
    arrays["J_regressor"] = arrays["J_regressor"].toarray()
    path = tmp_path / "SMPLX_NEUTRAL.npz"
    np.savez(path, **arrays)
    data = read_body_model(path)
    assert data.num_betas == 300  # the last 100 components are expressions
    assert data.num_joints == 55 and data.joint_names[22] == "jaw"
    assert data.posedirs.shape == (V, 3, 486)
    np.testing.assert_allclose(data.posedirs[5, 2], arrays["posedirs"][:, 5 * 3 + 2])
    hand = data.weights[:, 25:40].sum(1) > 0.5
    assert (data.part_labels[hand & (data.weights[:, 25:40].max(1) > 0.9)]
            == PART_INDEX["hand_l"]).all()
    assert data.pose_prior is not None and data.pose_prior.dim == 165


def test_num_betas_truncation(smpl_files):
    _, pkl, _ = smpl_files
    model = load_body_model(pkl, num_betas=4)
    assert model.num_betas == 4
    with pytest.raises(BodyModelFileError, match="1..10"):
        read_body_model(pkl, num_betas=11)


def test_open_model_round_trips_through_its_npz_format(tmp_path):
    data = read_body_model("open")
    path = tmp_path / "copy.npz"
    save_body_model_npz(data, path)
    back = read_body_model(path)
    assert back.fingerprint() != ""  # float32 storage: compare values
    np.testing.assert_allclose(back.v_template, data.v_template, atol=1e-7)
    assert back.joint_names == data.joint_names and back.rest_pose == "A"
    assert (back.interior_mask == data.interior_mask).all()


# ----- bad input ---------------------------------------------------------------------------
def test_missing_model_file(tmp_path):
    with pytest.raises(BodyModelFileError) as err:
        load_body_model(tmp_path / "SMPL_NEUTRAL.pkl")
    assert "does not exist" in str(err.value) and "SMPL_NEUTRAL.pkl" in str(err.value)


def test_missing_keys_are_named(tmp_path):
    arrays = make_smpl_arrays()
    del arrays["weights"], arrays["kintree_table"]
    path = tmp_path / "broken.npz"
    np.savez(path, **{**arrays, "J_regressor": arrays["J_regressor"].toarray()})
    with pytest.raises(BodyModelFileError) as err:
        read_body_model(path)
    assert "'weights'" in str(err.value) and "'kintree_table'" in str(err.value)


@pytest.mark.parametrize("key, shape", [("weights", (120, 23)), ("shapedirs", (119, 3, 10)),
                                        ("posedirs", (120, 3, 200))])
def test_wrong_shapes_are_named(tmp_path, key, shape):
    arrays = make_smpl_arrays()
    arrays[key] = np.zeros(shape)
    path = tmp_path / f"bad_{key}.npz"
    np.savez(path, **{**arrays, "J_regressor": arrays["J_regressor"].toarray()})
    with pytest.raises(BodyModelFileError) as err:
        read_body_model(path)
    assert key in str(err.value) and "expected" in str(err.value)


def test_truncated_pickle_and_unknown_suffix(tmp_path, smpl_files):
    _, pkl, _ = smpl_files
    broken = tmp_path / "truncated.pkl"
    broken.write_bytes(pkl.read_bytes()[:500])
    with pytest.raises(BodyModelFileError, match="SMPL body model .* is not a readable pickle"):
        read_body_model(broken)
    other = tmp_path / "model.obj"
    other.write_text("v 0 0 0\n")
    with pytest.raises(BodyModelFileError, match="unknown file type"):
        read_body_model(other)
