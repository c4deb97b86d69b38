"""BodyModel: gradients, unposing (Eq. 8), parts, priors and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from clothcap_torch.body import BodyModel, BodyModelData, BodyParams
from clothcap_torch.body.parts import PART_INDEX, PART_NAMES
from clothcap_torch.errors import BodyModelFileError, ParameterShapeError


def _sub_model(model: BodyModel, step: int = 97, num_betas: int = 6) -> BodyModel:
    """The open model restricted to every step-th vertex (a small model for gradcheck)."""
    d = model.data
    keep = np.arange(0, d.num_vertices, step)
    data = BodyModelData(
        name="open_subset", v_template=d.v_template[keep], faces=np.array([[0, 1, 2]]),
        shapedirs=d.shapedirs[keep, :, :num_betas], posedirs=None, J_template=d.J_template,
        J_shapedirs=d.J_shapedirs[..., :num_betas], weights=d.weights[keep], parents=d.parents,
        joint_names=d.joint_names, part_labels=d.part_labels[keep])
    return BodyModel(data, dtype=torch.float64)


def test_gradcheck_vertices_wrt_betas_pose_transl(open_model64):
    model = _sub_model(open_model64)
    gen = torch.Generator().manual_seed(1)
    betas = torch.randn(2, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    pose = (0.4 * torch.randn(2, 72, generator=gen, dtype=torch.float64)).requires_grad_()
    transl = torch.randn(2, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda b, p, t: model(b, p, t).vertices,
                                    (betas, pose, transl))


def test_gradcheck_with_pose_blendshapes_and_zero_pose():
    from conftest import make_smpl_arrays
    from clothcap_torch.body.loaders import smpl_arrays_to_data

    model = BodyModel(smpl_arrays_to_data(make_smpl_arrays(num_vertices=20, num_betas=3),
                                          "tiny", "test"), dtype=torch.float64)
    betas = torch.randn(1, 3, dtype=torch.float64, requires_grad=True)
    pose = torch.zeros(1, 72, dtype=torch.float64, requires_grad=True)  # Rodrigues at 0
    assert torch.autograd.gradcheck(lambda b, p: model(b, p).vertices, (betas, pose))


def test_unpose_recovers_known_rest_vertices(open_model):
    """Eq. (8): pose a free-form mesh (body + 2 cm noise) and unpose it again, in float32."""
    gen = torch.Generator().manual_seed(2)
    B = 4
    betas = torch.randn(B, open_model.num_betas, generator=gen)
    pose = 0.5 * torch.randn(B, 72, generator=gen)
    transl = torch.randn(B, 3, generator=gen)
    rest = open_model.v_template + 0.02 * torch.randn(B, open_model.num_vertices, 3,
                                                      generator=gen)
    posed = open_model.pose_vertices(rest, betas, pose, transl)
    recovered = open_model.unpose(posed, betas, pose, transl)
    assert (recovered - rest).norm(dim=-1).max().item() < 1e-4


def test_unpose_removes_pose_blendshapes():
    from conftest import make_smpl_arrays
    from clothcap_torch.body.loaders import smpl_arrays_to_data

    model = BodyModel(smpl_arrays_to_data(make_smpl_arrays(), "tiny", "test"),
                      dtype=torch.float64)
    pose = 0.4 * torch.randn(3, 72, dtype=torch.float64)
    betas = torch.randn(3, 10, dtype=torch.float64)
    out = model(betas, pose)
    assert (model.unpose(out.vertices, betas, pose) - out.v_shaped).abs().max() < 1e-9


def test_zero_pose_is_rest_shape_and_transl_moves_everything(open_model64):
    betas = torch.randn(2, 64, dtype=torch.float64)
    transl = torch.tensor([[0.1, -0.2, 0.3]], dtype=torch.float64)
    out = open_model64(betas, None, transl)
    assert torch.allclose(out.vertices, out.v_shaped + transl[:, None], atol=1e-12)
    assert torch.allclose(out.joints, out.rest_joints + transl[:, None], atol=1e-12)


def test_parts_are_anatomical(open_model):
    labels = open_model.data.part_labels
    v = open_model.data.v_template
    assert set(np.unique(labels)) == set(range(len(PART_NAMES)))
    centre = {name: v[labels == i].mean(0) for name, i in PART_INDEX.items()}
    assert centre["head"][1] > centre["neck"][1] > centre["torso"][1] > centre["hips"][1]
    assert centre["hips"][1] > centre["thigh_l"][1] > centre["calf_l"][1] > centre["foot_l"][1]
    for part in ("upper_arm", "forearm", "hand", "thigh", "calf", "foot"):
        assert centre[f"{part}_l"][0] > 0.03 and centre[f"{part}_r"][0] < -0.03
        assert abs(centre[f"{part}_l"][0] + centre[f"{part}_r"][0]) < 1e-3


def test_open_model_facts(open_model):
    d = open_model.data
    assert d.num_vertices == 13348 and d.num_joints == 24 and d.num_betas >= 20
    assert d.rest_pose == "A"
    assert 900 <= int(d.interior_mask.sum()) <= 1000
    assert 1.55 < float(open_model.stature()) < 1.85
    # +Y up, facing +Z: the head is on top and the toes point forward of the heels
    v = d.v_template
    assert v[:, 1].argmax() in np.flatnonzero(d.part_labels == PART_INDEX["head"])
    foot = v[d.part_labels == PART_INDEX["foot_l"]]
    assert foot[:, 2].max() - d.J_template[7, 2] > 0.1  # toes ahead of the ankle
    # the shipped regressor is convex and its joints are within 5 cm of the exact ones
    assert (d.J_regressor >= 0).all() and np.allclose(d.J_regressor.sum(1), 1.0, atol=1e-5)
    assert np.linalg.norm(d.J_regressor @ v - d.J_template, axis=1).max() < 0.05


def _arm_angle_deg(model: BodyModel, pose: torch.Tensor, side: str) -> float:
    names = model.joint_names
    joints = model(None, pose[None]).joints[0]
    d = joints[names.index(f"{side}_elbow")] - joints[names.index(f"{side}_shoulder")]
    return math.degrees(math.atan2(-float(d[1]), abs(float(d[0]))))


@pytest.mark.parametrize("which", ["open", "smpl_layout"])
def test_a_pose_prior_mean_puts_arms_at_45_degrees(which, open_model64):
    from conftest import make_smpl_arrays
    from clothcap_torch.body.loaders import smpl_arrays_to_data

    if which == "open":
        model = open_model64
    else:  # a T-pose SMPL-layout model: arms horizontal at rest
        arrays = make_smpl_arrays()
        data = smpl_arrays_to_data(arrays, "tiny", "test")
        model = BodyModel(data, dtype=torch.float64)
    prior = model.pose_prior()
    mean = torch.as_tensor(prior.mean)
    for side in ("left", "right"):
        assert abs(_arm_angle_deg(model, mean, side) - 45.0) < 0.5
    assert float(prior.mahalanobis_sq(mean[None])) == pytest.approx(0.0, abs=1e-12)
    # one standard deviation of the left elbow costs exactly 1
    shifted = mean.clone()
    shifted[3 * model.joint_names.index("left_elbow")] += 0.25
    assert float(prior.mahalanobis_sq(shifted[None])) == pytest.approx(1.0, rel=1e-9)


def test_shape_prior_is_standard_normal(open_model):
    prior = open_model.shape_prior()
    x = torch.zeros(2, open_model.num_betas, dtype=torch.float64)
    x[1, 3] = 2.0
    assert prior.mahalanobis_sq(x).tolist() == pytest.approx([0.0, 4.0])


def test_unit_beta_is_about_one_standard_deviation(open_model):
    """PCA components scaled to unit variance: beta_0 = 1 moves the body by cm, not m or um."""
    betas = torch.zeros(1, open_model.num_betas)
    betas[0, 0] = 1.0
    shift = (open_model.shape(betas)[0] - open_model.v_template).norm(dim=-1).max()
    assert 0.01 < float(shift) < 0.2


@pytest.mark.parametrize("kwargs, message", [
    ({"betas": torch.zeros(1, 65)}, "S <= 64"),
    ({"betas": torch.zeros(64)}, "(B, S)"),
    ({"pose": torch.zeros(1, 70)}, "(B, 72) or (B, 24, 3)"),
    ({"transl": torch.zeros(1, 2)}, "(B, 3)"),
    ({"pose": torch.zeros(2, 72), "transl": torch.zeros(3, 3)}, "1 or 3"),
    ({"pose": torch.zeros(1, 72, dtype=torch.float64)}, "torch.float32"),
    ({"pose": np.zeros((1, 72))}, "torch tensor"),
])
def test_bad_parameters_get_typed_errors(open_model, kwargs, message):
    with pytest.raises(ParameterShapeError) as err:
        open_model(**kwargs)
    assert message in str(err.value)


def test_free_form_mesh_of_wrong_topology_is_refused(open_model):
    with pytest.raises(ParameterShapeError, match="13348"):
        open_model.unpose(torch.zeros(1, 100, 3))


def test_inconsistent_model_arrays_are_refused(open_model):
    d = open_model.data
    bad = {**d.__dict__, "weights": d.weights[:, :23]}
    with pytest.raises(BodyModelFileError, match="weights"):
        BodyModelData(**bad)
    bad = {**d.__dict__, "parents": np.array([0] + list(d.parents[1:]))}
    with pytest.raises(BodyModelFileError, match="parents"):
        BodyModelData(**bad)


def test_body_params_round_trip(tmp_path, open_model):
    params = BodyParams.zeros(2, open_model.num_betas, open_model.num_joints)
    params.pose[1, 5] = 0.3
    params.save(tmp_path / "p.npz")
    back = BodyParams.load(tmp_path / "p.npz")
    assert torch.equal(back.pose, params.pose) and back.betas.shape == (2, 64)
    with pytest.raises(ParameterShapeError):
        BodyParams(torch.zeros(2, 3), torch.zeros(2, 72), torch.zeros(1, 3))


def test_model_follows_device_and_dtype(open_model64):
    out = open_model64(torch.zeros(1, 10, dtype=torch.float64))
    assert out.vertices.dtype == torch.float64 and out.vertices.device.type == "cpu"
