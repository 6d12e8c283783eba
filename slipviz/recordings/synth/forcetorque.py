"""The wrist force-torque sensor (/hsrb/wrist_wrench/raw).

The sensor carries the hand and the object. In its frame (z along the fingers,
x pointing down while the arm holds the object out horizontally) gravity loads
+x. Reading = bias + R (m_hand + m_object(t)) (g - a) and the matching torques
from the lever arms, plus vibration, drift and white noise. On release the
object's share falls off over tens of ms and the arm rings (damped oscillation).
"""

from __future__ import annotations

import numpy as np

from slipviz.recordings.synth.scene import GRAVITY, Motion, ObjectModel, TrialTiming
from slipviz.recordings.synth.params import TrialSpec

FRAME_ID = "hand_palm_link"  # HSR's wrist wrench is published in the hand frame


def _rotation(tilt_rad: np.ndarray) -> np.ndarray:
    """Robot frame -> sensor frame for a forward-pointing hand, tilted by small angles."""
    base = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # sx = -z, sy = y, sz = x
    ax, ay, az = tilt_rad
    rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
    rz = np.array([[np.cos(az), -np.sin(az), 0], [np.sin(az), np.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx @ base


def attached_share(t: np.ndarray, timing: TrialTiming, fall_s: float, kept: float) -> np.ndarray:
    """1 while held, falling smoothly to 0 (or to `kept` for a failed trial) over `fall_s` after release."""
    x = np.clip((t - timing.release_s) / fall_s, 0.0, 1.0)
    smooth = x * x * (3 - 2 * x)
    end = kept if timing.failed else 0.0
    return 1.0 - (1.0 - end) * smooth


def wrench(
    spec: TrialSpec, obj: ObjectModel, timing: TrialTiming, motion: Motion, stamps_s: np.ndarray
) -> np.ndarray:
    """(n, 6) fx fy fz [N] tx ty tz [N m] at the given times (seconds from the start)."""
    p, rng = spec.params, spec.rng("ft")
    n = len(stamps_s)
    rot = _rotation(rng.normal(0.0, 0.05, 3))
    fall_s = rng.uniform(*p.release_fall_s)
    kept = rng.uniform(*p.failed_load_kept)
    share = attached_share(stamps_s, timing, fall_s, kept)

    accel = motion.at(stamps_s, "gripper_accel") + motion.at(stamps_s, "vibration")
    gravity = np.array([0.0, 0.0, -GRAVITY])
    specific = gravity[None, :] - accel  # force per kg the payload exerts on the sensor (robot frame)
    mass_hand = p.hand_mass_kg
    mass_obj = obj.mass_kg * share
    force_world = specific * (mass_hand + mass_obj)[:, None]
    force = force_world @ rot.T

    # lever arms in the sensor frame: hand COM near the sensor, object between the fingertips
    lever_hand = np.array([0.0, 0.0, 0.05])
    lever_obj = np.array([rng.normal(0, 0.01), rng.normal(0, 0.01), 0.1 + obj.size_m[1] / 4])
    torque = np.cross(lever_hand, (specific * mass_hand) @ rot.T) + np.cross(lever_obj, (specific * mass_obj[:, None]) @ rot.T)

    # ringing of the arm once the load leaves (or slips, for a failed trial)
    since = stamps_s - timing.release_s
    step = obj.mass_kg * GRAVITY * ((1 - kept) if timing.failed else 1.0)
    freq = rng.uniform(*p.ringing_hz)
    ring = np.where(
        since > 0, p.ringing_gain * step * np.exp(-since / p.ringing_decay_s) * np.sin(2 * np.pi * freq * since), 0.0
    )
    ring_dir = np.array([1.0, rng.normal(0, 0.3), rng.normal(0, 0.3)])
    force += ring[:, None] * ring_dir[None, :]
    torque += ring[:, None] * np.array([0.0, lever_obj[2], 0.0])[None, :] * 0.5

    # the fingers start moving at the command: a small jolt every trial shows, failed or not
    since_open = stamps_s - timing.gripper_open_s
    jolt = np.where((since_open > 0) & (since_open < 0.3), 0.06 * np.sin(np.pi * since_open / 0.3), 0.0)
    force[:, 2] += jolt

    drift = np.linspace(0.0, 1.0, n)[:, None] * rng.normal(0, p.ft_drift_n, 3)[None, :]
    noise_f = rng.normal(0.0, p.ft_noise_n, (n, 3))
    noise_t = rng.normal(0.0, p.ft_noise_n * 0.02, (n, 3))
    bias_f = np.asarray(p.ft_bias_n) + rng.normal(0, 0.3, 3)
    bias_t = rng.normal(0, 0.05, 3)
    return np.hstack([force + bias_f + drift + noise_f, torque + bias_t + noise_t])
