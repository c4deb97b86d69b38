"""Semantic body parts shared by every body model, and the joint names they come from.

ClothCap's garment prior (paper 5.2, Fig. 4) says per body part whether a garment is likely,
agnostic or unlikely there. The parts are defined once here for all models. A vertex belongs to
the part of the joint that has its largest skinning weight, through :data:`JOINT_PART` (so the
part labels of any SMPL-family model follow from its weights); models of another rig ship their
own ``part_labels`` array.

Left/right are the subject's: ``_l`` is at +x in the model frame (+Y up, facing +Z).
"""

from __future__ import annotations

import numpy as np

PART_NAMES: tuple[str, ...] = (
    "head", "neck", "torso", "hips",
    "upper_arm_l", "upper_arm_r", "forearm_l", "forearm_r", "hand_l", "hand_r",
    "thigh_l", "thigh_r", "calf_l", "calf_r", "foot_l", "foot_r",
)
PART_INDEX: dict[str, int] = {name: i for i, name in enumerate(PART_NAMES)}
#: the parts at the ends of the limbs (the kinematic chains' last parts)
LIMB_ENDS: tuple[int, ...] = tuple(PART_INDEX[p] for p in ("hand_l", "hand_r", "foot_l", "foot_r"))

#: SMPL's 24 joints, in SMPL order (also the order of the open default model).
SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hand", "right_hand",
)
SMPL_PARENTS: tuple[int, ...] = (
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21,
)

_FINGERS = ("index", "middle", "pinky", "ring", "thumb")
_HAND_JOINTS_L = tuple(f"left_{f}{i}" for f in _FINGERS for i in (1, 2, 3))
_HAND_JOINTS_R = tuple(f"right_{f}{i}" for f in _FINGERS for i in (1, 2, 3))
#: SMPL+H (52 joints): SMPL's first 22, then 15 per hand instead of SMPL's two hand joints.
SMPLH_JOINT_NAMES: tuple[str, ...] = SMPL_JOINT_NAMES[:22] + _HAND_JOINTS_L + _HAND_JOINTS_R
#: SMPL-X (55 joints): SMPL's first 22, jaw and eyes, then the hands.
SMPLX_JOINT_NAMES: tuple[str, ...] = (SMPL_JOINT_NAMES[:22] + ("jaw", "left_eye_smplhf",
                                      "right_eye_smplhf") + _HAND_JOINTS_L + _HAND_JOINTS_R)

JOINT_NAMES_BY_COUNT: dict[int, tuple[str, ...]] = {
    24: SMPL_JOINT_NAMES, 52: SMPLH_JOINT_NAMES, 55: SMPLX_JOINT_NAMES,
}

JOINT_PART: dict[str, str] = {
    "pelvis": "hips", "spine1": "torso", "spine2": "torso", "spine3": "torso",
    "left_collar": "torso", "right_collar": "torso", "neck": "neck", "head": "head",
    "jaw": "head", "left_eye_smplhf": "head", "right_eye_smplhf": "head",
    "left_hip": "thigh_l", "right_hip": "thigh_r", "left_knee": "calf_l", "right_knee": "calf_r",
    "left_ankle": "foot_l", "right_ankle": "foot_r", "left_foot": "foot_l",
    "right_foot": "foot_r", "left_shoulder": "upper_arm_l", "right_shoulder": "upper_arm_r",
    "left_elbow": "forearm_l", "right_elbow": "forearm_r", "left_wrist": "hand_l",
    "right_wrist": "hand_r", "left_hand": "hand_l", "right_hand": "hand_r",
    **{name: "hand_l" for name in _HAND_JOINTS_L},
    **{name: "hand_r" for name in _HAND_JOINTS_R},
}


def part_labels_from_weights(weights: np.ndarray, joint_names: tuple[str, ...]) -> np.ndarray:
    """Per-vertex part index (into :data:`PART_NAMES`) from the joint of largest weight.

    Args:
        weights: ``(V, K)`` skinning weights.
        joint_names: the K joint names; each must be a key of :data:`JOINT_PART`.
    Returns:
        ``(V,)`` int64 part indices.
    """
    joint_part = np.array([PART_INDEX[JOINT_PART[name]] for name in joint_names], dtype=np.int64)
    return joint_part[np.argmax(weights, axis=1)]
