"""Capture motions for the synthetic generator: a library of what people do in a 4D scanner.

Every motion is a function of time in seconds at natural speed; a sequence samples it at
``start + speed * k / fps`` for frame k, so ``speed`` scales every joint velocity (hands move
``speed`` times as far between frames) and ``start`` begins the take mid-motion. Poses are
offsets from the model's A-pose (the pose prior mean), plus an optional constant first pose
(``first_pose``: the stance the take starts from and the motion moves about). Amplitudes and
timing vary with the seed.

Motions (natural speed; the hand speeds are measured on the open model, see
``tests/test_synth.py`` and ``hand_speed``):

* ``capture``: arms raised sideways and lowered (0.2-1.6 s), a knee bend (1.4-2.8 s), a torso
  twist (2.6-3.9 s), then steps in place while drifting forwards (3.7 s on). Frame 0 is the
  A-pose when ``start`` is 0. Hands at most ~15 mm a frame at 60 fps.
* ``arm_raise``: both arms raised and lowered briskly, alternately sideways and forwards, with
  elbow bend, a torso twist and a small step; ~30 mm a frame at 60 fps.
* ``jumping_jack``: arms from the sides to overhead while the legs spread, 0.7 Hz.
* ``walk_turn``: walking forwards while turning 180 degrees about the vertical.
* ``squat``: deep knee bends with the arms raised forwards.
* ``arms_cross``: the arms swing across the front of the body and cross there.

First poses: ``a_pose`` (none), ``t_pose`` (arms horizontal), ``arms_down`` (arms along the
body), ``mid_step`` (one leg forward, one back).
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

MOTIONS = ("capture", "arm_raise", "jumping_jack", "walk_turn", "squat", "arms_cross")
FIRST_POSES = ("a_pose", "t_pose", "arms_down", "mid_step")
SIDES = (("left", 1.0), ("right", -1.0))


def _bump(t: float, start: float, end: float) -> float:
    """0 outside [start, end], a smooth raised cosine inside (1 at the middle)."""
    if t <= start or t >= end:
        return 0.0
    return 0.5 - 0.5 * math.cos(2 * math.pi * (t - start) / (end - start))


def _cycle(t: float, hz: float) -> float:
    """A smooth 0 -> 1 -> 0 cycle of frequency ``hz`` (0 at t = 0)."""
    return 0.5 - 0.5 * math.cos(2 * math.pi * hz * t)


class _Pose:
    """A pose being built: (K, 3) axis-angle offsets addressed by joint name."""

    def __init__(self, index: dict[str, int]) -> None:
        self.index = index
        self.rot = np.zeros((len(index), 3))

    def add(self, joint: str, axis: int, angle: float) -> None:
        self.rot[self.index[joint], axis] += angle


# Each motion: (pose, t, amplitudes) -> (root yaw offset rad, forward speed m/s)
Motion = Callable[[_Pose, float, dict[str, float]], tuple[float, float]]


def _steps(pose: _Pose, t: float, swing: float, hz: float = 0.9) -> None:
    phase = 2 * math.pi * hz * t
    for side, sign in SIDES:
        lift = max(0.0, sign * math.sin(phase))
        pose.add(f"{side}_hip", 0, -swing * (0.15 * sign * math.sin(phase) + 0.35 * lift))
        pose.add(f"{side}_knee", 0, swing * 0.7 * lift)
        pose.add(f"{side}_shoulder", 1, swing * 0.15 * math.sin(phase))


def _capture(pose: _Pose, t: float, amp: dict[str, float]) -> tuple[float, float]:
    shift = amp["shift"]
    arms = amp["arms"] * _bump(t, 0.2 + shift, 1.6 + shift)
    knees = amp["knees"] * _bump(t, 1.4 + shift, 2.8 + shift)
    twist = amp["twist"] * _bump(t, 2.6 + shift, 3.9 + shift)
    walk = min(1.0, max(0.0, (t - 3.7 - shift) / 0.5))
    for side, sign in SIDES:
        pose.add(f"{side}_shoulder", 2, sign * 0.9 * arms)
        pose.add(f"{side}_elbow", 1, sign * 0.3 * arms)
        pose.add(f"{side}_hip", 0, -0.55 * knees)
        pose.add(f"{side}_knee", 0, 1.0 * knees)
        pose.add(f"{side}_ankle", 0, -0.4 * knees)
    for name in ("spine1", "spine2", "spine3"):
        pose.add(name, 1, 0.22 * twist)
    pose.add("neck", 1, -0.3 * twist)
    if walk > 0:
        _steps(pose, t - 3.7 - shift, walk * amp["steps"])
    return 0.0, walk * 0.35


def _arm_raise(pose: _Pose, t: float, amp: dict[str, float]) -> tuple[float, float]:
    hz = 0.9
    sideways = amp["arms"] * _cycle(t, hz) * (0.5 + 0.5 * math.cos(2 * math.pi * hz * t / 2))
    forwards = amp["arms"] * _cycle(t, hz) * (0.5 - 0.5 * math.cos(2 * math.pi * hz * t / 2))
    for side, sign in SIDES:
        pose.add(f"{side}_shoulder", 2, sign * 1.25 * sideways)
        pose.add(f"{side}_shoulder", 0, -1.3 * forwards)
        pose.add(f"{side}_elbow", 1, -sign * 0.6 * (sideways + forwards))
    twist = amp["twist"] * math.sin(2 * math.pi * 0.3 * t)
    for name in ("spine1", "spine2", "spine3"):
        pose.add(name, 1, 0.12 * twist)
    step = amp["steps"] * _bump(t % 3.0, 1.0, 2.0)
    pose.add("left_hip", 0, -0.35 * step)
    pose.add("left_knee", 0, 0.5 * step)
    return 0.0, 0.0


def _jumping_jack(pose: _Pose, t: float, amp: dict[str, float]) -> tuple[float, float]:
    up = amp["arms"] * _cycle(t, 0.7)
    for side, sign in SIDES:
        pose.add(f"{side}_shoulder", 2, sign * (2.0 * up - 0.3))
        pose.add(f"{side}_hip", 2, sign * 0.3 * up)
        pose.add(f"{side}_ankle", 2, -sign * 0.25 * up)
    return 0.0, 0.0


def _walk_turn(pose: _Pose, t: float, amp: dict[str, float]) -> tuple[float, float]:
    turn = math.pi * min(1.0, max(0.0, (t - 0.4) / 2.0))
    turn = 0.5 * math.pi * (1 - math.cos(turn))   # eases in and out over 2 s
    walk = min(1.0, t / 0.4)
    _steps(pose, t, walk * amp["steps"] * 1.3)
    return amp["turn_sign"] * turn, walk * 0.45


def _squat(pose: _Pose, t: float, amp: dict[str, float]) -> tuple[float, float]:
    down = amp["knees"] * _cycle(t, 0.5)
    for side, sign in SIDES:
        pose.add(f"{side}_hip", 0, -1.1 * down)
        pose.add(f"{side}_knee", 0, 1.9 * down)
        pose.add(f"{side}_ankle", 0, -0.55 * down)
        pose.add(f"{side}_shoulder", 0, -1.2 * down)
        pose.add(f"{side}_shoulder", 2, sign * 0.4 * down)
    pose.add("spine1", 0, 0.25 * down)
    return 0.0, 0.0


def _arms_cross(pose: _Pose, t: float, amp: dict[str, float]) -> tuple[float, float]:
    cross = amp["arms"] * _cycle(t, 0.7)
    for side, sign in SIDES:
        pose.add(f"{side}_shoulder", 2, sign * 0.75 * cross)
        pose.add(f"{side}_shoulder", 1, -sign * 1.45 * cross)
        pose.add(f"{side}_shoulder", 0, (0.1 if side == "left" else -0.1) * cross)
        pose.add(f"{side}_elbow", 1, -sign * 0.5 * cross)
    return 0.0, 0.0


LIBRARY: dict[str, Motion] = {"capture": _capture, "arm_raise": _arm_raise,
                              "jumping_jack": _jumping_jack, "walk_turn": _walk_turn,
                              "squat": _squat, "arms_cross": _arms_cross}


def first_pose_offset(name: str, index: dict[str, int]) -> np.ndarray:
    """(K, 3) constant offset from the A-pose of the first pose ``name``."""
    pose = _Pose(index)
    for side, sign in SIDES:
        if name == "t_pose":
            pose.add(f"{side}_shoulder", 2, sign * 0.8)
        elif name == "arms_down":
            pose.add(f"{side}_shoulder", 2, -sign * 0.55)
    if name == "mid_step":
        pose.add("left_hip", 0, -0.4)
        pose.add("left_knee", 0, 0.25)
        pose.add("right_hip", 0, 0.3)
        pose.add("right_ankle", 0, 0.15)
    return pose.rot


def capture_motion(joint_names: tuple[str, ...], a_pose: np.ndarray, num_frames: int,
                   fps: float, rng: np.random.Generator, motion: str = "capture",
                   speed: float = 1.0, start: float = 0.0, first_pose: str = "a_pose"
                   ) -> tuple[np.ndarray, np.ndarray, float]:
    """Poses (T, 3K) axis-angle (the root turned to a random facing), root offsets (T, 3) in
    metres (the drift of the steps, in the walking direction) and the facing angle (rad about
    +Y) of frame 0.

    Args:
        joint_names: SMPL joint names of the model.
        a_pose: (3K,) the model's A-pose (the pose prior mean).
        motion: a name of :data:`MOTIONS`; ``speed`` scales time, ``start`` (s, natural
            speed) is where the take begins, ``first_pose`` one of :data:`FIRST_POSES`.
    """
    index = {n: i for i, n in enumerate(joint_names)}
    yaw = float(rng.uniform(0, 2 * math.pi))
    amp = {k: float(rng.uniform(0.7, 1.3)) for k in ("arms", "knees", "twist", "steps")}
    amp["shift"] = float(rng.uniform(-0.15, 0.15))
    amp["turn_sign"] = 1.0 if amp["twist"] > 1.0 else -1.0
    move = LIBRARY[motion]
    base = a_pose.reshape(-1, 3) + first_pose_offset(first_pose, index)
    poses = np.zeros((num_frames, len(joint_names), 3))
    drift = np.zeros((num_frames, 3))
    heading = np.zeros(num_frames)
    position = np.zeros(3)
    for k in range(num_frames):
        t = start + speed * k / fps
        pose = _Pose(index)
        turn, forward_speed = move(pose, t, amp)
        heading[k] = turn
        if k > 0:   # the root moves along its heading at the motion's speed
            position += speed * forward_speed / fps * np.array(
                [math.sin(turn), 0.0, math.cos(turn)])
        drift[k] = position
        poses[k] = base + pose.rot
    from scipy.spatial.transform import Rotation

    facing = Rotation.from_rotvec([0.0, yaw, 0.0])
    root = index["pelvis"]
    turns = Rotation.from_rotvec(heading[:, None] * np.array([[0.0, 1.0, 0.0]]))
    poses[:, root] = (facing * turns * Rotation.from_rotvec(poses[:, root])).as_rotvec()
    return poses.reshape(num_frames, -1), facing.apply(drift), yaw


def hand_speed(joints: np.ndarray, joint_names: tuple[str, ...]) -> np.ndarray:
    """(T-1,) the larger of the two hands' displacement between consecutive frames, metres,
    from posed joints (T, K, 3)."""
    hands = [joint_names.index(n) for n in ("left_wrist", "right_wrist")]
    step = np.linalg.norm(np.diff(joints[:, hands], axis=0), axis=-1)
    return step.max(axis=1)
