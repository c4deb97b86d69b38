"""Gaussian priors on pose and shape (paper Eq. 3: E_theta and E_beta).

How the A-pose prior is made (no licence-free A-pose capture data exists to learn it from, so it
is constructed, not learned, and the same construction serves every SMPL-family model):

* **Mean**: every joint at zero rotation except the two shoulders, which rotate each upper arm
  (shoulder -> elbow joint at beta = 0) by the smallest rotation that puts it in the frontal plane
  at ``arm_angle_deg`` (default 45 deg) below horizontal, pointing outwards. For SMPL (a T-pose
  rest) that is the usual A-pose; for the open model (an A-pose rest, arms ~48 deg down) it is a
  few degrees.
* **Covariance**: diagonal, the same standard deviation on the three axis-angle components of a
  joint, from :data:`A_POSE_JOINT_STD` (radians). The values cover the spread of the A-poses
  people take at the start of a scan: the arms 30-60 deg down and a little forward, the elbows and
  wrists loose, knees almost straight, the spine upright. The global orientation (pelvis) gets a
  very wide deviation: facing is found by the global alignment, not the prior.
* **Shape**: the shape components of both the open model (PCA scaled to unit variance) and SMPL
  are standard normal, so the shape prior is N(0, I) and ``E_beta = |beta|^2``.

Models with other joint names must ship ``pose_prior_mean`` / ``pose_prior_cov`` in their npz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import torch

from ..errors import ParameterShapeError

#: Per-joint standard deviation (radians) of the A-pose prior, by joint name.
A_POSE_JOINT_STD: dict[str, float] = {
    "pelvis": 10.0,
    "left_hip": 0.15, "right_hip": 0.15, "left_knee": 0.12, "right_knee": 0.12,
    "left_ankle": 0.15, "right_ankle": 0.15, "left_foot": 0.05, "right_foot": 0.05,
    "spine1": 0.08, "spine2": 0.08, "spine3": 0.08, "neck": 0.12, "head": 0.2,
    "left_collar": 0.08, "right_collar": 0.08,
    "left_shoulder": 0.25, "right_shoulder": 0.25, "left_elbow": 0.25, "right_elbow": 0.25,
    "left_wrist": 0.3, "right_wrist": 0.3, "left_hand": 0.05, "right_hand": 0.05,
    "jaw": 0.05, "left_eye_smplhf": 0.05, "right_eye_smplhf": 0.05,
}
_FINGER_STD = 0.1


@dataclass(frozen=True)
class GaussianPrior:
    """A Gaussian ``N(mean, cov)`` over a flat parameter vector.

    Attributes:
        mean: ``(D,)``; cov: ``(D, D)`` symmetric positive definite.
    """

    mean: np.ndarray
    cov: np.ndarray

    def __post_init__(self) -> None:
        d = self.mean.shape[0]
        if self.mean.ndim != 1 or self.cov.shape != (d, d):
            raise ParameterShapeError(
                "Gaussian prior", expected="mean (D,) and cov (D, D)",
                got=f"mean {self.mean.shape}, cov {self.cov.shape}")

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    def mahalanobis_sq(self, x: torch.Tensor) -> torch.Tensor:
        """Squared Mahalanobis distance ``(x - mu)^T Sigma^-1 (x - mu)``.

        Args:
            x: ``(B, D)``.
        Returns:
            ``(B,)``, unitless.
        """
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ParameterShapeError("prior argument", expected=f"(B, {self.dim})",
                                      got=str(tuple(x.shape)))
        mean = torch.as_tensor(self.mean, dtype=x.dtype, device=x.device)
        whitening = torch.as_tensor(self.whitening, dtype=x.dtype, device=x.device)
        white = (x - mean) @ whitening.T
        return (white * white).sum(-1)

    @cached_property
    def whitening(self) -> np.ndarray:
        """``(D, D)`` matrix ``L^-1`` with ``cov = L L^T``, so that ``|L^-1 (x - mu)|^2`` is the
        squared Mahalanobis distance."""
        return np.linalg.inv(np.linalg.cholesky(self.cov))


def standard_normal_prior(dim: int) -> GaussianPrior:
    """N(0, I) in ``dim`` dimensions (the shape prior)."""
    return GaussianPrior(np.zeros(dim), np.eye(dim))


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Axis-angle of the smallest rotation taking direction ``a`` to direction ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    sin = np.linalg.norm(axis)
    angle = math.atan2(sin, float(np.dot(a, b)))
    if sin < 1e-12:
        return np.zeros(3)
    return axis / sin * angle


def a_pose_prior(joint_names: tuple[str, ...], rest_joints: np.ndarray,
                 arm_angle_deg: float = 45.0) -> GaussianPrior:
    """The A-pose prior of a SMPL-family model (see the module docstring).

    Args:
        joint_names: K names (SMPL, SMPL+H or SMPL-X naming).
        rest_joints: ``(K, 3)`` rest joints at beta = 0, metres, +Y up, facing +Z.
        arm_angle_deg: angle of the upper arms below horizontal in the mean pose.
    Returns:
        a prior over the flat ``(3 K,)`` axis-angle pose.
    """
    index = {name: i for i, name in enumerate(joint_names)}
    mean = np.zeros((len(joint_names), 3))
    angle = math.radians(arm_angle_deg)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        shoulder, elbow = index[f"{side}_shoulder"], index[f"{side}_elbow"]
        current = rest_joints[elbow] - rest_joints[shoulder]
        target = np.array([sign * math.cos(angle), -math.sin(angle), 0.0])
        mean[shoulder] = _rotation_between(current, target)
    std = np.array([A_POSE_JOINT_STD.get(name, _FINGER_STD) for name in joint_names])
    cov = np.diag(np.repeat(std ** 2, 3))
    return GaussianPrior(mean.reshape(-1), cov)


def sample_adult_betas(num_betas: int, count: int, rng: np.random.Generator) -> np.ndarray:
    """(count, num_betas) random adult body shapes: 0.8 times the shape prior's standard normal
    (the synthetic subjects and the dressed populations of retargeting share it)."""
    return 0.8 * rng.normal(size=(count, num_betas))
