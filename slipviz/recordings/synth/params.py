"""Every knob of the generator in one place.

`SynthParams` holds the strengths of the slip evidence and of its maskers per
modality, so the detector's behaviour on generated data can be calibrated
against the paper (multimodal > single sensors, motion and disturbance hurt,
light objects hardest) without touching the signal code. `TrialSpec` names one
trial; everything random in it comes from its own seed.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field, replace

import numpy as np

GENERATOR_VERSION = "slipviz-synth 6"

#: 2020-09-13 ROS time: generated stamps look like a real recording session.
BASE_EPOCH_NS = 1_600_000_000 * 1_000_000_000
#: Clock gap between consecutive trials of a set (a trial plus resetting the robot).
TRIAL_CLOCK_GAP_NS = 60 * 1_000_000_000


@dataclass(frozen=True)
class SynthParams:
    # --- timing (paper protocol: move, open at ~5 s, stop 0.5 s later) ---
    duration_s: float = 5.5  # nominal recording length
    post_open_s: float = 0.5  # recording continues this long after the gripper command
    open_jitter_s: float = 0.2  # +- on the opening time
    gripper_open_time_s: float = 0.3  # hand_motor_joint travel closed -> open
    release_delay_s: tuple[float, float] = (0.0, 0.02)  # command -> object leaves the fingers (grip force relaxes at once;
    # the real tables show half the load gone in the first labelled row)
    drop_height_m: tuple[float, float] = (0.68, 0.76)  # gripper height above the floor
    cling_below_g: float = 60.0  # objects lighter than this cling to the finger pads after the opening ...
    cling_s: tuple[float, float] = (0.05, 0.3)  # ... for up to this long (scaled by how light they are)

    # --- motion (moving and disturbance conditions) ---
    speed_mps: tuple[float, float] = (0.12, 0.25)  # base translation speed
    yaw_rate_rps: tuple[float, float] = (0.25, 0.5)  # in-place rotation
    ramp_s: tuple[float, float] = (0.6, 1.0)  # acceleration phase
    speed_wobble: float = 0.15  # relative low-frequency speed variation
    gripper_radius_m: float = 0.55  # gripper distance from the base's rotation axis

    # --- force-torque ---
    ft_noise_n: float = 0.15  # white sensor noise (N), torques scaled by 0.02 m
    ft_bias_n: tuple[float, float, float] = (2.1, -1.4, 5.6)  # raw sensor offset
    hand_mass_kg: float = 0.58  # the hand's own weight on the raw wrench
    ft_vibration_mps2: float = 0.9  # RMS acceleration of base/motor vibration while moving
    ft_standing_vibration_mps2: float = 0.05
    ft_sway_mps2: float = 1.3  # RMS low-frequency arm sway while moving (0.3-3 Hz): masks the load step
    ft_inertia_gain: float = 2.5  # arm compliance amplifies base accelerations at the wrist
    ft_drift_n: float = 0.2  # slow thermal drift over a trial
    release_fall_s: tuple[float, float] = (0.01, 0.03)  # load falls off over tens of ms
    ringing_hz: tuple[float, float] = (12.0, 22.0)  # arm ringing after the load leaves
    ringing_gain: float = 0.35  # ringing amplitude as a fraction of the load step
    ringing_decay_s: float = 0.08
    failed_load_kept: tuple[float, float] = (0.8, 0.97)  # share of the load a failed trial keeps

    # --- audio ---
    audio_rate: int = 16_000
    audio_channels: int = 1
    audio_chunk_frames: int = 1024
    audio_coding: str = "wave"  # wave (S16LE PCM) or mp3 (audio_capture's default)
    room_tone_rms: float = 0.004
    motor_hum_rms: float = 0.06  # base motors / wheels while moving (scaled by speed)
    bump_rate_hz: float = 8.0  # knocks per second at full motor activity (floor joints, cable chain)
    bump_level: tuple[float, float] = (0.03, 0.2)  # their peak
    standing_hum_rms: float = 0.002  # servo hum while holding still
    gripper_whir_rms: float = 0.06  # hand motor during opening: HSR's hand is clearly audible in a quiet room
    impact_gain: float = 1.5  # global loudness of floor impacts (real tables: pre-drop rows ~45 dB below the trial's loudest frame)
    # people talking and the monitor's videos, 2-3 m from the head microphone against ~1 m for the impact (1/r):
    # synth 3's levels buried the book's impact (microphone AUROC .54 in disturbance against .65 in Table II)
    speech_rms: tuple[float, float] = (0.008, 0.02)  # people talking (disturbance)
    music_rms: tuple[float, float] = (0.005, 0.015)  # monitor playing videos (disturbance)
    household_rms: float = 0.007  # kitchen / cafe noise (disturbance)
    # the HSR head microphone's response in the lab (dB at these frequencies, log-interpolated), fitted once to
    # the mean log-mel spectrum of the authors' real tables (aggregate: 16 numbers, two fixed-point steps on the mean MFCCs, see benchmarks/calibrate.py)
    mic_eq_hz: tuple[float, ...] = (50.0, 72.0, 103.0, 147.0, 211.0, 302.0, 433.0, 620.0, 889.0, 1274.0, 1825.0, 2615.0, 3747.0, 5369.0, 7694.0, 11025.0)
    mic_eq_db: tuple[float, ...] = (4.9, 4.6, 4.1, 3.1, 1.6, -0.2, -1.7, -1.4, -1.5, -2.7, -1.3, 0.7, 3.7, -2.9, -3.4, -7.8)
    # ... and its finer shape over the mel scale, given as the shift it adds to MFCCs 1-12 (the authors' layout): under
    # a dB of ripple the 16 knots cannot draw. Fitted by `calibrate.py --fit-mic 7,3` (one step from none): the KS
    # ratios to the real tables' MFCCs on seed 2021, not fitted, went from 18 to 21 of 33 features within 1.5x
    mic_cepstrum_db: tuple[float, ...] = (7.0, -6.0, 3.5, -0.5, 1.5, -0.5, 2.5, -2.25, 0.5, 0.75, -2.25, 1.0)

    # --- cameras ---
    width: int = 160
    height: int = 120
    hand_rate_hz: float = 30.0
    head_rate_hz: float = 30.0
    jpeg_quality: int = 85
    depth_png_level: int = 1  # zlib level of compressedDepth PNGs: 1 is fast, 6+ saves ~10 % for the demo set
    compressed: bool = True  # JPEG colour, compressedDepth PNG depth
    hand_distance_m: float = 0.15  # held object's centre to the hand camera in the palm
    hand_object_px: tuple[float, float] = (0.25, 0.5)  # the held object's width in the hand view, in image widths
    hand_grasp_row: float = 0.62  # where the held object's centre sits in the hand view, in image heights
    hand_background_px_per_m: float = 3.0  # background shift per metre travelled, in image widths
    head_background_px_per_m: float = 0.5
    rotation_px_per_rad: float = 0.9  # in image widths
    camera_shake_px: float = 1.2  # vibration of the view while moving (at 160 px width)
    image_noise: float = 2.5  # sensor noise, grey levels
    lighting_jitter: float = 0.05  # per-trial relative brightness variation (one lab, lights on)
    tint_jitter: float = 0.015  # per-trial white-balance variation per channel
    pose_jitter_m: float = 0.03  # the robot is put back at the start spot within a few cm ...
    pose_jitter_rad: float = 0.03  # ... and a few degrees: the whole view shifts a little per trial
    grasp_jitter: float = 0.03  # object position in the hand, in image widths
    furniture: tuple[int, int] = (4, 7)  # pieces standing in the room (depth structure that motion scrolls)
    people_depth_m: tuple[float, float] = (0.4, 0.9)  # disturbance: how far people walk from the head camera: they
    # walk around the robot, many brush past between its head and its hand (nearer than the arm: they hide it and the drop)
    monitor_on: bool = True  # disturbance: monitor with video-like content
    people: tuple[int, int] = (5, 8)  # disturbance: people walking past and around the robot, talking (synth 4: 4-7)
    people_speed_mps: tuple[float, float] = (0.2, 0.8)  # their walking speed: strolling while talking
    people_gait: bool = True  # people walk like people: legs and arms swing, the body bobs, and they come
    # nearer or go away while crossing (rigid cut-outs at a fixed distance are easy to learn as normal)
    people_heading_rad: float = 0.8  # their path's angle to the image plane, at most
    depth_hole_fraction: float = 0.01  # random invalid depth pixels
    depth_min_range_m: float = 0.5  # the Xtion's structured light reads 0 closer than this (a person brushing past)
    # --- what motion and disturbance do to the images (calibrated against the paper's Table II) ---
    exposure_s: float = 0.04  # indoor exposure time: the background smears by its scroll over this time
    shake_blur: float = 1.0  # extra blur (px at 160 wide) per m/s^2 of arm vibration while moving
    auto_exposure_swing: float = 0.4  # relative gain hunting of the auto exposure while the view scrolls
    auto_exposure_standing: float = 0.01  # ... and with a still view
    hand_sideways_fraction: float = 0.3  # share of trials where the object tumbles out of the hand view sideways
    hand_occlusion: tuple[float, float] = (0.0, 0.45)  # share of the hand view (from the bottom) hidden by the palm
    hand_people: bool = True  # disturbance: people walking by also cross the hand camera's view of the room
    hand_metering: float = 0.8  # how strongly the hand camera's auto exposure follows the view's mean brightness
    people_shadow: float = 0.5  # share of the room light a person brushing past the hand keeps off it
    monitor_light: float = 0.2  # disturbance: the monitor's video changes the room's light by this share
    monitor_colour: float = 0.25  # ... and tints the near scene per shot, by this share per channel on its side
    depth_motion_noise: float = 5.0  # depth noise grows by this factor at full motor activity
    depth_motion_holes: float = 0.15  # invalid depth share added at full activity (IR pattern smears)
    depth_edge_holes: float = 0.5  # invalid share of pixels on depth edges of moving people

    # USB camera streams on a busy robot: the hand camera's frames arrive late, and both cameras drop runs
    # of frames (the reader then repeats the last one) more often while the base drives (navigation load)
    hand_latency_s: tuple[float, float] = (0.02, 0.1)  # image content lags its stamp
    freeze_rate_hz: tuple[float, float] = (0.1, 0.9)  # hand camera: frame-drop runs per second standing / at full
    # activity (its USB bus is nearly idle while the base stands still)
    head_freeze_rate_hz: tuple[float, float] = (0.2, 1.2)  # head RGB-D: its driver also drops under the robot's CPU load
    freeze_s: tuple[float, float] = (0.15, 0.7)  # length of one run

    # --- joints ---
    joint_rate_hz: float = 50.0
    ft_rate_hz: float = 100.0
    rate_jitter_s: float = 0.0015  # stamp jitter of every stream

    def with_(self, **changes) -> "SynthParams":
        return replace(self, **changes)


@dataclass(frozen=True)
class TrialSpec:
    object: str
    pattern: str
    condition: str
    index: int  # repeat index within (object, pattern, condition)
    seed: int  # the set's seed; the trial's own stream derives from it and the names
    ordinal: int = 0  # position in the set: spaces the trials on the clock
    failed: bool = False
    params: SynthParams = field(default_factory=SynthParams)

    @property
    def trial_id(self) -> str:
        return f"{self.object}-{self.pattern}-{self.condition}-{self.index:03d}-s{self.seed}"

    @property
    def start_ns(self) -> int:
        return BASE_EPOCH_NS + self.ordinal * TRIAL_CLOCK_GAP_NS

    def scene_rng(self, stream: str) -> np.random.Generator:
        """A generator shared by every trial of the set: the lab (room, camera poses) and each object's look.

        The paper recorded every trial in one lab with the same objects, so the
        room must not change from trial to trial, only the robot's start pose,
        the grasp and the lighting a little (drawn from `rng`).
        """
        key = zlib.crc32(f"scene/{stream}".encode())
        return np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, key]))

    def rng(self, stream: str) -> np.random.Generator:
        """An independent generator per signal, so changing one modality leaves the others as they were."""
        key = zlib.crc32(f"{self.trial_id}/{stream}".encode())
        return np.random.default_rng(np.random.SeedSequence([self.seed & 0xFFFFFFFF, key]))
