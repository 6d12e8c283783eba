"""Bag writing in three formats, atomically, and the ROS messages the generator publishes.

ROS 1 (.bag) via rosbags.rosbag1 and serialize_ros1 (headers carry `seq`);
ROS 2 bag directories (MCAP or sqlite3 storage) via rosbags.rosbag2 version 9
and CDR. A trial is written under a temporary name inside the output folder,
fsynced, then renamed into place, so readers never see a half-written bag.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer as Ros1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Ros2Writer

from slipviz.recordings.typestore import ros1_typestore, ros2_typestore

FORMATS: tuple[str, ...] = ("ros1", "ros2-mcap", "ros2-sqlite3")


def bag_name(trial_id: str, fmt: str) -> str:
    """File (ROS 1) or directory (ROS 2) name of a trial in the output folder."""
    return f"{trial_id}.bag" if fmt == "ros1" else trial_id


class Messages:
    """Builds typed messages for one format (ROS 1 headers need a per-topic sequence number)."""

    def __init__(self, fmt: str):
        self.ros1 = fmt == "ros1"
        self.ts = ros1_typestore() if self.ros1 else ros2_typestore()
        self.types = self.ts.types
        self._seq: dict[str, int] = {}

    def serialize(self, msg, msgtype: str) -> bytes:
        data = self.ts.serialize_ros1(msg, msgtype) if self.ros1 else self.ts.serialize_cdr(msg, msgtype)
        return bytes(data)

    def time(self, ns: int):
        return self.types["builtin_interfaces/msg/Time"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))

    def duration(self, ns: int):
        return self.types["builtin_interfaces/msg/Duration"](sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))

    def header(self, topic: str, stamp_ns: int, frame_id: str):
        header = self.types["std_msgs/msg/Header"]
        if self.ros1:
            seq = self._seq.get(topic, 0)
            self._seq[topic] = seq + 1
            return header(seq=seq, stamp=self.time(stamp_ns), frame_id=frame_id)
        return header(stamp=self.time(stamp_ns), frame_id=frame_id)

    def image(self, topic: str, stamp_ns: int, frame_id: str, array: np.ndarray, encoding: str):
        h, w = array.shape[:2]
        data = np.ascontiguousarray(array)
        return self.types["sensor_msgs/msg/Image"](
            header=self.header(topic, stamp_ns, frame_id),
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=0,
            step=int(data.strides[0]),
            data=data.reshape(-1).view(np.uint8),
        )

    def compressed(self, topic: str, stamp_ns: int, frame_id: str, payload: bytes, fmt: str):
        return self.types["sensor_msgs/msg/CompressedImage"](
            header=self.header(topic, stamp_ns, frame_id), format=fmt, data=np.frombuffer(payload, np.uint8)
        )

    def wrench(self, topic: str, stamp_ns: int, frame_id: str, values: np.ndarray):
        vec = self.types["geometry_msgs/msg/Vector3"]
        return self.types["geometry_msgs/msg/WrenchStamped"](
            header=self.header(topic, stamp_ns, frame_id),
            wrench=self.types["geometry_msgs/msg/Wrench"](
                force=vec(x=float(values[0]), y=float(values[1]), z=float(values[2])),
                torque=vec(x=float(values[3]), y=float(values[4]), z=float(values[5])),
            ),
        )

    def joint_state(self, topic: str, stamp_ns: int, names, position, velocity, effort):
        return self.types["sensor_msgs/msg/JointState"](
            header=self.header(topic, stamp_ns, ""),
            name=list(names),
            position=np.asarray(position, np.float64),
            velocity=np.asarray(velocity, np.float64),
            effort=np.asarray(effort, np.float64),
        )

    def trajectory(self, topic: str, stamp_ns: int, joint: str, position: float, travel_ns: int):
        point = self.types["trajectory_msgs/msg/JointTrajectoryPoint"](
            positions=np.array([position], np.float64),
            velocities=np.zeros(0, np.float64),
            accelerations=np.zeros(0, np.float64),
            effort=np.zeros(0, np.float64),
            time_from_start=self.duration(travel_ns),
        )
        return self.types["trajectory_msgs/msg/JointTrajectory"](
            header=self.header(topic, stamp_ns, ""), joint_names=[joint], points=[point]
        )

    def audio_info(self, channels: int, rate: int, coding: str, bitrate: int):
        return self.types["audio_common_msgs/msg/AudioInfo"](
            channels=channels, sample_rate=rate, sample_format="S16LE", bitrate=bitrate, coding_format=coding
        )

    def audio_chunk(self, topic: str, stamp_ns: int, payload: bytes):
        return self.types["audio_common_msgs/msg/AudioDataStamped"](
            header=self.header(topic, stamp_ns, ""),
            audio=self.types["audio_common_msgs/msg/AudioData"](data=np.frombuffer(payload, np.uint8)),
        )

    def string(self, text: str):
        return self.types["std_msgs/msg/String"](data=text)


def _fsync_tree(path: Path) -> None:
    files = [path] if path.is_file() else [p for p in path.rglob("*") if p.is_file()]
    for file in files:
        with open(file, "rb") as handle:
            os.fsync(handle.fileno())


class AtomicBag:
    """A bag written under a temporary name in `out_dir`, renamed into place on success.

    Use as a context manager: `connection(topic, msgtype)` then `write(conn, t_ns, data)`.
    On an exception the temporary bag is removed and nothing appears at the final path.
    """

    def __init__(self, out_dir: Path, trial_id: str, fmt: str):
        if fmt not in FORMATS:
            raise ValueError(f"unknown bag format {fmt!r}")
        self.fmt = fmt
        self.final = Path(out_dir) / bag_name(trial_id, fmt)
        self.tmp_dir = Path(out_dir) / f".tmp-{trial_id}-{os.getpid()}"
        self.target = self.tmp_dir / bag_name(trial_id, fmt)
        self.ts = ros1_typestore() if fmt == "ros1" else ros2_typestore()
        self._writer = None

    def __enter__(self) -> "AtomicBag":
        shutil.rmtree(self.tmp_dir, ignore_errors=True)
        self.tmp_dir.mkdir(parents=True)
        if self.fmt == "ros1":
            self._writer = Ros1Writer(self.target)
        else:
            plugin = StoragePlugin.MCAP if self.fmt == "ros2-mcap" else StoragePlugin.SQLITE3
            self._writer = Ros2Writer(self.target, version=9, storage_plugin=plugin)
        self._writer.open()
        return self

    def connection(self, topic: str, msgtype: str, typestore=None):
        """A topic of `msgtype`, defined by the format's typestore or `typestore` (one a server's schema built)."""
        return self._writer.add_connection(topic, msgtype, typestore=typestore or self.ts)

    def write(self, connection, t_ns: int, data: bytes) -> None:
        self._writer.write(connection, int(t_ns), data)

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self._writer.close()
        except Exception:
            if exc_type is None:
                raise
        if exc_type is not None:
            shutil.rmtree(self.tmp_dir, ignore_errors=True)
            return
        _fsync_tree(self.target)
        trash = None
        if self.final.exists():  # replace a previous run's bag: move it aside first, drop it after
            trash = self.tmp_dir.with_name(self.tmp_dir.name + "-old")
            shutil.rmtree(trash, ignore_errors=True)
            os.replace(self.final, trash)
        os.replace(self.target, self.final)
        shutil.rmtree(self.tmp_dir, ignore_errors=True)
        if trash is not None:
            shutil.rmtree(trash, ignore_errors=True) if trash.is_dir() else trash.unlink()
        fd = os.open(self.final.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
