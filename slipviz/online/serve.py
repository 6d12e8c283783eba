"""Bags played as a Foxglove WebSocket server: `slipviz live` (or the Foxglove app) without a robot.

The server is the Foxglove SDK's own (PyPI foxglove-sdk, `foxglove.start_server`;
REFERENCE.md section 7), which speaks the protocol foxglove_bridge speaks on a
robot. Every topic of a bag becomes a channel whose schema is the bag's own
message definition (ros1msg for ROS 1 bags, ros2msg for ROS 2), and each
message goes out as the raw bytes the bag holds (ros1 or cdr), with its bag
time as the log time: a client sees what the robot's bridge would have sent.
Messages go out in bag-time order, paced at `speed` x real time.
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

from slipviz.errors import SlipvizError, warn
from slipviz.recordings.bag import bag_format, open_reader
from slipviz.recordings.source import find_recordings, is_authors_trial
from slipviz.recordings.typestore import ros1_typestore, ros2_typestore

#: a burst of camera frames must not be dropped by the server's per-client queue (the SDK's default is 1024)
BACKLOG = 8192
#: what clients may publish in (foxglove_bridge: json and cdr on ROS 2, ros1 on ROS 1)
CLIENT_ENCODINGS = ("json", "cdr", "ros1")


class ServeError(SlipvizError):
    pass


def ros1_name(msgtype: str) -> str:
    """sensor_msgs/msg/Image -> sensor_msgs/Image (how ROS 1 and its bridge name a type)."""
    parts = msgtype.split("/")
    return f"{parts[0]}/{parts[-1]}" if len(parts) == 3 and parts[1] == "msg" else msgtype


def channel_schema(conn, ros1: bool) -> tuple[str, str, str, bytes]:
    """(schema name, schema encoding, message encoding, definition text) of a bag connection.

    The bag's own definition when it holds one (ROS 1 bags and MCAP do); else the typestore's, nested types included.
    """
    msgdef = getattr(conn, "msgdef", None)
    text = getattr(msgdef, "data", msgdef) or ""
    if not isinstance(text, str) or not text.strip():
        store = ros1_typestore() if ros1 else ros2_typestore()
        text = store.generate_msgdef(conn.msgtype, ros_version=1 if ros1 else 2)[0]
    if ros1:
        return ros1_name(conn.msgtype), "ros1msg", "ros1", text.encode()
    return conn.msgtype, "ros2msg", "cdr", text.encode()


@dataclass
class ServeStats:
    bags: int = 0
    messages: int = 0
    passes: int = 0
    subscribed: set = field(default_factory=set)


class _Listener:
    """Knows when a client has subscribed (playing starts then, unless told not to wait), and hands on what clients
    publish (the client-publish capability: `slipviz live --publish-alarm`)."""

    def __init__(self, stats: ServeStats, on_client_message: Callable[[str, str, bytes], None] | None = None):
        self.stats = stats
        self.first = threading.Event()
        self.on_client_message = on_client_message
        self.client_channels: dict[tuple[int, int], tuple[str, str]] = {}

    def on_client_advertise(self, client, channel) -> None:
        self.client_channels[(client.id, channel.id)] = (channel.topic, channel.encoding)

    def on_client_unadvertise(self, client, client_channel_id: int) -> None:
        self.client_channels.pop((client.id, client_channel_id), None)

    def on_message_data(self, client, client_channel_id: int, data: bytes) -> None:
        topic, encoding = self.client_channels.get((client.id, client_channel_id), ("?", "?"))
        if self.on_client_message is not None:
            self.on_client_message(topic, encoding, bytes(data))

    def on_subscribe(self, client, channel) -> None:
        self.stats.subscribed.add(channel.topic)
        self.first.set()

    def on_unsubscribe(self, client, channel) -> None:
        pass


def serve(
    paths: Sequence[Path | str],
    *,
    speed: float = 1.0,
    loop: bool = False,
    host: str = "127.0.0.1",
    port: int = 8765,
    wait: bool = True,
    settle_s: float = 0.5,
    on_ready: Callable[[str], None] | None = None,
    stop: threading.Event | None = None,
    on_client_message: Callable[[str, str, bytes], None] | None = None,
) -> ServeStats:
    """Serve the bags under `paths` until played (forever with `loop`, or until `stop` is set / Ctrl-C).

    `wait`: play once a client has subscribed (and `settle_s` more for its other subscriptions), so it misses nothing.
    """
    import foxglove

    if not (speed > 0 and math.isfinite(speed)):  # inf: every message at once, a burst and not a bag's pacing
        raise ServeError(f"--speed {speed} must be a number above 0 (1.0 is real time)")
    found = [p for p in find_recordings(paths) if not is_authors_trial(p)]
    if not found:
        raise ServeError(f"no bag found under {', '.join(str(p) for p in paths)}; pass ROS 1 / ROS 2 bags or folders of them")
    stop = stop or threading.Event()
    stats = ServeStats()
    listener = _Listener(stats, on_client_message)
    readers = []
    try:
        for path in found:
            readers.append((path, open_reader([path])))
    except SlipvizError:
        for _, reader in readers:
            reader.close()
        raise
    channels: dict[tuple, object] = {}
    plan = []  # per bag: [(connection, channel)]
    for path, reader in readers:
        ros1 = bag_format([path]) == "ros1"
        pairs = []
        for conn in reader.connections:
            name, schema_encoding, encoding, text = channel_schema(conn, ros1)
            key = (conn.topic, name, encoding)
            if key not in channels:
                channels[key] = foxglove.Channel(
                    conn.topic, schema=foxglove.Schema(name=name, encoding=schema_encoding, data=text), message_encoding=encoding
                )
            pairs.append((conn, channels[key]))
        plan.append((path, reader, pairs))
    try:
        server = foxglove.start_server(name="slipviz serve", host=host, port=port, server_listener=listener,
                                       message_backlog_size=BACKLOG, capabilities=[foxglove.Capability.ClientPublish],
                                       supported_encodings=list(CLIENT_ENCODINGS))
    except Exception as exc:  # the SDK raises a RuntimeError for a port in use or a bad address
        for _, reader in readers:
            reader.close()
        raise ServeError(f"cannot serve on {host}:{port} ({str(exc)[:160]}); pick another --port or stop what uses it") from None
    url = f"ws://{host}:{server.port}"
    try:
        if on_ready is not None:
            on_ready(url)
        if wait:
            while not listener.first.wait(0.1):
                if stop.is_set():
                    return stats
            time.sleep(settle_s)
        while not stop.is_set():
            for path, reader, pairs in plan:
                if stop.is_set():
                    break
                _play(path, reader, pairs, speed, stop, stats)
                stats.bags += 1
            stats.passes += 1
            if not loop:
                break
        time.sleep(settle_s)  # the last messages leave the server's queues before it stops
        return stats
    finally:
        server.stop()
        for _, reader in readers:
            reader.close()


def _play(path, reader, pairs, speed: float, stop: threading.Event, stats: ServeStats) -> None:
    channel_of = {id(conn): channel for conn, channel in pairs}
    wall0 = time.perf_counter()
    bag0 = None
    try:
        for conn, bag_time, raw in reader.messages(connections=[c for c, _ in pairs]):
            if stop.is_set():
                return
            if type(bag_time) is not int:
                continue
            bag0 = bag_time if bag0 is None else bag0
            ahead = (bag_time - bag0) / 1e9 / speed - (time.perf_counter() - wall0)
            if ahead > 0:
                time.sleep(ahead)
            channel_of[id(conn)].log(bytes(raw), log_time=int(bag_time))
            stats.messages += 1
    except Exception as exc:  # a damaged chunk part-way: what came before was served
        warn(path, f"serving stopped after {stats.messages} messages ({str(exc)[:160]})", "the next bag is served")
