"""When did the robot let go? Drop time from the gripper, the hand joint or the F/T step.

Sources in order of trust: the gripper command (the protocol opens the gripper
on purpose, so the command *is* the drop), the measured opening of the gripper
joint, and last the force step when the object leaves the hand (unreliable for
light objects, which then get source "none").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slipviz.recordings.types import grams_force

#: how far (rad) above the closed position counts as "opening"
OPEN_MARGIN_RAD = 0.2
#: without a closed reference, a command above this (rad) counts as "open" (HSR hand: about -0.8 closed .. 1.2 open)
OPEN_ABSOLUTE_RAD = 0.5
#: the force step must be at least this large (grams-force) ...
MIN_STEP_GRAMS = 15.0
#: ... and this many times the robust noise of the force signal
STEP_NOISE_FACTOR = 6.0
BEFORE_S = 0.5  # window before a candidate drop
SETTLE_S = 0.3  # the object is gone within this time
AFTER_S = 0.5  # window after settling


@dataclass(frozen=True)
class DropDetection:
    drop_ns: int | None
    source: str  # gripper_command, hand_motor_joint, ft_weight or none
    gripper_open_ns: int | None
    detail: str


def _closed_position(recording) -> float | None:
    joints = recording.joints()
    joint = recording.profile.gripper_joint if hasattr(recording, "profile") else "hand_motor_joint"
    if joint not in joints.names:
        return None
    position, _ = joints.joint(joint)
    position = position[np.isfinite(position)]
    if len(position) == 0:
        return None
    return float(np.median(position[: max(1, min(len(position), 5))]))


def from_gripper_command(recording, closed: float | None) -> tuple[int, str] | None:
    commands = recording.gripper_commands()
    if len(commands.values) == 0:
        return None
    start = recording.meta.start_ns if hasattr(recording, "meta") else None
    for i, (stamp, target) in enumerate(zip(commands.stamps_ns, commands.values)):
        if start is not None and stamp < start:
            continue
        reference = closed
        if reference is None and i > 0:
            reference = float(np.min(commands.values[:i]))
        opening = target > reference + OPEN_MARGIN_RAD if reference is not None else target > OPEN_ABSOLUTE_RAD
        if opening:
            ref = "absolute threshold" if reference is None else f"closed {reference:.2f} rad"
            return int(stamp), f"gripper command to {target:.2f} rad ({ref})"
    return None


def from_joint(recording, closed: float | None) -> tuple[int, str] | None:
    if closed is None:
        return None
    joints = recording.joints()
    position, _ = joints.joint(recording.profile.gripper_joint)
    above = np.isfinite(position) & (position > closed + OPEN_MARGIN_RAD)
    # two consecutive samples above the threshold, so a single glitch does not count
    confirmed = above[:-1] & above[1:] if len(above) > 1 else above
    hits = np.flatnonzero(confirmed)
    if len(hits) == 0:
        return None
    i = int(hits[0])
    return int(joints.stamps_ns[i]), f"{recording.profile.gripper_joint} rose to {position[i]:.2f} rad (closed {closed:.2f})"


def force_step(stamps_ns: np.ndarray, force: np.ndarray) -> tuple[int, float, float] | None:
    """(onset ns, step grams-force, noise grams-force) of the largest lasting force step, or None.

    A step must persist: the median force AFTER_S after settling differs from the
    median BEFORE_S before, so motion transients do not count.
    """
    if len(stamps_ns) < 10:
        return None
    grams = grams_force(np.asarray(force, dtype=np.float64)[:, :3])
    t = (np.asarray(stamps_ns, np.int64) - int(stamps_ns[0])) / 1e9
    if t[-1] < BEFORE_S + SETTLE_S + AFTER_S:
        return None
    diffs = np.diff(grams, axis=0)
    noise = float(np.linalg.norm(1.4826 * np.median(np.abs(diffs - np.median(diffs, axis=0)), axis=0)) / np.sqrt(2))
    # windows in samples from the median sample interval: vectorised rolling medians, no per-sample loop
    dt = float(np.median(np.diff(t)))
    if dt <= 0:
        return None
    n_before = max(1, int(round(BEFORE_S / dt)))
    n_settle = max(1, int(round(SETTLE_S / dt)))
    n_after = max(1, int(round(AFTER_S / dt)))
    n = len(t)
    if n < n_before + n_settle + n_after:
        return None
    windows = np.lib.stride_tricks.sliding_window_view
    before_med = np.median(windows(grams, n_before, axis=0), axis=-1)  # row k: samples k .. k+n_before-1
    after_med = np.median(windows(grams, n_after, axis=0), axis=-1)
    # candidate i (last sample "before"): before window ends at i, after window starts at i + n_settle
    first, last = n_before - 1, n - n_settle - n_after
    candidates = np.arange(first, last + 1)
    steps = np.linalg.norm(after_med[candidates + n_settle] - before_med[candidates - n_before + 1], axis=1)
    best_k = int(np.argmax(steps))
    best = int(candidates[best_k])
    step = float(steps[best_k])
    if step < max(MIN_STEP_GRAMS, STEP_NOISE_FACTOR * noise):
        return None
    # onset: first sample near the best candidate whose smoothed force moved half the step away
    before = before_med[best - n_before + 1]
    kernel = 5
    pad = np.pad(grams, ((kernel // 2, kernel // 2), (0, 0)), mode="edge")
    smooth = np.median(windows(pad, kernel, axis=0), axis=-1)
    moved = np.linalg.norm(smooth - before, axis=1) > step / 2
    window = (t >= t[best] - BEFORE_S) & (t <= t[best] + SETTLE_S + AFTER_S)
    hits = np.flatnonzero(moved & window)
    onset = int(hits[0]) if len(hits) else best
    return int(stamps_ns[onset]), step, noise


def from_force(recording) -> tuple[int, str] | None:
    if not recording.has("wrench"):
        return None
    series = recording.wrench()
    found = force_step(series.stamps_ns, series.values)
    if found is None:
        return None
    onset, step, noise = found
    return onset, f"force step of {step:.0f} g (noise {noise:.1f} g)"


def detect_drop(recording) -> DropDetection:
    """Drop time of a recording from the most trusted source available."""
    closed = _closed_position(recording)
    command = from_gripper_command(recording, closed)
    joint = from_joint(recording, closed)
    if command is not None:
        return DropDetection(command[0], "gripper_command", command[0], command[1])
    if joint is not None:
        return DropDetection(joint[0], "hand_motor_joint", joint[0], joint[1])
    force = from_force(recording)
    if force is not None:
        return DropDetection(force[0], "ft_weight", None, force[1])
    return DropDetection(None, "none", None, "no gripper command, no gripper opening, no clear force step")
