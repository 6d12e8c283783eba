"""Joint states (/hsrb/joint_states) and the gripper command.

hand_motor_joint holds at a grasp angle set by the object's size, then opens to
OPEN_RAD over `gripper_open_time_s` after the command; the wheel joints follow
the base's motion; the arm holds its carrying pose with a little sway.
"""

from __future__ import annotations

import numpy as np

from slipviz.recordings.profile import GRIPPER_JOINT
from slipviz.recordings.synth.params import TrialSpec
from slipviz.recordings.synth.scene import Motion, ObjectModel, TrialTiming

OPEN_RAD = 1.0
WHEEL_RADIUS_M = 0.04
WHEEL_TRACK_M = 0.266

JOINT_NAMES: tuple[str, ...] = (
    "arm_lift_joint",
    "arm_flex_joint",
    "arm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
    "head_pan_joint",
    "head_tilt_joint",
    GRIPPER_JOINT,
    "hand_l_spring_proximal_joint",
    "hand_r_spring_proximal_joint",
    "base_roll_joint",
    "base_l_drive_wheel_joint",
    "base_r_drive_wheel_joint",
)


def grasp_angle(obj: ObjectModel) -> float:
    """Closed-on-the-object angle: wider grasps leave the fingers further apart."""
    return float(np.clip(-0.05 + 3.0 * min(obj.size_m), -0.05, 0.6))


def gripper_position(t: np.ndarray, closed: float, timing: TrialTiming, travel_s: float) -> np.ndarray:
    x = np.clip((t - timing.gripper_open_s) / travel_s, 0.0, 1.0)
    return closed + (OPEN_RAD - closed) * x * x * (3 - 2 * x)


def joint_states(
    spec: TrialSpec, obj: ObjectModel, timing: TrialTiming, motion: Motion, stamps_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, velocity, effort), each (n, len(JOINT_NAMES))."""
    p, rng = spec.params, spec.rng("joints")
    n = len(stamps_s)
    pose = np.array([0.25, -0.45, 0.0, -1.12, 0.0, 0.0, -0.55]) + rng.normal(0, 0.02, 7)
    position = np.zeros((n, len(JOINT_NAMES)))
    effort = np.zeros_like(position)
    sway = motion.at(stamps_s, "vibration")[:, :2] * 0.002
    position[:, :7] = pose[None, :] + rng.normal(0, 2e-4, (n, 7))
    position[:, 1] += sway[:, 0]
    position[:, 3] += sway[:, 1]
    closed = grasp_angle(obj) + rng.normal(0, 0.01)
    grip = gripper_position(stamps_s, closed, timing, p.gripper_open_time_s)
    position[:, 7] = grip + rng.normal(0, 5e-4, n)
    opened = (grip - closed) / (OPEN_RAD - closed)
    position[:, 8] = (1 - opened) * 0.05 + rng.normal(0, 3e-4, n)
    position[:, 9] = (1 - opened) * 0.05 + rng.normal(0, 3e-4, n)
    velocity = motion.at(stamps_s, "velocity")
    sideways = spec.pattern == "sideways" and motion.moving
    position[:, 10] = np.pi / 2 if sideways else 0.0
    along = velocity[:, 1] if sideways else velocity[:, 0]
    left = (along - velocity[:, 2] * WHEEL_TRACK_M / 2) / WHEEL_RADIUS_M
    right = (along + velocity[:, 2] * WHEEL_TRACK_M / 2) / WHEEL_RADIUS_M
    dt = np.diff(stamps_s, prepend=stamps_s[0])
    position[:, 11] = np.cumsum(left * dt)
    position[:, 12] = np.cumsum(right * dt)
    joint_velocity = np.gradient(position, stamps_s, axis=0) if n > 1 else np.zeros_like(position)
    # grip effort: squeezing while closed, relaxed once open; arm joints carry the load
    effort[:, 7] = np.where(opened < 0.5, -0.6 - 0.002 * obj.weight_g, -0.05) + rng.normal(0, 0.01, n)
    effort[:, 1] = -8.0 - 0.01 * obj.weight_g * (1.0 if timing.failed else (stamps_s < timing.release_s)) + rng.normal(0, 0.05, n)
    return position, joint_velocity, effort
