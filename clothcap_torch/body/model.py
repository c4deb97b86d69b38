"""The differentiable body model M(beta, theta) over SMPL-format arrays.

:class:`BodyModelData` holds and validates the arrays of one model (numpy, float64);
:class:`BodyModel` turns them into torch buffers and evaluates the model in batches. Joints are
always ``J(beta) = J_template + J_shapedirs beta``: for SMPL files this is exactly
``J_regressor (T_bar + B_S(beta))`` (precomputed at load), for the open model it is anny's exact
joint positions.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ..errors import BodyModelFileError, ParameterShapeError
from ..geometry.linear_maps import LinearMap
from . import lbs
from .parts import PART_NAMES
from .priors import GaussianPrior, standard_normal_prior


@dataclass(frozen=True, eq=False)
class BodyModelData:
    """The arrays of one SMPL-format body model, validated on construction.

    Attributes (V vertices, F faces, K joints, S shape components, P = 9 (K - 1)):
        name: a short name ("open", "smpl_neutral", ...).
        v_template: ``(V, 3)`` rest (beta = 0) vertices, metres, +Y up, facing +Z.
        faces: ``(F, 3)`` int64, counter-clockwise seen from outside.
        shapedirs: ``(V, 3, S)`` metres per unit beta.
        posedirs: ``(V, 3, P)`` pose correctives or None.
        J_template: ``(K, 3)`` rest joints at beta = 0.
        J_shapedirs: ``(K, 3, S)``.
        weights: ``(V, K)`` skinning weights, rows sum to one.
        parents: ``(K,)`` int64, ``parents[0] == -1``, each parent before its child.
        joint_names: K names.
        part_labels: ``(V,)`` int64 indices into :data:`PART_NAMES`.
        J_regressor: ``(K, V)`` dense vertex-to-joint regressor or None.
        interior_mask: ``(V,)`` bool, True for vertices inside the body (mouth and eye sockets)
            that a scan never sees.
        pose_prior: the A-pose prior over the flat ``(3 K,)`` pose.
        rest_pose: "T" or "A", what zero pose looks like.
        metadata: provenance (source file, licence, build parameters).
    """

    name: str
    v_template: np.ndarray
    faces: np.ndarray
    shapedirs: np.ndarray
    posedirs: np.ndarray | None
    J_template: np.ndarray
    J_shapedirs: np.ndarray
    weights: np.ndarray
    parents: np.ndarray
    joint_names: tuple[str, ...]
    part_labels: np.ndarray
    J_regressor: np.ndarray | None = None
    interior_mask: np.ndarray | None = None
    pose_prior: GaussianPrior | None = None
    rest_pose: str = "T"
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        src = self.metadata.get("source", self.name)
        V = self.v_template.shape[0] if self.v_template.ndim == 2 else -1
        K = self.J_template.shape[0] if self.J_template.ndim == 2 else -1
        S = self.shapedirs.shape[-1] if self.shapedirs.ndim == 3 else -1
        expected = {
            "v_template": (V, 3), "shapedirs": (V, 3, S), "J_template": (K, 3),
            "J_shapedirs": (K, 3, S), "weights": (V, K), "parents": (K,),
            "part_labels": (V,),
        }
        if self.posedirs is not None:
            expected["posedirs"] = (V, 3, 9 * (K - 1))
        if self.J_regressor is not None:
            expected["J_regressor"] = (K, V)
        if self.interior_mask is not None:
            expected["interior_mask"] = (V,)
        for key, shape in expected.items():
            arr = getattr(self, key)
            if arr.shape != shape or min(shape) < 0:
                raise BodyModelFileError(
                    f"body model '{src}': array '{key}' has the wrong shape",
                    expected=str(shape).replace("-1", "?"), got=str(arr.shape),
                    fix="pass an SMPL-format model whose arrays agree in V (vertices), "
                        "K (joints) and S (shape components)")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise BodyModelFileError(f"body model '{src}': 'faces'", expected="(F, 3) triangles",
                                     got=str(self.faces.shape), fix="triangulate the mesh")
        if self.faces.min() < 0 or self.faces.max() >= V:
            raise BodyModelFileError(f"body model '{src}': 'faces' index out of range",
                                     expected=f"indices in [0, {V})",
                                     got=f"[{self.faces.min()}, {self.faces.max()}]")
        parents = self.parents
        if parents[0] != -1 or any(not (0 <= parents[k] < k) for k in range(1, K)):
            raise BodyModelFileError(
                f"body model '{src}': 'parents' is not a kinematic tree in topological order",
                expected="parents[0] == -1 and 0 <= parents[k] < k", got=str(parents.tolist()))
        if len(self.joint_names) != K:
            raise BodyModelFileError(f"body model '{src}': joint names",
                                     expected=f"{K} names", got=f"{len(self.joint_names)}")
        row_sums = self.weights.sum(1)
        if not np.allclose(row_sums, 1.0, atol=1e-4):
            raise BodyModelFileError(
                f"body model '{src}': skinning weights do not sum to one per vertex",
                expected="rows summing to 1", got=f"sums in [{row_sums.min():.4f}, "
                f"{row_sums.max():.4f}]")
        if self.part_labels.min() < 0 or self.part_labels.max() >= len(PART_NAMES):
            raise BodyModelFileError(f"body model '{src}': part labels out of range",
                                     expected=f"[0, {len(PART_NAMES)})",
                                     got=f"[{self.part_labels.min()}, {self.part_labels.max()}]")
        if self.pose_prior is not None and self.pose_prior.dim != 3 * K:
            raise BodyModelFileError(f"body model '{src}': pose prior dimension",
                                     expected=str(3 * K), got=str(self.pose_prior.dim))
        if self.rest_pose not in ("T", "A"):
            raise BodyModelFileError(f"body model '{src}': rest_pose", expected="'T' or 'A'",
                                     got=repr(self.rest_pose))
        for key in ("v_template", "shapedirs", "J_template", "J_shapedirs", "weights"):
            if not np.isfinite(getattr(self, key)).all():
                raise BodyModelFileError(f"body model '{src}': '{key}' holds NaN or inf",
                                         expected="finite values", got="non-finite entries")

    @property
    def num_vertices(self) -> int:
        return int(self.v_template.shape[0])

    @property
    def num_joints(self) -> int:
        return int(self.J_template.shape[0])

    @property
    def num_betas(self) -> int:
        return int(self.shapedirs.shape[-1])

    def shape_prior(self) -> GaussianPrior:
        """N(0, I) over the betas (see :mod:`.priors`)."""
        return standard_normal_prior(self.num_betas)

    def fingerprint(self) -> str:
        """sha256 over the arrays that define the model's geometry (for run manifests)."""
        digest = hashlib.sha256()
        for arr in (self.v_template, self.faces, self.shapedirs, self.posedirs,
                    self.J_template, self.J_shapedirs, self.weights, self.parents):
            if arr is not None:
                digest.update(np.ascontiguousarray(arr).tobytes())
        return digest.hexdigest()


@dataclass
class BodyOutput:
    """Result of :meth:`BodyModel.forward`.

    Attributes:
        vertices: ``(B, V, 3)`` posed and translated vertices, metres.
        joints: ``(B, K, 3)`` posed and translated joints.
        v_shaped: ``(B, V, 3)`` rest vertices with shape (no pose correctives).
        rest_joints: ``(B, K, 3)`` rest joints ``J(beta)``.
        transforms: ``(B, K, 3, 4)`` rest-to-posed joint transforms, without the translation.
    """

    vertices: torch.Tensor
    joints: torch.Tensor
    v_shaped: torch.Tensor
    rest_joints: torch.Tensor
    transforms: torch.Tensor


class BodyModel(torch.nn.Module):
    """SMPL-format skinned body model, batched, differentiable in betas, pose and translation.

    Use ``.to(device=..., dtype=...)`` to move it; inputs must then be on the same device.
    ``pose`` is axis-angle, ``(B, 3 K)`` or ``(B, K, 3)``, root first, local rotations about
    world-aligned axes (SMPL convention). ``betas`` may have fewer than ``num_betas`` columns
    (the first components are used, as SMPL users pass 10 of 300).
    """

    def __init__(self, data: BodyModelData, dtype: torch.dtype = torch.float32) -> None:
        super().__init__()
        self.data = data
        self.parents = tuple(int(p) for p in data.parents)

        def buf(name: str, arr: np.ndarray | None, as_dtype: torch.dtype | None = dtype) -> None:
            tensor = None if arr is None else torch.as_tensor(np.asarray(arr), dtype=as_dtype)
            self.register_buffer(name, tensor, persistent=False)

        buf("v_template", data.v_template)
        buf("shapedirs", data.shapedirs)
        buf("posedirs", data.posedirs)
        buf("J_template", data.J_template)
        buf("J_shapedirs", data.J_shapedirs)
        buf("weights", data.weights)
        buf("J_regressor", data.J_regressor)
        buf("faces", data.faces, torch.int64)
        buf("part_labels", data.part_labels, torch.int64)

    # ----- sizes and metadata -------------------------------------------------------------
    @property
    def name(self) -> str:
        return self.data.name

    @property
    def num_vertices(self) -> int:
        return self.data.num_vertices

    @property
    def num_joints(self) -> int:
        return self.data.num_joints

    @property
    def num_betas(self) -> int:
        return self.data.num_betas

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.data.joint_names

    # ----- input checking -----------------------------------------------------------------
    def _check(self, betas: torch.Tensor | None, pose: torch.Tensor | None,
               transl: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ref = self.v_template
        sizes = [t.shape[0] for t in (betas, pose, transl) if t is not None and t.ndim >= 1]
        batch = max(sizes) if sizes else 1
        K = self.num_joints
        for name, tensor in (("betas", betas), ("pose", pose), ("transl", transl)):
            if tensor is None:
                continue
            if not torch.is_tensor(tensor):
                raise ParameterShapeError(f"{name} must be a torch tensor",
                                          got=type(tensor).__name__,
                                          fix="wrap it with torch.as_tensor(...)")
            if tensor.device != ref.device or tensor.dtype != ref.dtype:
                raise ParameterShapeError(
                    f"{name} is on another device or dtype than the body model",
                    expected=f"{ref.device} {ref.dtype}", got=f"{tensor.device} {tensor.dtype}",
                    fix="create parameters with the model's device/dtype or call model.to(...)")
            if tensor.shape[0] not in (1, batch):
                raise ParameterShapeError(f"{name} batch size", expected=f"1 or {batch}",
                                          got=str(tensor.shape[0]))
        if betas is None:
            betas = ref.new_zeros(batch, self.num_betas)
        elif betas.ndim != 2 or betas.shape[1] > self.num_betas:
            raise ParameterShapeError(
                f"betas for body model '{self.name}'",
                expected=f"(B, S) with S <= {self.num_betas}", got=str(tuple(betas.shape)))
        if pose is None:
            pose = ref.new_zeros(batch, K, 3)
        elif pose.ndim == 2 and pose.shape[1] == 3 * K:
            pose = pose.reshape(pose.shape[0], K, 3)
        elif not (pose.ndim == 3 and pose.shape[1:] == (K, 3)):
            raise ParameterShapeError(
                f"pose for body model '{self.name}' ({K} joints, axis-angle)",
                expected=f"(B, {3 * K}) or (B, {K}, 3)", got=str(tuple(pose.shape)))
        if transl is None:
            transl = ref.new_zeros(batch, 3)
        elif transl.ndim != 2 or transl.shape[1] != 3:
            raise ParameterShapeError("transl", expected="(B, 3)", got=str(tuple(transl.shape)))
        return (betas.expand(batch, -1), pose.expand(batch, -1, -1), transl.expand(batch, -1))

    # ----- the model ----------------------------------------------------------------------
    def shape(self, betas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Rest vertices ``T_bar + B_S(beta)`` ``(B, V, 3)`` and joints ``J(beta)``
        ``(B, K, 3)``."""
        v_shaped = self.v_template + lbs.shape_blend(betas, self.shapedirs[..., :betas.shape[1]])
        return v_shaped, self.joints(betas)

    @property
    def skinning_weights(self) -> LinearMap:
        """``weights`` as :func:`.lbs.sparse_weights` (what every posing of a fit skins with),
        made once per device and dtype."""
        key = (self.weights.device, self.weights.dtype, self.weights.data_ptr())
        if getattr(self, "_sparse_key", None) != key:
            self._sparse_weights, self._sparse_key = lbs.sparse_weights(self.weights), key
        return self._sparse_weights

    def joints(self, betas: torch.Tensor) -> torch.Tensor:
        """Rest joints ``J(beta)`` ``(B, K, 3)``."""
        return self.J_template + lbs.shape_blend(betas, self.J_shapedirs[..., :betas.shape[1]])

    def _posing(self, rest_joints: torch.Tensor, pose: torch.Tensor, use_pose_blendshapes: bool
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Posed joints, joint transforms and pose-corrective offsets (or None)."""
        rotations = lbs.axis_angle_to_matrix(pose)
        offsets = None
        if use_pose_blendshapes and self.posedirs is not None:
            offsets = lbs.pose_blend(rotations, self.posedirs)
        posed_joints, transforms = lbs.forward_kinematics(rotations, rest_joints, self.parents)
        return posed_joints, transforms, offsets

    def forward(self, betas: torch.Tensor | None = None, pose: torch.Tensor | None = None,
                transl: torch.Tensor | None = None, use_pose_blendshapes: bool = True
                ) -> BodyOutput:
        """Evaluate M(beta, theta) + transl. Missing arguments are zeros."""
        betas, pose, transl = self._check(betas, pose, transl)
        v_shaped, rest_joints = self.shape(betas)
        posed_joints, transforms, offsets = self._posing(rest_joints, pose, use_pose_blendshapes)
        rest = v_shaped if offsets is None else v_shaped + offsets
        vertices = lbs.skin(rest, self.skinning_weights, transforms) + transl[:, None]
        return BodyOutput(vertices=vertices, joints=posed_joints + transl[:, None],
                          v_shaped=v_shaped, rest_joints=rest_joints, transforms=transforms)

    def joint_transforms(self, betas: torch.Tensor | None = None,
                         pose: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, K, 3, 4)`` rest-to-posed joint transforms for the joints J(beta), to skin
        meshes of another topology with their own weights (see :func:`.lbs.skin`)."""
        betas, pose, _ = self._check(betas, pose, None)
        return self._posing(self.joints(betas), pose, False)[1]

    def _check_vertices(self, vertices: torch.Tensor, name: str) -> None:
        if vertices.ndim != 3 or vertices.shape[1:] != (self.num_vertices, 3):
            raise ParameterShapeError(
                f"{name} in the topology of body model '{self.name}'",
                expected=f"(B, {self.num_vertices}, 3)", got=str(tuple(vertices.shape)),
                fix="free-form meshes posed by the body model must share its topology")

    def pose_vertices(self, rest_vertices: torch.Tensor, betas: torch.Tensor | None = None,
                      pose: torch.Tensor | None = None, transl: torch.Tensor | None = None,
                      use_pose_blendshapes: bool = True) -> torch.Tensor:
        """Pose free-form rest vertices with the body's skinning: ``C(A_bar, theta)`` (Eq. 8).

        Args:
            rest_vertices: ``(B, V, 3)`` in the model's topology and rest pose.
            betas: the body shape whose joints ``J(beta)`` drive the skinning (the joints of the
                underlying body, not regressed from the free-form mesh).
        Returns:
            ``(B, V, 3)`` posed, translated vertices.
        """
        self._check_vertices(rest_vertices, "rest_vertices")
        betas, pose, transl = self._check(betas, pose, transl)
        _, transforms, offsets = self._posing(self.joints(betas), pose, use_pose_blendshapes)
        rest = rest_vertices if offsets is None else rest_vertices + offsets
        return lbs.skin(rest, self.skinning_weights, transforms) + transl[:, None]

    def unpose(self, posed_vertices: torch.Tensor, betas: torch.Tensor | None = None,
               pose: torch.Tensor | None = None, transl: torch.Tensor | None = None,
               use_pose_blendshapes: bool = True) -> torch.Tensor:
        """Paper Eq. (8): the rest vertices ``A_bar`` with ``C(A_bar, theta) = A``.

        The inverse of :meth:`pose_vertices` for the same betas, pose and translation: the
        per-vertex affine skinning map is inverted exactly (one 3x3 solve per vertex), then the
        pose correctives ``B_P(theta)`` are removed.

        Args:
            posed_vertices: ``(B, V, 3)`` posed mesh A in the model's topology, metres.
        Returns:
            ``(B, V, 3)`` unposed vertices in the model's rest pose.
        """
        self._check_vertices(posed_vertices, "posed_vertices")
        betas, pose, transl = self._check(betas, pose, transl)
        _, transforms, offsets = self._posing(self.joints(betas), pose, use_pose_blendshapes)
        rest = lbs.unskin(posed_vertices - transl[:, None], self.weights, transforms)
        return rest if offsets is None else rest - offsets

    def _part_posing(self, weights: torch.Tensor | LinearMap, vertex_ids: torch.Tensor | None,
                     betas: torch.Tensor | None, pose: torch.Tensor | None,
                     transl: torch.Tensor | None
                     ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor]:
        betas, pose, transl = self._check(betas, pose, transl)
        shape = tuple((weights.matrix if isinstance(weights, LinearMap) else weights).shape)
        if len(shape) != 2 or shape[1] != self.num_joints:
            raise ParameterShapeError("skinning weights", expected=f"(P, {self.num_joints})",
                                      got=str(shape))
        _, transforms, offsets = self._posing(self.joints(betas), pose,
                                              vertex_ids is not None)
        if offsets is not None:  # pose correctives of the model vertices the points came from
            ids = vertex_ids.clamp(min=0)
            offsets = offsets[:, ids] * (vertex_ids >= 0).to(offsets.dtype)[None, :, None]
        return betas, transforms, offsets, transl

    def pose_points(self, rest_points: torch.Tensor, weights: torch.Tensor | LinearMap,
                    vertex_ids: torch.Tensor | None = None, betas: torch.Tensor | None = None,
                    pose: torch.Tensor | None = None, transl: torch.Tensor | None = None
                    ) -> torch.Tensor:
        """Pose rest-pose points of any topology (garment parts, a skirt template) with their
        own skinning weights: ``C(L_bar, theta)`` of paper 5.3 (Eq. 8 for one mesh per part).

        Args:
            rest_points: ``(B, P, 3)`` in the model's rest pose, metres.
            weights: ``(P, K)`` skinning weights (a body vertex's, or one-hot on the root
                joint for a skirt, paper 6.1), dense or as :func:`.lbs.sparse_weights` (for
                a fit that poses the same points at every evaluation).
            vertex_ids: ``(P,)`` the body model vertex each point was cut from, whose pose
                correctives it takes (-1: none); None for no correctives.
        Returns:
            ``(B, P, 3)`` posed, translated points.
        """
        betas, transforms, offsets, transl = self._part_posing(weights, vertex_ids, betas, pose,
                                                               transl)
        rest = rest_points if offsets is None else rest_points + offsets
        return lbs.skin(rest, weights, transforms) + transl[:, None]

    def unpose_points(self, posed_points: torch.Tensor, weights: torch.Tensor,
                      vertex_ids: torch.Tensor | None = None, betas: torch.Tensor | None = None,
                      pose: torch.Tensor | None = None, transl: torch.Tensor | None = None
                      ) -> torch.Tensor:
        """The inverse of :meth:`pose_points` (Eq. 8): rest points ``(B, P, 3)`` that pose to
        ``posed_points`` ``(B, P, 3)`` with the same weights, correctives, betas and pose."""
        betas, transforms, offsets, transl = self._part_posing(weights, vertex_ids, betas, pose,
                                                               transl)
        rest = lbs.unskin(posed_points - transl[:, None], weights, transforms)
        return rest if offsets is None else rest - offsets

    def regress_joints(self, vertices: torch.Tensor) -> torch.Tensor:
        """Joints ``J_regressor v`` of meshes in the model's topology, ``(B, K, 3)``."""
        if self.J_regressor is None:
            raise BodyModelFileError(f"body model '{self.name}' has no J_regressor",
                                     expected="a model file with a 'J_regressor' array",
                                     fix="use joints from betas (BodyModel.shape) instead")
        self._check_vertices(vertices, "vertices")
        return torch.einsum("kv,bvi->bki", self.J_regressor, vertices)

    def pose_prior(self) -> GaussianPrior:
        if self.data.pose_prior is None:
            raise BodyModelFileError(
                f"body model '{self.name}' has no pose prior",
                expected="SMPL/SMPL+H/SMPL-X joint names or pose_prior_mean/pose_prior_cov keys",
                got=f"{self.num_joints} joints", fix="add the prior arrays to the model npz")
        return self.data.pose_prior

    def shape_prior(self) -> GaussianPrior:
        return self.data.shape_prior()

    def stature(self, betas: torch.Tensor | None = None) -> torch.Tensor:
        """Height ``(B,)`` in metres: extent of the rest mesh along +Y."""
        if betas is None:
            betas = self.v_template.new_zeros(1, self.num_betas)
        v_shaped, _ = self.shape(betas)
        y = v_shaped[..., 1]
        return y.max(dim=1).values - y.min(dim=1).values
