"""A 60 fps capture motion that starts in the A-pose and moves like a scan session.

Phases at natural speed (seconds from the start; each eases in and out smoothly, so frame 0 is
exactly the A-pose): arms raised sideways and lowered (0.2-1.6 s), a knee bend (1.4-2.8 s), a
torso twist (2.6-3.9 s), then a few steps in place while drifting forwards (3.7 s on). Amplitudes
and timing vary with the seed. Short sequences only see the beginning, as a real capture would.
"""

from __future__ import annotations

import math

import numpy as np


def _bump(t: float, start: float, end: float) -> float:
    """0 outside [start, end], a smooth raised cosine inside (1 at the middle)."""
    if t <= start or t >= end:
        return 0.0
    return 0.5 - 0.5 * math.cos(2 * math.pi * (t - start) / (end - start))


def capture_motion(joint_names: tuple[str, ...], a_pose: np.ndarray, num_frames: int,
                   fps: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
    """Poses (T, 3K) axis-angle (the root turned to a random facing), root offsets (T, 3) in
    metres (the forward drift of the steps, in the facing direction) and the facing angle
    (rad about +Y).

    Args:
        joint_names: SMPL joint names of the model.
        a_pose: (3K,) the model's A-pose (the pose prior mean): the pose of frame 0.
    """
    index = {n: i for i, n in enumerate(joint_names)}
    yaw = float(rng.uniform(0, 2 * math.pi))
    amp = {k: float(rng.uniform(0.7, 1.3)) for k in ("arms", "knees", "twist", "steps")}
    shift = float(rng.uniform(-0.15, 0.15))
    poses = np.zeros((num_frames, len(joint_names), 3))
    drift = np.zeros((num_frames, 3))
    base = a_pose.reshape(-1, 3)
    forward = 0.0
    for k in range(num_frames):
        t = k / fps
        pose = base.copy()
        arms = amp["arms"] * _bump(t, 0.2 + shift, 1.6 + shift)
        knees = amp["knees"] * _bump(t, 1.4 + shift, 2.8 + shift)
        twist = amp["twist"] * _bump(t, 2.6 + shift, 3.9 + shift)
        walk = min(1.0, max(0.0, (t - 3.7 - shift) / 0.5))
        for side, sign in (("left", 1.0), ("right", -1.0)):
            pose[index[f"{side}_shoulder"], 2] += sign * 0.9 * arms
            pose[index[f"{side}_elbow"], 1] += sign * 0.3 * arms
            pose[index[f"{side}_hip"], 0] -= 0.55 * knees
            pose[index[f"{side}_knee"], 0] += 1.0 * knees
            pose[index[f"{side}_ankle"], 0] -= 0.4 * knees
        for name in ("spine1", "spine2", "spine3"):
            pose[index[name], 1] += 0.22 * twist
        pose[index["neck"], 1] -= 0.3 * twist
        if walk > 0:
            phase = 2 * math.pi * 0.9 * (t - 3.7 - shift)
            swing = walk * amp["steps"]
            for side, sign in (("left", 1.0), ("right", -1.0)):
                lift = max(0.0, sign * math.sin(phase))
                pose[index[f"{side}_hip"], 0] -= swing * (0.15 * sign * math.sin(phase)
                                                          + 0.35 * lift)
                pose[index[f"{side}_knee"], 0] += swing * 0.7 * lift
                pose[index[f"{side}_shoulder"], 1] += swing * 0.15 * math.sin(phase)
            forward += walk * 0.35 / fps
        drift[k] = (0.0, 0.0, forward)
        poses[k] = pose
    from scipy.spatial.transform import Rotation

    facing = Rotation.from_rotvec([0.0, yaw, 0.0])
    root = index["pelvis"]
    poses[:, root] = (facing * Rotation.from_rotvec(poses[:, root])).as_rotvec()
    return poses.reshape(num_frames, -1), facing.apply(drift), yaw
