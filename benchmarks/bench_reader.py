"""How much does BagRecording cost over bare rosbags? (not a test)

Writes a ROS 1 bag with 300 raw 160x120 rgb8 hand images and 600 wrench
messages in a temp dir, then times (median of 5):
  bare:      AnyReader iteration + deserialise of every message
  slipviz:   BagRecording open + decode every frame + wrench()
Run: python benchmarks/bench_reader.py (slipviz installed, or PYTHONPATH=.) [--format ros1|mcap|sqlite3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from slipviz.recordings.bag import BagRecording
from slipviz.recordings.typestore import ros1_typestore, ros2_typestore

T0 = 1_700_000_000_000_000_000
HAND = "/hsrb/hand_camera/image_raw"
WRENCH = "/hsrb/wrist_wrench/raw"


def write(path: Path, fmt: str, frames: int = 300, wrenches: int = 600) -> Path:
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer

        ts, writer = ros1_typestore(), Writer(path)
        serialize = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        ts = ros2_typestore()
        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3)
        serialize = ts.serialize_cdr
    T = ts.types
    has_seq = "seq" in T["std_msgs/msg/Header"].__dataclass_fields__

    def header(ns):
        stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
        return T["std_msgs/msg/Header"](**({"seq": 0} if has_seq else {}), stamp=stamp, frame_id="")

    rng = np.random.default_rng(0)
    writer.open()
    img_conn = writer.add_connection(HAND, "sensor_msgs/msg/Image", typestore=ts)
    ft_conn = writer.add_connection(WRENCH, "geometry_msgs/msg/WrenchStamped", typestore=ts)
    events = [(T0 + i * 33_333_333, "img", i) for i in range(frames)] + [(T0 + i * 16_666_667 + 1, "ft", i) for i in range(wrenches)]
    v3 = T["geometry_msgs/msg/Vector3"]
    for t, kind, i in sorted(events):
        if kind == "img":
            data = rng.integers(0, 255, 160 * 120 * 3, dtype=np.uint8)
            msg = T["sensor_msgs/msg/Image"](header=header(t), height=120, width=160, encoding="rgb8", is_bigendian=0, step=480, data=data)
            writer.write(img_conn, t, serialize(msg, "sensor_msgs/msg/Image"))
        else:
            w = T["geometry_msgs/msg/Wrench"](force=v3(0.1, 0.2, -3.0 + rng.normal(0, 0.01)), torque=v3(0.0, 0.0, 0.0))
            msg = T["geometry_msgs/msg/WrenchStamped"](header=header(t), wrench=w)
            writer.write(ft_conn, t, serialize(msg, "geometry_msgs/msg/WrenchStamped"))
    writer.close()
    return path


def bare(path: Path) -> int:
    from rosbags.highlevel import AnyReader

    n = 0
    with AnyReader([path], default_typestore=ros2_typestore()) as reader:
        for conn, _, raw in reader.messages():
            reader.deserialize(raw, conn.msgtype)
            n += 1
    return n


def slipviz(path: Path) -> int:
    with BagRecording(path) as rec:
        n = sum(1 for _ in rec.images("hand_rgb"))
        n += len(rec.wrench().values)
    return n


def median_time(fn, path: Path, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn(path)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--format", default="ros1", choices=("ros1", "mcap", "sqlite3"))
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    with tempfile.TemporaryDirectory() as tmp:
        path = write(Path(tmp) / ("bench.bag" if args.format == "ros1" else "bench"), args.format)
        assert bare(path) == 900 and slipviz(path) == 900
        t_bare = median_time(bare, path)
        t_open = median_time(lambda p: BagRecording(p).close(), path)
        t_slip = median_time(slipviz, path)
    print(f"format {args.format}: 300 x 160x120 rgb8 + 600 wrench, median of 5")
    print(f"  bare rosbags iterate+deserialise : {t_bare * 1000:7.1f} ms")
    print(f"  BagRecording open (index only)   : {t_open * 1000:7.1f} ms")
    print(f"  BagRecording open + all frames + wrench : {t_slip * 1000:7.1f} ms")
    print(f"  ratio slipviz / bare             : {t_slip / t_bare:7.2f}")


if __name__ == "__main__":
    main()
