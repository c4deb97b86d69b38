"""Linear blend skinning as pure torch functions (the SMPL body model, Loper et al. 2015).

The model: shaped rest vertices ``T(beta) = T_bar + B_S(beta)``, optional pose correctives
``B_P(theta)``, joints ``J(beta)`` and the skinned vertices

    v_i = sum_k w_ik G_k(theta, J(beta)) [T_i(beta) + B_P,i(theta)]

where ``G_k`` is the rigid transform of joint ``k`` relative to the rest pose. ClothCap's single-
mesh and multi-cloth models reuse the same skinning for free-form meshes in the model's topology
(paper Eq. 8: ``C(A_bar, theta) = W(A_bar + B_P(theta), J(beta), theta, W)``), so everything here
takes the rest vertices as an argument instead of owning them.

Shapes use B for batch, V vertices, K joints, S shape components, P = 9 (K - 1) pose features.
Units: metres and radians. All functions are differentiable and follow their inputs' device and
dtype.
"""

from __future__ import annotations

import functools
import itertools
from typing import Sequence

import torch
from torch.autograd.function import once_differentiable

from ..geometry.linear_maps import LinearMap

_SMALL_ANGLE_SQ = 1e-6


def axis_angle_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula, smooth everywhere (also at the zero rotation).

    Args:
        rotvec: ``(..., 3)`` axis-angle vectors, angle = norm in radians.
    Returns:
        ``(..., 3, 3)`` rotation matrices ``R = I + a [r]_x + b [r]_x^2`` with
        ``a = sin(t)/t`` and ``b = (1 - cos t)/t^2``; Taylor series below ``t^2 < 1e-6``.
    """
    theta_sq = (rotvec * rotvec).sum(-1)
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    theta = torch.sqrt(safe_sq)
    a = torch.where(small, 1.0 - theta_sq / 6.0 + theta_sq * theta_sq / 120.0,
                    torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta_sq / 24.0 + theta_sq * theta_sq / 720.0,
                    (1.0 - torch.cos(theta)) / safe_sq)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    hat = torch.stack([zero, -z, y, z, zero, -x, -y, x, zero], dim=-1)
    hat = hat.reshape(rotvec.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    return eye + a[..., None, None] * hat + b[..., None, None] * (hat @ hat)


def shape_blend(betas: torch.Tensor, shapedirs: torch.Tensor) -> torch.Tensor:
    """Shape blend shapes ``B_S(beta) = sum_s beta_s S_s``.

    Args:
        betas: ``(B, S)`` shape coefficients (unitless, ~N(0, 1) for PCA models).
        shapedirs: ``(N, 3, S)`` displacement directions in metres per unit beta (N vertices or
            joints).
    Returns:
        ``(B, N, 3)`` displacements in metres.
    """
    return torch.einsum("bs,nis->bni", betas, shapedirs)


def pose_features(rotations: torch.Tensor) -> torch.Tensor:
    """SMPL's pose-corrective features ``R_k(theta) - I`` of every joint but the root.

    Args:
        rotations: ``(B, K, 3, 3)`` local joint rotations.
    Returns:
        ``(B, 9 (K - 1))``.
    """
    eye = torch.eye(3, dtype=rotations.dtype, device=rotations.device)
    return (rotations[:, 1:] - eye).flatten(1)


def pose_blend(rotations: torch.Tensor, posedirs: torch.Tensor) -> torch.Tensor:
    """Pose blend shapes ``B_P(theta) = sum_p (R(theta) - I)_p P_p``.

    Args:
        rotations: ``(B, K, 3, 3)`` local joint rotations.
        posedirs: ``(V, 3, 9 (K - 1))`` corrective directions in metres.
    Returns:
        ``(B, V, 3)`` rest-pose displacements in metres.
    """
    return torch.einsum("bp,vip->bvi", pose_features(rotations), posedirs)


@functools.lru_cache(maxsize=32)
def _chain_plan(parents: tuple[int, ...], device: torch.device, dtype: torch.dtype):
    """The joints of a kinematic tree grouped by depth, for :func:`forward_kinematics`, as
    index tensors on ``device``: the joints in depth order, each depth's end in it, each
    depth's parent slots among the joints one depth up, the inverse order, each joint's
    parent (the root its own), whether it has one and the bottom row of a 4x4 transform
    (``dtype``)."""
    depth: list[int] = []
    for k, parent in enumerate(parents):
        depth.append(0 if parent < 0 else depth[parent] + 1)
    levels = [[k for k, dk in enumerate(depth) if dk == d] for d in range(max(depth) + 1)]
    slots = [[above.index(parents[k]) for k in joints]
             for above, joints in zip(levels[:-1], levels[1:])]
    flat = [k for joints in levels for k in joints]
    index = functools.partial(torch.tensor, dtype=torch.long, device=device)
    return (index(flat), list(itertools.accumulate(len(joints) for joints in levels)),
            [index(slot) for slot in slots], index([flat.index(k) for k in range(len(parents))]),
            index([max(p, 0) for p in parents]),
            torch.tensor([float(p >= 0) for p in parents], dtype=dtype, device=device),
            torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=dtype, device=device))


def forward_kinematics(rotations: torch.Tensor, joints: torch.Tensor,
                       parents: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed joint positions and the rest-to-posed transform of every joint.

    Local rotations are about world-aligned axes at the joint (SMPL's convention): the global
    rotation is ``G_k = G_parent(k) R_k`` and the posed joint is
    ``j_k = j_parent + G_parent (J_k - J_parent)``, i.e. the 4x4 product
    ``[G_k | j_k] = [G_parent | j_parent] [R_k | J_k - J_parent]``. The chain is walked a depth
    of the tree at a time (:func:`_chain_plan`: 9 levels for SMPL's 24 joints), all the
    joints of one depth in one batched 4x4 product (few, larger operations: on a CPU the
    cost of this function is the number of operations, forward and backward).

    Args:
        rotations: ``(B, K, 3, 3)`` local rotations.
        joints: ``(B, K, 3)`` rest joint positions in metres.
        parents: K parent indices in topological order, ``parents[0] == -1``.
    Returns:
        posed joints ``(B, K, 3)`` and transforms ``(B, K, 3, 4)`` mapping a rest-pose point x
        to ``G_k x + t_k`` with ``t_k = j_k - G_k J_k``.
    """
    flat, bounds, slots, order, up, has_parent, bottom = _chain_plan(
        tuple(int(p) for p in parents), joints.device, joints.dtype)
    offset = joints - joints[:, up] * has_parent[:, None]           # J_k - J_parent; J_root
    local = torch.cat([torch.cat([rotations, offset[..., None]], dim=-1),
                       bottom.expand(rotations.shape[:-2] + (1, 4))], dim=-2)[:, flat]
    chain = [local[:, :bounds[0]]]                                   # (B, n, 4, 4) per depth
    for begin, end, slot in zip(bounds[:-1], bounds[1:], slots):
        chain.append(chain[-1][:, slot] @ local[:, begin:end])
    world = torch.cat(chain, dim=1)[:, order]                          # (B, K, 4, 4)
    rot, posed_joints = world[..., :3, :3], world[..., :3, 3]
    trans = posed_joints - (rot @ joints[..., None])[..., 0]
    return posed_joints, torch.cat([rot, trans[..., None]], dim=-1)


def blend_transforms(weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Per-vertex blended affine transforms ``sum_k w_ik [G_k | t_k]``.

    Args:
        weights: ``(V, K)`` skinning weights, rows summing to one.
        transforms: ``(B, K, 3, 4)`` joint transforms from :func:`forward_kinematics`.
    Returns:
        ``(B, V, 3, 4)``.
    """
    return torch.einsum("vk,bkij->bvij", weights, transforms)


def sparse_weights(weights: torch.Tensor) -> LinearMap:
    """``(V, K)`` skinning weights as a :class:`LinearMap` (CSR and its transpose), for
    :func:`skin` at every evaluation of a fit: a vertex follows one to four joints, and the
    two sparse products of the blend and its gradient cost a fraction of the dense ones."""
    return LinearMap.from_dense(weights)


class _SparseSkin(torch.autograd.Function):
    """:func:`skin` with ``weights`` a :class:`LinearMap`: the blend ``W [G | t]`` one sparse
    product, its gradient ``W^T`` (the outer products of the output's gradient with the
    homogeneous rest vertices) another, and no zero-filled (B, V, 3, 4) gradients of the
    blend's slices (torch's backward of the dense form spends most of its time there)."""

    @staticmethod
    def forward(ctx, rest: torch.Tensor, transforms: torch.Tensor, weights: LinearMap
                ) -> torch.Tensor:
        b, v, _ = rest.shape
        k = transforms.shape[1]
        blended = (weights.matrix @ transforms.permute(1, 0, 2, 3).reshape(k, 12 * b)
                   ).view(v, b, 3, 4).transpose(0, 1).reshape(b * v, 3, 4)
        points = rest.reshape(b * v, 3, 1)
        ctx.save_for_backward(points, blended)
        ctx.weights, ctx.shape = weights, (b, v, k)
        return torch.baddbmm(blended[:, :, 3:], blended[:, :, :3], points).view(b, v, 3)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad: torch.Tensor):
        points, blended = ctx.saved_tensors
        (b, v, k), weights = ctx.shape, ctx.weights
        grad = grad.reshape(b * v, 3, 1)
        grad_rest = grad_transforms = None
        if ctx.needs_input_grad[0]:
            grad_rest = torch.bmm(blended[:, :, :3].transpose(1, 2), grad).view(b, v, 3)
        if ctx.needs_input_grad[1]:   # the outer products grad x [rest | 1], per vertex
            outer = grad.new_empty(v, b, 3, 4)
            mine, rest = outer.transpose(0, 1), points.view(b, v, 1, 3)
            for i in range(3):    # (a batched (3, 1) x (1, 4) bmm is several times slower)
                torch.mul(rest[..., 0, :], grad.view(b, v, 3, 1)[:, :, i], out=mine[:, :, i, :3])
            mine[..., 3] = grad.view(b, v, 3)
            grad_transforms = (weights.transposed @ outer.view(v, 12 * b)).view(
                k, b, 3, 4).transpose(0, 1)
        return grad_rest, grad_transforms, None


def skin(rest_vertices: torch.Tensor, weights: torch.Tensor | LinearMap,
         transforms: torch.Tensor) -> torch.Tensor:
    """Linear blend skinning of rest-pose vertices.

    Args:
        rest_vertices: ``(B, V, 3)`` in metres (pose correctives already added).
        weights: ``(V, K)``, dense or as :func:`sparse_weights` (the same values to rounding;
            faster where a fit evaluates it many times; first derivatives only).
        transforms: ``(B, K, 3, 4)``.
    Returns:
        ``(B, V, 3)`` posed vertices (before global translation).
    """
    if isinstance(weights, LinearMap):
        return _SparseSkin.apply(rest_vertices, transforms, weights)
    blended = blend_transforms(weights, transforms)
    return (blended[..., :3] @ rest_vertices[..., None])[..., 0] + blended[..., 3]


def unskin(posed_vertices: torch.Tensor, weights: torch.Tensor,
           transforms: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`skin` for fixed pose (the solve behind paper Eq. 8).

    Each vertex's blended transform ``M_i x + m_i`` is affine, so the rest-pose point that lands
    on a posed point is the solution of one 3x3 linear system per vertex. It is singular only
    where the blended rotations of the weighted joints cancel (an elbow bent by ~180 degrees).

    Args:
        posed_vertices: ``(B, V, 3)`` in metres (global translation already removed).
        weights: ``(V, K)``; transforms: ``(B, K, 3, 4)``.
    Returns:
        ``(B, V, 3)`` rest-pose vertices (pose correctives still included).
    """
    blended = blend_transforms(weights, transforms)
    rhs = (posed_vertices - blended[..., 3])[..., None]
    return torch.linalg.solve(blended[..., :3], rhs)[..., 0]
