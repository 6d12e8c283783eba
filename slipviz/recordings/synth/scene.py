"""What happens in a trial: the object, the robot's motion, and the timing of the drop.

Everything here is shared by the sensor models, so F/T, audio, cameras and joints
agree on when the gripper opens, when the object leaves it and when it hits the floor.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slipviz.recordings.synth.params import TrialSpec
from slipviz.recordings.types import OBJECTS

GRAVITY = 9.81
AIR_DENSITY = 1.2  # kg/m^3
DRAG_COEFFICIENT = 1.0  # a flat face falling
#: Internal simulation rate of the motion (s^-1): every sensor interpolates from it.
MOTION_RATE = 1000


@dataclass(frozen=True)
class ObjectModel:
    name: str
    weight_g: float
    size_m: tuple[float, float]  # width, height as seen by the cameras
    shape: str  # box, bag, blob, cylinder, disk, bar
    color: tuple[int, int, int]  # RGB
    accent: tuple[int, int, int]  # label / stripes / felt
    # impact timbre: modal frequencies (Hz), decay (s), loudness (peak), noise share, bounces
    modes_hz: tuple[float, ...]
    decay_s: float
    loudness: float
    noise_share: float
    bounces: int
    texture_clip: str  # impacts/ clip layered under the modes

    @property
    def mass_kg(self) -> float:
        return self.weight_g / 1000.0

    @property
    def terminal_mps(self) -> float:
        """Terminal fall speed, flat face down: sqrt(2 m g / (rho Cd A)); light, wide objects (plate, bag) fall slower."""
        area = self.size_m[0] * self.size_m[1]
        return float(np.sqrt(2 * self.mass_kg * GRAVITY / (AIR_DENSITY * DRAG_COEFFICIENT * area)))


def fall_distance(obj: ObjectModel, since_s):
    """Metres fallen `since_s` after release, with quadratic air drag."""
    v = obj.terminal_mps
    since = np.maximum(since_s, 0.0)
    return v * v / GRAVITY * np.log(np.cosh(GRAVITY * since / v))


def fall_time(obj: ObjectModel, height_m: float) -> float:
    """Seconds to fall `height_m` with quadratic air drag (inverse of fall_distance)."""
    v = obj.terminal_mps
    return float(v / GRAVITY * np.arccosh(np.exp(height_m * GRAVITY / (v * v))))


_OBJECT_LOOKS = {
    # name: size, shape, colour, accent, modes, decay, loudness, noise share, bounces, texture
    "cracker_box": ((0.16, 0.21), "box", (200, 30, 30), (250, 210, 40), (110.0, 240.0, 530.0), 0.05, 0.45, 0.5, 0, "tap"),
    "cookies": ((0.12, 0.15), "bag", (230, 140, 40), (120, 60, 20), (2500.0, 4100.0), 0.03, 0.06, 0.9, 0, "friction0"),
    "furry_toy": ((0.12, 0.15), "blob", (150, 100, 60), (90, 60, 40), (70.0, 140.0), 0.02, 0.015, 0.7, 0, "friction1"),
    "book": ((0.15, 0.22), "box", (30, 60, 160), (230, 230, 230), (90.0, 185.0, 320.0), 0.045, 0.55, 0.45, 0, "tap"),
    "metal_cup": ((0.08, 0.10), "cylinder", (190, 190, 200), (120, 120, 130), (1250.0, 2700.0, 4350.0, 6150.0), 0.5, 0.5, 0.15, 1, "130921_laptopmic-dell_tap_channel0_chunk200_aug0"),
    "plastic_plate": ((0.20, 0.20), "disk", (120, 200, 120), (90, 170, 90), (620.0, 1480.0, 2900.0), 0.05, 0.3, 0.35, 3, "130921_laptopmic-dell_tap_channel0_chunk204_aug3"),
    "eraser": ((0.12, 0.05), "bar", (30, 30, 30), (235, 235, 225), (900.0, 2250.0), 0.012, 0.05, 0.5, 0, "tap"),
    "plastic_bottle": ((0.07, 0.23), "cylinder", (150, 200, 235), (40, 90, 200), (180.0, 430.0, 960.0), 0.08, 0.45, 0.35, 1, "130921_laptopmic-dell_tap_channel0_chunk204_aug3"),
}

OBJECT_MODELS: dict[str, ObjectModel] = {
    name: ObjectModel(name, OBJECTS[name], *look) for name, look in _OBJECT_LOOKS.items()
}


@dataclass(frozen=True)
class TrialTiming:
    """Seconds from the start of the recording."""

    duration_s: float
    gripper_open_s: float  # command sent, fingers start to open
    release_s: float  # object leaves the fingers (never, when failed: kept for the record)
    impact_s: float  # object hits the floor
    fall_height_m: float
    failed: bool

    def truth(self) -> dict:
        return {
            "gripper_open_s": round(self.gripper_open_s, 6),
            "release_s": None if self.failed else round(self.release_s, 6),
            "impact_s": None if self.failed else round(self.impact_s, 6),
            "fall_height_m": round(self.fall_height_m, 4),
            "failed": self.failed,
        }


def make_timing(spec: TrialSpec) -> TrialTiming:
    p, rng = spec.params, spec.rng("timing")
    jitter = min(p.open_jitter_s, 0.2 * p.duration_s)
    open_s = p.duration_s - p.post_open_s + rng.uniform(-jitter, jitter)
    obj = OBJECT_MODELS[spec.object]
    # light objects cling to the soft finger pads: too little weight to pull them free at once
    lightness = float(np.clip((p.cling_below_g - obj.weight_g) / p.cling_below_g, 0.0, 1.0))
    release_s = open_s + rng.uniform(*p.release_delay_s) + lightness * rng.uniform(*p.cling_s)
    height = rng.uniform(*p.drop_height_m)
    impact_s = release_s + fall_time(obj, height)
    # the recording stops ~0.5 s after the command, a little later when the impact would be cut off
    end_s = max(open_s + p.post_open_s, impact_s + 0.03) + rng.uniform(0.0, 0.05)
    return TrialTiming(float(end_s), float(open_s), float(release_s), float(impact_s), float(height), spec.failed)


@dataclass(frozen=True)
class Motion:
    """The base's motion on a 1 kHz grid, in the robot's start frame."""

    t: np.ndarray  # (n,) seconds
    pose: np.ndarray  # (n, 3) x, y [m], yaw [rad]
    velocity: np.ndarray  # (n, 3)
    gripper_accel: np.ndarray  # (n, 3) world acceleration at the gripper [m/s^2], motion only
    vibration: np.ndarray  # (n, 3) base/motor vibration at the gripper [m/s^2]
    activity: np.ndarray  # (n,) 0..1, how hard the motors work (audio hum, camera shake)
    moving: bool

    def at(self, times_s: np.ndarray, what: str) -> np.ndarray:
        """Nearest-grid lookup of a field at arbitrary times."""
        idx = np.clip(np.rint(np.asarray(times_s) * MOTION_RATE).astype(np.int64), 0, len(self.t) - 1)
        return getattr(self, what)[idx]


def _band_noise(rng: np.random.Generator, n: int, lo_hz: float, hi_hz: float, rate: float, dims: int) -> np.ndarray:
    """Unit-RMS noise limited to [lo, hi] Hz (FFT mask: cheap and exact)."""
    spec = np.fft.rfft(rng.standard_normal((dims, n)), axis=1)
    freqs = np.fft.rfftfreq(n, 1 / rate)
    spec[:, (freqs < lo_hz) | (freqs > hi_hz)] = 0
    out = np.fft.irfft(spec, n=n, axis=1).T
    return out / max(float(out.std()), 1e-12)


def make_motion(spec: TrialSpec, timing: TrialTiming) -> Motion:
    p, rng = spec.params, spec.rng("motion")
    n = int(np.ceil(timing.duration_s * MOTION_RATE)) + 1
    t = np.arange(n) / MOTION_RATE
    moving = spec.condition != "standing"
    velocity = np.zeros((n, 3))
    if moving:
        start, ramp = rng.uniform(0.1, 0.4), rng.uniform(*p.ramp_s)
        x = np.clip((t - start) / ramp, 0, 1)
        profile = x * x * (3 - 2 * x)  # smoothstep: finite jerk, like a velocity controller
        wobble = 1 + p.speed_wobble * sum(
            rng.uniform(0.3, 1.0) * np.sin(2 * np.pi * rng.uniform(0.4, 2.5) * t + rng.uniform(0, 2 * np.pi))
            for _ in range(3)
        ) / 2
        speed = profile * wobble
        if spec.pattern == "forward":
            velocity[:, 0] = rng.uniform(*p.speed_mps) * speed
        elif spec.pattern == "backward":
            velocity[:, 0] = -rng.uniform(*p.speed_mps) * speed
        elif spec.pattern == "sideways":
            velocity[:, 1] = rng.choice([-1.0, 1.0]) * rng.uniform(*p.speed_mps) * speed
        else:  # rotation in place
            velocity[:, 2] = rng.choice([-1.0, 1.0]) * rng.uniform(*p.yaw_rate_rps) * speed
    dt = 1.0 / MOTION_RATE
    yaw = np.cumsum(velocity[:, 2]) * dt
    c, s = np.cos(yaw), np.sin(yaw)
    vx_world = c * velocity[:, 0] - s * velocity[:, 1]
    vy_world = s * velocity[:, 0] + c * velocity[:, 1]
    pose = np.stack([np.cumsum(vx_world) * dt, np.cumsum(vy_world) * dt, yaw], axis=1)
    accel_base = np.gradient(velocity, dt, axis=0)
    # at the gripper (robot frame): linear base acceleration, plus tangential and centripetal terms of rotation
    r = p.gripper_radius_m
    w, w_dot = velocity[:, 2], accel_base[:, 2]
    gripper_accel = np.zeros((n, 3))
    gripper_accel[:, 0] = accel_base[:, 0] - w * w * r
    gripper_accel[:, 1] = accel_base[:, 1] + w_dot * r
    ref_speed = max(p.speed_mps[1], p.yaw_rate_rps[1] * r)
    activity = np.clip(np.hypot(np.hypot(velocity[:, 0], velocity[:, 1]), velocity[:, 2] * r) / ref_speed, 0, 1)
    level = p.ft_vibration_mps2 * activity + p.ft_standing_vibration_mps2
    vibration = _band_noise(rng, n, 4.0, 45.0, MOTION_RATE, 3) * level[:, None] * np.array([1.0, 0.8, 1.2])
    # the compliant arm sways slowly while the base drives: the main masker of the load step
    vibration += _band_noise(rng, n, 0.3, 3.0, MOTION_RATE, 3) * (p.ft_sway_mps2 * activity)[:, None] * np.array([1.0, 1.0, 0.7])
    return Motion(t, pose, velocity, gripper_accel * p.ft_inertia_gain, vibration, activity, moving)
