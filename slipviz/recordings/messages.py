"""The message table: every kind of ROS message slipviz reads, in one registry.

The sibling of the modality table (features/modalities): that one says what a
sensor becomes for the model, this one what its messages are on the wire. Each
:class:`MessageKind` declares the message types it accepts, the ONE decode the
bag reader, the replay and the live client use, the cheap check the bag reader
runs while indexing (images are decoded only when asked for), the type the
synthetic generator writes for it, and what the viewer plots of one message.
Nothing outside this table branches on a role's or a kind's name: callers look
the kind up (`kind_of(role)`) and call it. Adding a message kind = one entry in
KINDS below (with its roles and their HSR topics), plus the modality that reads it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from slipviz.errors import DecodeError, SlipvizError
from slipviz.recordings import decoders as dec
from slipviz.recordings.typestore import AUDIO_DATA, AUDIO_DATA_STAMPED, AUDIO_INFO
from slipviz.recordings.types import weight_grams

#: The HSR gripper joint (REFERENCE.md section 3); a topic profile may name another.
GRIPPER_JOINT = "hand_motor_joint"

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE = "sensor_msgs/msg/CompressedImage"
WRENCH_STAMPED = "geometry_msgs/msg/WrenchStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
JOINT_TRAJECTORY = "trajectory_msgs/msg/JointTrajectory"

#: viewer entities of the scalar kinds (viz.entities re-exports them; the paths are spelled here only)
FORCE = "/robot/wrist/ft/force"
TORQUE = "/robot/wrist/ft/torque"
WEIGHT = "/robot/wrist/ft/weight"
GRIPPER_POSITION = "/robot/hand/gripper/position"
GRIPPER_EFFORT = "/robot/hand/gripper/effort"
GRIPPER_COMMAND = "/robot/hand/gripper/command"
MIC_LEVEL = "/robot/mic/level"


@dataclass(frozen=True)
class DecodeContext:
    """What a decode may need beyond the message: its role and the topic profile (the gripper joint)."""

    role: str = ""
    profile: Any = None

    @property
    def gripper_joint(self) -> str:
        return getattr(self.profile, "gripper_joint", None) or GRIPPER_JOINT


@dataclass(frozen=True)
class Decoded:
    """One message, decoded: the payload (types.py conventions) and a JPEG's bytes when it was one."""

    data: Any
    jpeg: bytes | None = None
    encoding: str = ""  # an image's encoding as on the wire (rgb8, 16UC1, jpeg, png, "16UC1; compressedDepth png")


@dataclass
class ViewState:
    """What a viewer keeps per trial to plot one message (the first force reading: the weight's zero)."""

    force0: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class SynthContext:
    """What a kind's synthetic sensor sees of a generated trial (recordings/synth/generate.py builds it)."""

    msgs: Any  # synth.writer.Messages: the typestore's types, headers, serialisation
    topic: str
    start_ns: int
    end_ns: int
    release_ns: int | None  # the object leaves the fingers (None: a failed trial, it stays)
    impact_ns: int | None  # it lands
    rng: Any  # numpy Generator of this kind's own stream (the other streams' draws stay as they were)


Decode = Callable[[Any, str, DecodeContext], Decoded]
Check = Callable[[Any, str, DecodeContext], Any]
View = Callable[[Any, ViewState, DecodeContext], list]


@dataclass(frozen=True)
class MessageKind:
    """One kind of message: what it accepts, how it decodes, what the generator writes, what the viewer plots."""

    name: str
    types: tuple[str, ...]  # accepted message types (rosbags' ROS 2 style names, ROS 1 bags too)
    decode: Decode  # the one full decode (bag reader, replay, live)
    synth_type: str  # the type the synthetic generator writes for it
    #: what the bag reader keeps while indexing (default: the decoded payload); images validate only (None)
    check: Check | None = None
    #: the viewer's scalar plot of one message: [(entity, values)]; None: nothing plotted (images: `image`)
    view: View | None = None
    image: bool = False  # a camera frame: viewers log it as an image, the bag reader decodes it on demand
    depth: bool = False
    #: the recording roles of this kind and their HSR topics (candidates, first match wins; a TOML profile overrides)
    roles: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    #: logged by the offline viewer through `view` alone (kinds added after the viewer's own loggers of the paper's)
    generic_view: bool = False
    #: an opt-in synthetic sensor: (stamp_ns, message) of a generated trial (`slipviz synth --with KIND`); the
    #: paper's kinds are rendered by the generator's own scene
    synth: Callable[[SynthContext], Any] | None = None

    def index(self, msg, msgtype: str, ctx: DecodeContext) -> Any:
        if self.check is not None:
            return self.check(msg, msgtype, ctx)
        return self.decode(msg, msgtype, ctx).data

    def accepts(self, msgtype: str) -> bool:
        return msgtype in self.types


# ---------------------------------------------------------------- images


def _is_depth_message(msg, msgtype: str) -> bool:
    if msgtype == IMAGE:
        return str(msg.encoding) in dec.DEPTH_ENCODINGS
    return "compressedDepth" in str(msg.format)


def _image_check(depth: bool) -> Check:
    def check(msg, msgtype: str, ctx: DecodeContext) -> None:
        if msgtype == IMAGE:
            dec.check_image(msg)
        else:
            dec.check_compressed_image(msg)
        if _is_depth_message(msg, msgtype) != depth:
            got = "depth" if not depth else "colour"
            raise DecodeError(f"role {ctx.role} got a {got} image ({getattr(msg, 'encoding', None) or msg.format})")
        return None

    return check


def _image_decode(depth: bool) -> Decode:
    def decode(msg, msgtype: str, ctx: DecodeContext) -> Decoded:
        if msgtype == IMAGE:
            image, encoding = dec.decode_image(msg)
            if (encoding in dec.DEPTH_ENCODINGS) != depth:
                raise DecodeError(f"role {ctx.role} got a {encoding} image")
            return Decoded(image, None, encoding)
        if depth:
            image, encoding = dec.decode_compressed_depth(msg)
            return Decoded(image, None, encoding)
        image, kind, jpeg = dec.decode_compressed_image(msg)
        return Decoded(image, jpeg, kind)

    return decode


# ---------------------------------------------------------------- small messages


def _wrench(msg, msgtype: str, ctx: DecodeContext) -> Decoded:
    return Decoded(dec.decode_wrench(msg))


def _view_wrench(values, state: ViewState, ctx: DecodeContext) -> list:
    values = np.asarray(values, np.float64)
    if state.force0 is None:
        state.force0 = values[:3].copy()
    return [(FORCE, values[:3]), (TORQUE, values[3:]), (WEIGHT, [weight_grams(values[:3], state.force0)])]


def _joints(msg, msgtype: str, ctx: DecodeContext) -> Decoded:
    return Decoded(dec.decode_joint_state(msg))


def _view_joints(reading, state: ViewState, ctx: DecodeContext) -> list:
    joint = ctx.gripper_joint
    if joint not in reading.names:
        return []
    j = reading.names.index(joint)
    out = []
    for entity, value in ((GRIPPER_POSITION, reading.position[j]), (GRIPPER_EFFORT, reading.effort[j])):
        if np.isfinite(value):
            out.append((entity, [float(value)]))
    return out


def _gripper_command(msg, msgtype: str, ctx: DecodeContext) -> Decoded:
    return Decoded(dec.decode_gripper_command(msg, ctx.gripper_joint))


def _view_gripper_command(value, state: ViewState, ctx: DecodeContext) -> list:
    return [(GRIPPER_COMMAND, [float(value)])]


def _audio(msg, msgtype: str, ctx: DecodeContext) -> Decoded:
    data = dec.audio_data_bytes(msg)
    if not data:
        raise DecodeError("audio chunk is empty")
    return Decoded(data)


def _view_audio(chunk, state: ViewState, ctx: DecodeContext) -> list:
    samples = getattr(chunk, "samples", None)  # decoded samples (the online AudioChunk); raw bytes plot nothing
    if samples is None or not len(samples):
        return []
    power = float(np.mean(np.asarray(samples, np.float64) ** 2))
    return [(MIC_LEVEL, [10 * np.log10(max(power, 1e-10))])]


IMU = "sensor_msgs/msg/Imu"
IMU_ACCELERATION = "/robot/base/imu/acceleration"
IMU_ANGULAR_VELOCITY = "/robot/base/imu/angular_velocity"


def _imu(msg, msgtype: str, ctx: DecodeContext) -> Decoded:
    """sensor_msgs/Imu -> float64 (6,): linear acceleration x y z [m/s^2], angular velocity x y z [rad/s]."""
    a, w = msg.linear_acceleration, msg.angular_velocity
    values = np.array([a.x, a.y, a.z, w.x, w.y, w.z], np.float64)
    if not np.all(np.isfinite(values)):
        raise DecodeError("IMU reading holds NaN or infinite values")
    return Decoded(values)


def _synth_imu(ctx: SynthContext):
    """A 100 Hz base IMU: gravity and noise, and a jolt for 50 ms when the object hits the floor beside the base."""
    m, rng = ctx.msgs, ctx.rng
    vec, quat = m.types["geometry_msgs/msg/Vector3"], m.types["geometry_msgs/msg/Quaternion"]
    for stamp in range(ctx.start_ns, ctx.end_ns, 10_000_000):
        jolt = 3.0 if ctx.impact_ns is not None and 0 <= stamp - ctx.impact_ns < 50_000_000 else 0.0
        a = rng.normal(0.0, 0.05, 3) + [0.0, 0.0, 9.81 + jolt]
        w = rng.normal(0.0, 0.01, 3)
        yield stamp, m.types[IMU](
            header=m.header(ctx.topic, stamp, "base_imu_frame"), orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0),
            orientation_covariance=np.zeros(9), angular_velocity=vec(x=w[0], y=w[1], z=w[2]),
            angular_velocity_covariance=np.zeros(9), linear_acceleration=vec(x=a[0], y=a[1], z=a[2]),
            linear_acceleration_covariance=np.zeros(9))


def _view_imu(values, state: ViewState, ctx: DecodeContext) -> list:
    values = np.asarray(values, np.float64)
    return [(IMU_ACCELERATION, values[:3]), (IMU_ANGULAR_VELOCITY, values[3:])]


LASER_SCAN = "sensor_msgs/msg/LaserScan"
SCAN_MIN_RANGE = "/robot/base/scan/min_range"


def _laser_scan(msg, msgtype: str, ctx: DecodeContext) -> Decoded:
    """sensor_msgs/LaserScan -> float32 (beams,) ranges [m], NaN where a beam saw nothing in [range_min, range_max]."""
    ranges = np.asarray(msg.ranges, np.float32).reshape(-1)
    if ranges.size == 0:
        raise DecodeError("laser scan has no ranges")
    low, high = float(msg.range_min), float(msg.range_max)
    return Decoded(np.where(np.isfinite(ranges) & (ranges >= low) & (ranges <= high), ranges, np.float32(np.nan)))


SCAN_BEAMS = 963  # the HSR's base scan: 240 degrees


def _synth_laser_scan(ctx: SynthContext):
    """A 20 Hz base scan: walls 2-3 m away, 2 % of beams without a return, and once the object has landed it lies
    0.4 m in front of the base (20 beams)."""
    m, rng = ctx.msgs, ctx.rng
    angles = np.linspace(-2.09, 2.09, SCAN_BEAMS)
    for stamp in range(ctx.start_ns, ctx.end_ns, 50_000_000):
        ranges = (2.5 + 0.5 * np.cos(angles) + rng.normal(0.0, 0.01, SCAN_BEAMS)).astype(np.float32)
        ranges[rng.random(SCAN_BEAMS) < 0.02] = np.inf
        if ctx.impact_ns is not None and stamp >= ctx.impact_ns:
            ranges[SCAN_BEAMS // 2 - 10 : SCAN_BEAMS // 2 + 10] = 0.4
        yield stamp, m.types[LASER_SCAN](
            header=m.header(ctx.topic, stamp, "base_range_sensor_link"), angle_min=-2.09, angle_max=2.09,
            angle_increment=4.18 / (SCAN_BEAMS - 1), time_increment=0.0, scan_time=0.05, range_min=0.05,
            range_max=20.0, ranges=ranges, intensities=np.zeros(0, np.float32))


def _view_laser_scan(ranges, state: ViewState, ctx: DecodeContext) -> list:
    ranges = np.asarray(ranges, np.float64)
    return [(SCAN_MIN_RANGE, [float(np.nanmin(ranges))])] if np.isfinite(ranges).any() else []


def _audio_info(msg, msgtype: str, ctx: DecodeContext) -> Decoded:
    return Decoded(dec.AudioFormat.from_info(msg))


HEAD_RGB = {"head_rgb": ("/hsrb/head_rgbd_sensor/rgb/image_rect_color", "/hsrb/head_rgbd_sensor/rgb/image_rect_color/compressed")}
HEAD_DEPTH = {"head_depth": (
    "/hsrb/head_rgbd_sensor/depth_registered/image_rect_raw",
    "/hsrb/head_rgbd_sensor/depth_registered/image",
    "/hsrb/head_rgbd_sensor/depth_registered/image_rect_raw/compressedDepth",
)}
HAND_RGB = {"hand_rgb": ("/hsrb/hand_camera/image_raw", "/hsrb/hand_camera/image_raw/compressed")}

KINDS: dict[str, MessageKind] = {
    kind.name: kind
    for kind in (
        MessageKind("color", (IMAGE, COMPRESSED_IMAGE), _image_decode(False), IMAGE, check=_image_check(False), image=True,
                    roles={**HEAD_RGB, **HAND_RGB}),
        MessageKind("depth", (IMAGE, COMPRESSED_IMAGE), _image_decode(True), IMAGE, check=_image_check(True), image=True,
                    depth=True, roles=HEAD_DEPTH),
        MessageKind("wrench", (WRENCH_STAMPED, "geometry_msgs/msg/Wrench"), _wrench, WRENCH_STAMPED, view=_view_wrench,
                    roles={"wrench": ("/hsrb/wrist_wrench/raw", "/hsrb/wrist_wrench/compensated")}),
        MessageKind("audio", (AUDIO_DATA_STAMPED, AUDIO_DATA), _audio, AUDIO_DATA_STAMPED, view=_view_audio,
                    roles={"audio": ("/audio/audio_stamped", "/audio/audio")}),
        MessageKind("audio_info", (AUDIO_INFO,), _audio_info, AUDIO_INFO, roles={"audio_info": ("/audio/audio_info",)}),
        MessageKind("joints", (JOINT_STATE,), _joints, JOINT_STATE, view=_view_joints,
                    roles={"joint_states": ("/hsrb/joint_states",)}),
        MessageKind("gripper_command", (JOINT_TRAJECTORY,), _gripper_command, JOINT_TRAJECTORY, view=_view_gripper_command,
                    roles={"gripper_command": ("/hsrb/gripper_controller/command",)}),
        MessageKind("imu", (IMU,), _imu, IMU, view=_view_imu, roles={"base_imu": ("/hsrb/base_imu/data",)}, generic_view=True,
                    synth=_synth_imu),
        MessageKind("laser_scan", (LASER_SCAN,), _laser_scan, LASER_SCAN, view=_view_laser_scan,
                    roles={"base_scan": ("/hsrb/base_scan",)}, generic_view=True, synth=_synth_laser_scan),
    )
}

#: role -> its kind's name: what a role's messages carry (the one place that dispatch looks up)
ROLE_KINDS: dict[str, str] = {role: kind.name for kind in KINDS.values() for role in kind.roles}
#: role -> the HSR's topics for it (profile.HSR_TOPICS)
HSR_TOPICS: dict[str, tuple[str, ...]] = {role: topics for kind in KINDS.values() for role, topics in kind.roles.items()}

#: kinds the generator can add to a trial when asked (`slipviz synth --with`)
SYNTH_KINDS: tuple[str, ...] = tuple(name for name, kind in KINDS.items() if kind.synth is not None)

#: message types each role accepts
ROLE_TYPES: dict[str, tuple[str, ...]] = {role: KINDS[kind].types for role, kind in ROLE_KINDS.items()}


def kind_of(role: str) -> MessageKind:
    """The message kind of a role; a one-line SlipvizError for a role the profile does not know."""
    try:
        return KINDS[ROLE_KINDS[role]]
    except KeyError:
        raise SlipvizError(f"unknown role {role!r}; the roles are {', '.join(ROLE_KINDS)}") from None


def decode(role: str, msg, msgtype: str, profile: Any = None) -> Decoded:
    """Decode one deserialised message of `role` (DecodeError when it cannot be used)."""
    return kind_of(role).decode(msg, msgtype, DecodeContext(role, profile))


def view(role: str, data, state: ViewState, profile: Any = None) -> list:
    """[(entity, values)] a viewer plots for one decoded message of `role` (empty for images and audio info)."""
    kind = kind_of(role)
    return [] if kind.view is None else kind.view(data, state, DecodeContext(role, profile))

