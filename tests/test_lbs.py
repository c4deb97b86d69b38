"""The pure LBS functions against slow references and analytic answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from clothcap_torch.body import lbs

torch.manual_seed(0)


@pytest.mark.parametrize("scale", [1e-9, 1e-4, 0.5, 3.0])
def test_axis_angle_matches_scipy(scale):
    rotvec = torch.randn(64, 3, dtype=torch.float64) * scale
    ours = lbs.axis_angle_to_matrix(rotvec).numpy()
    ref = Rotation.from_rotvec(rotvec.numpy()).as_matrix()
    assert np.abs(ours - ref).max() < 1e-12


def test_axis_angle_zero_is_identity_with_finite_gradient():
    rotvec = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    R = lbs.axis_angle_to_matrix(rotvec)
    assert torch.equal(R.detach(), torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    R.sum().backward()
    assert torch.isfinite(rotvec.grad).all()


@pytest.mark.parametrize("scale", [1e-5, 1.0])
def test_axis_angle_gradcheck(scale):
    rotvec = (torch.randn(5, 3, dtype=torch.float64) * scale).requires_grad_()
    assert torch.autograd.gradcheck(lbs.axis_angle_to_matrix, (rotvec,))


def _reference_fk(rotations, joints, parents):
    """Textbook SMPL: homogeneous chain A_k = A_p [R_k | J_k - J_p], then remove the rest joint."""
    B, K = joints.shape[:2]
    out = np.zeros((B, K, 4, 4))
    for b in range(B):
        chain = []
        for k in range(K):
            local = np.eye(4)
            local[:3, :3] = rotations[b, k]
            local[:3, 3] = joints[b, k] - (joints[b, parents[k]] if parents[k] >= 0 else 0)
            chain.append(local if parents[k] < 0 else chain[parents[k]] @ local)
            rest = np.eye(4)
            rest[:3, 3] = -joints[b, k]
            out[b, k] = chain[k] @ rest
    return out


def test_forward_kinematics_matches_homogeneous_chain():
    parents = [-1, 0, 1, 2, 1, 4, 0]
    rot = lbs.axis_angle_to_matrix(torch.randn(3, 7, 3, dtype=torch.float64))
    joints = torch.randn(3, 7, 3, dtype=torch.float64)
    posed, transforms = lbs.forward_kinematics(rot, joints, parents)
    ref = _reference_fk(rot.numpy(), joints.numpy(), parents)
    assert np.abs(transforms.numpy() - ref[:, :, :3, :]).max() < 1e-12
    # a joint's posed position is its transform applied to its rest position
    moved = (transforms[..., :3] @ joints[..., None])[..., 0] + transforms[..., 3]
    assert torch.allclose(moved, posed, atol=1e-12)


def test_skin_matches_per_vertex_loop_and_unskin_inverts_it():
    V, K, B = 30, 5, 2
    weights = torch.rand(V, K, dtype=torch.float64)
    weights /= weights.sum(1, keepdim=True)
    rot = lbs.axis_angle_to_matrix(0.5 * torch.randn(B, K, 3, dtype=torch.float64))
    transforms = torch.cat([rot, torch.randn(B, K, 3, 1, dtype=torch.float64)], -1)
    rest = torch.randn(B, V, 3, dtype=torch.float64)
    posed = lbs.skin(rest, weights, transforms)
    for b in range(B):
        for v in range(V):
            ref = sum(weights[v, k] * (transforms[b, k, :, :3] @ rest[b, v]
                                       + transforms[b, k, :, 3]) for k in range(K))
            assert torch.allclose(posed[b, v], ref, atol=1e-12)
    assert torch.allclose(lbs.unskin(posed, weights, transforms), rest, atol=1e-10)


def test_sparse_skinning_equals_dense_and_gradchecks():
    """The sparse weights' skinning (the fits' fast path): the dense form's values and
    gradients, batched and with an expanded rest, and first derivatives in float64."""
    V, K, B = 40, 6, 3
    weights = torch.rand(V, K, dtype=torch.float64)
    weights[weights < 0.6] = 0.0                          # a vertex follows a few joints
    weights[:, 0] += 0.01
    weights /= weights.sum(1, keepdim=True)
    sparse = lbs.sparse_weights(weights)
    rot = lbs.axis_angle_to_matrix(0.5 * torch.randn(B, K, 3, dtype=torch.float64))
    transforms = torch.cat([rot, torch.randn(B, K, 3, 1, dtype=torch.float64)], -1)
    for rest in (torch.randn(B, V, 3, dtype=torch.float64),
                 torch.randn(1, V, 3, dtype=torch.float64).expand(B, -1, -1)):
        grads = []
        for w in (weights, sparse):
            r = rest.detach().clone().requires_grad_(True)
            t = transforms.detach().clone().requires_grad_(True)
            posed = lbs.skin(r, w, t)
            (posed * torch.linspace(-1, 1, 3 * V * B, dtype=torch.float64).view(B, V, 3)
             ).sum().backward()
            grads.append((posed.detach(), r.grad, t.grad))
        for dense, fast in zip(*grads):
            assert torch.allclose(dense, fast, atol=1e-12)
    assert torch.autograd.gradcheck(lambda r, t: lbs.skin(r, sparse, t),
                                    (torch.randn(B, V, 3, dtype=torch.float64,
                                                 requires_grad=True),
                                     transforms.clone().requires_grad_(True)))


def test_shape_and_pose_blend_are_linear_sums():
    betas = torch.randn(2, 4, dtype=torch.float64)
    dirs = torch.randn(6, 3, 4, dtype=torch.float64)
    ref = sum(betas[:, s, None, None] * dirs[None, :, :, s] for s in range(4))
    assert torch.allclose(lbs.shape_blend(betas, dirs), ref)
    rot = lbs.axis_angle_to_matrix(torch.randn(2, 3, 3, dtype=torch.float64))
    posedirs = torch.randn(6, 3, 18, dtype=torch.float64)
    feats = (rot[:, 1:] - torch.eye(3, dtype=torch.float64)).reshape(2, 18)
    assert torch.allclose(lbs.pose_blend(rot, posedirs),
                          torch.einsum("bp,vip->bvi", feats, posedirs))
