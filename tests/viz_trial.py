"""A small HSR trial written as a real ROS 1 bag with rosbags (viz tests and benchmark).

Until the synthetic generator is in place this writes exactly the topics the
viewer logs: head RGB (raw rgb8), head depth (16UC1 mm), hand camera (JPEG
CompressedImage, for the pass-through path), wrist wrench, joint states,
gripper command, PCM audio + audio_info and the trial-info JSON.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag1 import Writer

from slipviz.recordings.profile import HSR_TOPICS
from slipviz.recordings.typestore import TRIAL_INFO_TOPIC, ros1_typestore

T0_NS = 1_700_000_000_000_000_000


@dataclass(frozen=True)
class TrialShape:
    duration_s: float = 2.0
    drop_s: float = 1.2  # gripper command to open
    camera_hz: float = 10.0
    width: int = 32
    height: int = 24
    ft_hz: float = 100.0
    joints_hz: float = 50.0
    audio_rate: int = 16000
    audio_chunk: int = 1600  # frames per message
    trial_id: str = "viztest-0001"
    head_rgb_gap_s: tuple[float, float] | None = None  # head RGB sends no frame in [a, b) s from the start


def _header(ts, stamp_ns: int, seq: int, frame: str = "map"):
    Header = ts.types["std_msgs/msg/Header"]
    Time = ts.types["builtin_interfaces/msg/Time"]
    return Header(seq=seq, stamp=Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000), frame_id=frame)


def stamps(rate_hz: float, duration_s: float, offset_ns: int = 0) -> np.ndarray:
    n = int(duration_s * rate_hz)
    return T0_NS + offset_ns + (np.arange(n) * 1e9 / rate_hz).astype(np.int64)


def write_trial(path: Path, shape: TrialShape = TrialShape()) -> Path:
    """Write the bag and return its path; deterministic (seeded)."""
    ts = ros1_typestore()
    T = ts.types
    rng = np.random.default_rng(0)
    path = Path(path)
    drop_ns = T0_NS + int(shape.drop_s * 1e9)
    with Writer(path) as bag:
        conn = {
            "head_rgb": bag.add_connection(HSR_TOPICS["head_rgb"][0], "sensor_msgs/msg/Image", typestore=ts),
            "head_depth": bag.add_connection(HSR_TOPICS["head_depth"][0], "sensor_msgs/msg/Image", typestore=ts),
            "hand_rgb": bag.add_connection(HSR_TOPICS["hand_rgb"][1], "sensor_msgs/msg/CompressedImage", typestore=ts),
            "wrench": bag.add_connection(HSR_TOPICS["wrench"][0], "geometry_msgs/msg/WrenchStamped", typestore=ts),
            "joints": bag.add_connection("/hsrb/joint_states", "sensor_msgs/msg/JointState", typestore=ts),
            "gripper": bag.add_connection("/hsrb/gripper_controller/command", "trajectory_msgs/msg/JointTrajectory", typestore=ts),
            "audio": bag.add_connection("/audio/audio_stamped", "audio_common_msgs/msg/AudioDataStamped", typestore=ts),
            "info": bag.add_connection("/audio/audio_info", "audio_common_msgs/msg/AudioInfo", typestore=ts),
            "trial": bag.add_connection(TRIAL_INFO_TOPIC, "std_msgs/msg/String", typestore=ts),
        }
        msgs: list[tuple[int, str, object, str]] = []
        info = {"trial_id": shape.trial_id, "object": "book", "pattern": "forward", "condition": "moving", "truth": {"drop_ns": drop_ns}}
        msgs.append((T0_NS, "trial", T["std_msgs/msg/String"](data=json.dumps(info)), "std_msgs/msg/String"))
        msgs.append((T0_NS, "info", T["audio_common_msgs/msg/AudioInfo"](
            channels=1, sample_rate=shape.audio_rate, sample_format="S16LE", bitrate=0, coding_format="wave"),
            "audio_common_msgs/msg/AudioInfo"))
        h, w = shape.height, shape.width
        for role, offset in (("head_rgb", 1_000_000), ("head_depth", 2_000_000), ("hand_rgb", 3_000_000)):
            for i, t in enumerate(stamps(shape.camera_hz, shape.duration_s, offset)):
                t = int(t)
                if role == "head_rgb" and shape.head_rgb_gap_s and shape.head_rgb_gap_s[0] <= (t - T0_NS) / 1e9 < shape.head_rgb_gap_s[1]:
                    continue
                if role == "head_rgb":
                    img = np.full((h, w, 3), (i * 7) % 256, np.uint8)
                    img[:, :, 1] = 100
                    msg = T["sensor_msgs/msg/Image"](header=_header(ts, t, i), height=h, width=w, encoding="rgb8",
                                                     is_bigendian=0, step=w * 3, data=img.reshape(-1))
                    msgs.append((t, role, msg, "sensor_msgs/msg/Image"))
                elif role == "head_depth":
                    depth = np.full((h, w), 800 + i, np.uint16)
                    depth[0, 0] = 0  # no return: NaN in metres
                    msg = T["sensor_msgs/msg/Image"](header=_header(ts, t, i), height=h, width=w, encoding="16UC1",
                                                     is_bigendian=0, step=w * 2, data=depth.view(np.uint8).reshape(-1))
                    msgs.append((t, role, msg, "sensor_msgs/msg/Image"))
                else:
                    img = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
                    ok, jpeg = cv2.imencode(".jpg", img)
                    msg = T["sensor_msgs/msg/CompressedImage"](header=_header(ts, t, i), format="jpeg",
                                                               data=np.frombuffer(jpeg.tobytes(), np.uint8))
                    msgs.append((t, role, msg, "sensor_msgs/msg/CompressedImage"))
        Vector3 = T["geometry_msgs/msg/Vector3"]
        for i, t in enumerate(stamps(shape.ft_hz, shape.duration_s, 500_000)):
            t = int(t)
            held = t < drop_ns
            fz = -2.1 if held else -0.05
            wrench = T["geometry_msgs/msg/Wrench"](force=Vector3(x=0.01 * i, y=0.0, z=fz), torque=Vector3(x=0.0, y=0.1, z=0.001 * i))
            msgs.append((t, "wrench", T["geometry_msgs/msg/WrenchStamped"](header=_header(ts, t, i), wrench=wrench),
                         "geometry_msgs/msg/WrenchStamped"))
        for i, t in enumerate(stamps(shape.joints_hz, shape.duration_s, 700_000)):
            t = int(t)
            pos = -0.8 if t < drop_ns + 100_000_000 else 1.0
            msg = T["sensor_msgs/msg/JointState"](header=_header(ts, t, i), name=["hand_motor_joint", "arm_lift_joint"],
                                                  position=np.array([pos, 0.3]), velocity=np.zeros(2), effort=np.array([-0.5 if pos < 0 else 0.0, 1.0]))
            msgs.append((t, "joints", msg, "sensor_msgs/msg/JointState"))
        JTP = T["trajectory_msgs/msg/JointTrajectoryPoint"]
        Duration = T["builtin_interfaces/msg/Duration"]
        for i, (t, target) in enumerate(((T0_NS + 50_000_000, -0.8), (drop_ns, 1.2))):
            point = JTP(positions=np.array([target]), velocities=np.zeros(0), accelerations=np.zeros(0), effort=np.zeros(0),
                        time_from_start=Duration(sec=0, nanosec=500_000_000))
            msg = T["trajectory_msgs/msg/JointTrajectory"](header=_header(ts, t, i), joint_names=["hand_motor_joint"], points=[point])
            msgs.append((t, "gripper", msg, "trajectory_msgs/msg/JointTrajectory"))
        n = int(shape.duration_s * shape.audio_rate)
        tone = (0.2 * np.sin(2 * np.pi * 440 * np.arange(n) / shape.audio_rate) * 32767).astype("<i2")
        for i, start in enumerate(range(0, n, shape.audio_chunk)):
            t = T0_NS + int(start * 1e9 / shape.audio_rate)
            data = tone[start:start + shape.audio_chunk].view(np.uint8)
            msg = T["audio_common_msgs/msg/AudioDataStamped"](header=_header(ts, t, i),
                                                              audio=T["audio_common_msgs/msg/AudioData"](data=data))
            msgs.append((t, "audio", msg, "audio_common_msgs/msg/AudioDataStamped"))
        msgs.sort(key=lambda m: m[0])
        for t, key, msg, msgtype in msgs:
            bag.write(conn[key], t, ts.serialize_ros1(msg, msgtype))
    return path
