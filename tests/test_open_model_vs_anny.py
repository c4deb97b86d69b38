"""The shipped open body model against anny itself (needs the [build-body] extra).

CI installs the extra and sets CLOTHCAP_REQUIRE_ANNY=1, so there this test cannot be skipped.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from clothcap_torch.body import lbs, read_body_model
from clothcap_torch.body.model import BodyModel

if os.environ.get("CLOTHCAP_REQUIRE_ANNY") != "1":
    pytest.importorskip("anny", reason="needs pip install .[build-body]")

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "build_open_body_model.py"
N_POSES = 16


def _export_module():
    spec = importlib.util.spec_from_file_location("build_open_body_model", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def anny_setup():
    torch.set_flush_denormal(True)
    build = _export_module()
    anny_model = build.build_anny()
    phenotypes = build.sample_phenotypes(anny_model, N_POSES, generator_seed=12345)
    verts, heads, rest_poses = build.rest_shapes(anny_model, phenotypes)
    joints = build.smpl_joints(heads, list(anny_model.bone_labels))
    group = build.bone_to_joint(list(anny_model.bone_labels),
                                [int(p) for p in anny_model.bone_parents])
    gen = torch.Generator().manual_seed(7)
    pose = 0.35 * torch.randn(N_POSES, 24, 3, generator=gen, dtype=torch.float64)
    pose[:, 0] = torch.randn(N_POSES, 3, generator=gen, dtype=torch.float64)  # any facing
    return build, anny_model, phenotypes, verts, joints, rest_poses, group, pose


def _anny_posed(build, anny_model, phenotypes, rest_poses, group, pose, root_heads):
    """anny's own posed vertices (library axes) for our SMPL-convention pose, through anny's
    'world-orient' parameterisation: every bone's world orientation is its joint's global
    rotation G applied to its rest orientation, and anny's own kinematic chain places the bones."""
    C = torch.as_tensor(build.AXES)
    rot = lbs.axis_angle_to_matrix(pose)
    parents = [int(p) for p in read_body_model("open").parents]
    G = lbs.forward_kinematics(rot, torch.zeros(len(pose), 24, 3, dtype=torch.float64),
                               parents)[1][..., :3]
    G_anny = C.T @ G @ C  # rotations in anny's axes
    R = torch.as_tensor(rest_poses[..., :3, :3])
    deltas = torch.zeros(len(pose), R.shape[1], 4, 4, dtype=torch.float64)
    deltas[..., :3, :3] = G_anny[:, group] @ R
    deltas[..., 3, 3] = 1.0
    deltas[:, 0, :3, 3] = torch.as_tensor(root_heads) @ C  # library -> anny axes
    with torch.no_grad():
        out = anny_model(deltas, phenotypes, pose_parameterization="world-orient")
    return out["vertices"].numpy() @ build.AXES.T


def test_lbs_reproduces_anny_exactly(anny_setup):
    """Our LBS on anny's exact rest shapes and joints: the rig merge is exact."""
    build, anny_model, phenotypes, verts, joints, rest_poses, group, pose = anny_setup
    data = read_body_model("open")
    expected = _anny_posed(build, anny_model, phenotypes, rest_poses, group, pose, joints[:, 0])
    rot = lbs.axis_angle_to_matrix(pose)
    _, transforms = lbs.forward_kinematics(rot, torch.as_tensor(joints), data.parents.tolist())
    ours = lbs.skin(torch.as_tensor(verts), torch.as_tensor(data.weights), transforms).numpy()
    err_mm = np.linalg.norm(ours - expected, axis=-1).max() * 1e3
    moved = np.linalg.norm(expected - verts, axis=-1).mean()
    assert moved > 0.1, "the poses must move the body for the comparison to mean anything"
    print(f"exact LBS vs anny: max {err_mm:.2e} mm")
    assert err_mm < 1e-3, f"max {err_mm:.2e} mm"


def test_open_model_matches_anny_posed_output(anny_setup):
    """The shipped model (PCA betas fitted to each held-out anny shape), posed by our LBS,
    against anny's posed output: < 0.5 mm max over 16 shapes and poses."""
    build, anny_model, phenotypes, verts, joints, rest_poses, group, pose = anny_setup
    model = BodyModel(read_body_model("open"), dtype=torch.float64)
    d = model.data
    V = d.num_vertices
    mean = np.concatenate([d.v_template.reshape(-1), d.J_template.reshape(-1)])
    dirs = np.concatenate([d.shapedirs.reshape(3 * V, -1), d.J_shapedirs.reshape(72, -1)])
    feats = np.concatenate([verts.reshape(N_POSES, -1), joints.reshape(N_POSES, -1)], 1)
    betas = np.linalg.lstsq(dirs, (feats - mean).T, rcond=None)[0].T
    out = model(torch.as_tensor(betas), pose.reshape(N_POSES, 72))
    root = out.rest_joints[:, 0].numpy()
    expected = _anny_posed(build, anny_model, phenotypes, rest_poses, group, pose, root)
    err = np.linalg.norm(out.vertices.numpy() - expected, axis=-1) * 1e3
    print(f"open model vs anny: max {err.max():.4f} mm, mean {err.mean():.5f} mm")
    assert err.max() < 0.5, f"max {err.max():.3f} mm, mean {err.mean():.4f} mm"


def test_export_is_deterministic(tmp_path):
    build = _export_module()
    paths = [tmp_path / f"run{i}.npz" for i in range(2)]
    for path in paths:
        assert build.main(["--out", str(path), "--samples", "120", "--heldout", "10",
                           "--components", "20", "--regressor-samples", "40"]) == 0
    with np.load(paths[0]) as a, np.load(paths[1]) as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert np.array_equal(a[key], b[key]), key
