"""A ROS 1 / ROS 2 bag as a Recording (rosbags AnyReader underneath).

Opening makes one pass over the messages of the profile's topics: small
messages (wrench, joints, gripper commands, audio chunks) are decoded and kept;
images are only validated cheaply (size, container markers) and remembered by
their bag timestamp, so `images()` later decodes just the frames asked for.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from slipviz.recordings import decoders as dec
from slipviz.errors import DecodeError, RecordingError, clean, warn
from slipviz.recordings.messages import IMAGE, ROLE_TYPES, DecodeContext, kind_of
from slipviz.recordings.profile import HSR, IMAGE_ROLES, ROLES, TopicProfile, is_depth_role
from slipviz.recordings.typestore import TRIAL_INFO_TOPIC, ros2_typestore
from slipviz.recordings.types import (
    AudioClip,
    ImageFrame,
    JointSeries,
    ScalarSeries,
    StreamInfo,
    TrialMeta,
    WrenchSeries,
)

#: audio_capture's defaults, assumed when a bag has PCM audio but no audio_info
FALLBACK_AUDIO = dec.AudioFormat(channels=1, sample_rate=16000, sample_format="S16LE", coding_format="wave")


def bag_format(paths: Sequence[Path]) -> str:
    """ros1, ros2-mcap or ros2-sqlite3, from the names alone."""
    if all(p.suffix == ".bag" for p in paths):
        return "ros1"
    path = paths[0]
    if path.suffix == ".mcap" or (path.is_dir() and any(path.glob("*.mcap"))):
        return "ros2-mcap"
    return "ros2-sqlite3"


def _describe(exc: BaseException) -> str:
    """A library's exception as a short printable phrase (some carry a whole decode buffer or message definition)."""
    text = " ".join(str(a)[:1000] for a in getattr(exc, "args", ()) if a) or type(exc).__name__
    return clean(text.strip(), 160)


def open_reader(paths: Sequence[Path]):
    """An opened AnyReader, or RecordingError with a one-line reason."""
    from rosbags.highlevel import AnyReader

    shown = paths[0] if len(paths) == 1 else f"{paths[0]} (+{len(paths) - 1} split parts)"
    missing = [p for p in paths if not p.exists()]
    if missing:
        raise RecordingError(missing[0], "path does not exist", "check the path")
    if len(paths) > 1 and not all(p.suffix == ".bag" for p in paths):
        raise RecordingError(shown, "several paths given but not all are ROS 1 .bag files", "pass split ROS 1 bags only, or one ROS 2 bag")
    try:
        reader = AnyReader(list(paths), default_typestore=ros2_typestore())
        reader.open()
    except Exception as exc:  # rosbags raises many types for corrupt input; all mean "not readable"
        reason = _describe(exc)
        fix = "check it is a complete ROS 1 .bag, a ROS 2 bag directory, or a .mcap / .db3 file"
        if "index" in reason.lower() or "reindex" in reason.lower():
            fix = "the bag looks truncated or unindexed: run `rosbag reindex` on it or record it again"
        magic = _magic(paths[0])
        if magic and not paths[0].suffix == magic:
            reason = f"its bytes are a {magic} file, not a {paths[0].suffix or 'bag'}"
            fix = f"rename it to {paths[0].stem}{magic} (or open its ROS 2 bag folder)"
        raise RecordingError(shown, f"cannot open as a bag ({reason})", fix) from None
    return reader


def _count(value) -> int:
    """A message count from bag metadata (an edited metadata.yaml may hold text or a negative number)."""
    try:
        return max(0, int(value))
    except (TypeError, ValueError, OverflowError):
        return 0


def _magic(path: Path) -> str | None:
    """The suffix a bag file's first bytes say it should have (.db3, .mcap, .bag), or None."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(16)
    except OSError:
        return None
    if head.startswith(b"SQLite format 3\x00"):
        return ".db3"
    if head.startswith(b"\x89MCAP"):
        return ".mcap"
    if head.startswith(b"#ROSBAG V2.0"):
        return ".bag"
    return None


@dataclass
class _Collector:
    """Messages of one role as they arrive, before sorting."""

    role: str
    topic: str
    msgtype: str
    conn_indices: list[int]
    header_count: int
    stamps: list[int] = field(default_factory=list)
    bag_times: list[int] = field(default_factory=list)
    conn_of: list[int] = field(default_factory=list)
    ordinal: list[int] = field(default_factory=list)
    payloads: list = field(default_factory=list)
    failures: int = 0
    first_failure: str = ""
    frame_id: str = ""  # the first message's header frame (the wrench's frame)


@dataclass(frozen=True)
class _RoleIndex:
    """A role after sorting and de-duplication; arrays aligned with its stamps."""

    topic: str
    msgtype: str
    stamps: np.ndarray
    bag_times: np.ndarray
    conn_of: np.ndarray
    ordinal: np.ndarray
    payloads: list
    frame_id: str = ""


class BagRecording:
    """One trial stored as a bag (ROS 1 incl. split bags, ROS 2 MCAP / sqlite3)."""

    def __init__(
        self,
        path: Path | str | Sequence[Path | str],
        profile: TopicProfile = HSR,
        *,
        require_streams: bool = True,
    ):
        if isinstance(path, (str, Path)):
            paths = [Path(path)]
        else:
            paths = [Path(p) for p in path]
        if not paths:
            raise RecordingError("<none>", "no bag path given", "pass a bag file or directory")
        self.paths: list[Path] = paths
        self.path: Path = paths[0]
        self.profile = profile
        self.format = bag_format(paths)
        self.warnings: list[str] = []
        self.streams: dict[str, StreamInfo] = {}
        #: every topic in the bag: topic -> (msgtype, message count from the metadata)
        self.topics: dict[str, tuple[str, int]] = {}
        self.roles_of_topic: dict[str, str] = {}
        self._index: dict[str, _RoleIndex] = {}
        self._reader = None
        self._audio: AudioClip | None = None
        self._audio_format: dec.AudioFormat | None = None
        self._trial_info: dict = {}

        reader = open_reader(paths)
        try:
            self._scan(reader)
        finally:
            reader.close()
        if not self.streams and require_streams:
            raise RecordingError(
                self.path,
                f"no usable topic of profile {profile.name!r}",
                "check the topics with `slipviz inspect` and pass a matching --profile",
            )
        self.meta = self._make_meta()
        if self.streams:
            from slipviz.recordings.drop import detect_drop

            drop = detect_drop(self)
            self.meta = _replace(self.meta, drop_ns=drop.drop_ns, drop_source=drop.source, gripper_open_ns=drop.gripper_open_ns)
            self.drop_detail = drop.detail
        else:
            self.drop_detail = "no streams"

    # --- opening -------------------------------------------------------------------------

    def _warn(self, problem: str, fix: str, topic: str | None = None) -> None:
        self.warnings.append(warn(self.path, problem, fix, topic))

    def _scan(self, reader) -> None:
        message_count = sum(_count(c.msgcount) for c in reader.connections)
        try:  # from the metadata: an edited metadata.yaml can hold anything there
            self._bag_span = (int(reader.start_time), int(reader.end_time)) if message_count else (0, 0)
        except (TypeError, ValueError, OverflowError, AttributeError):
            self._bag_span = (0, 0)
        if message_count == 0:
            raise RecordingError(self.path, "bag holds no messages", "record the trial again or pick another file")
        by_topic: dict[str, list[int]] = defaultdict(list)
        for i, conn in enumerate(reader.connections):
            by_topic[str(conn.topic)].append(i)
        for topic, indices in by_topic.items():
            conns = [reader.connections[i] for i in indices]
            # str(): an edited metadata.yaml can make a type (or a topic) a number
            self.topics[topic] = (str(conns[0].msgtype), sum(_count(c.msgcount) for c in conns))
            if len({c.msgtype for c in conns}) > 1:
                self._warn(f"topic has several types ({', '.join(sorted({c.msgtype for c in conns}))})", "using the first", topic)

        collectors: dict[int, _Collector] = {}
        for role in ROLES:
            for topic in self.profile.resolve(role, self.topics):
                msgtype, count = self.topics[topic]
                if msgtype not in ROLE_TYPES[role]:
                    self._warn(
                        f"type {msgtype} cannot serve role {role}", f"expected {' or '.join(ROLE_TYPES[role])}", topic
                    )
                    continue
                indices = [i for i in by_topic[topic] if reader.connections[i].msgtype == msgtype]
                col = _Collector(role, topic, msgtype, indices, count)
                for i in indices:
                    collectors[i] = col
                self.roles_of_topic[topic] = role
                break
        info_conns = [reader.connections[i] for i in by_topic.get(TRIAL_INFO_TOPIC, [])]

        wanted = [reader.connections[i] for i in sorted(collectors)] + info_conns
        conn_index = {id(c): i for i, c in enumerate(reader.connections)}
        seen: dict[tuple[int, int], int] = defaultdict(int)
        #: messages that actually come out per topic (metadata counts can lie)
        readable: dict[str, int] = defaultdict(int)
        total = 0
        if reader.connections:
            try:
                # every topic is read (raw, not decoded) so the counts shown are what the bag really holds
                for conn, bag_time, raw in reader.messages(connections=list(reader.connections)):
                    ci = conn_index[id(conn)]
                    if type(bag_time) is not int:  # an edited sqlite3 row: text or a float where the stamp belongs
                        if ci in collectors:
                            collectors[ci].failures += 1
                            collectors[ci].first_failure = collectors[ci].first_failure or f"bag timestamp {str(bag_time)[:40]!r} is not an integer"
                        continue
                    readable[str(conn.topic)] += 1
                    if ci not in collectors and conn.topic != TRIAL_INFO_TOPIC:
                        continue
                    key = (ci, bag_time)
                    ordinal = seen[key]
                    seen[key] += 1
                    total += 1
                    if conn.topic == TRIAL_INFO_TOPIC and ci not in collectors:
                        self._read_trial_info(reader, raw, conn.msgtype)
                        continue
                    self._collect(reader, collectors[ci], ci, bag_time, ordinal, raw)
            except Exception as exc:  # a truncated or corrupt chunk part-way
                if total == 0 and wanted:
                    raise RecordingError(
                        self.path, f"messages cannot be read ({_describe(exc)})", "the bag is corrupt or truncated: record or copy it again"
                    ) from None
                self._warn(
                    f"reading stopped after {total} messages ({_describe(exc)})",
                    "the bag is probably truncated: later data is missing",
                )
        if sum(readable.values()) == 0:  # rosbag2 test bags do this: metadata says 20, the reader yields 0
            raise RecordingError(
                self.path,
                f"metadata counts {message_count} messages but none can be read",
                "the bag's metadata.yaml (storage files, QoS, serialization format) does not match its storage: "
                "fix it or record the bag again",
            )
        unique = list({id(c): c for c in collectors.values()}.values())  # _Collector is unhashable (a mutable dataclass)
        if message_count > 0 and total == 0 and wanted and sum(c.header_count for c in unique) > 0:
            self._warn(
                f"metadata counts {message_count} messages but none could be read",
                "the bag's metadata.yaml (e.g. QoS or storage) may not match its storage file",
            )
        for col in unique:
            self._finish(col)
        for topic, (msgtype, count) in list(self.topics.items()):
            got = readable.get(topic, 0)
            if got != count and topic not in self.roles_of_topic and count > 0:
                self._warn(f"metadata counts {count} messages but {got} can be read", "the count shown is what can be read", topic)
            self.topics[topic] = (msgtype, got)

    def _collect(self, reader, col: _Collector, ci: int, bag_time: int, ordinal: int, raw) -> None:
        try:
            msg = reader.deserialize(raw, col.msgtype)
            payload = kind_of(col.role).index(msg, col.msgtype, DecodeContext(col.role, self.profile))
        except Exception as exc:  # DecodeError or a deserialisation failure: skip this message
            col.failures += 1
            if not col.first_failure:
                col.first_failure = _describe(exc)
            return
        if not col.stamps and hasattr(msg, "header"):
            col.frame_id = str(msg.header.frame_id)
        col.stamps.append(dec.header_stamp_ns(msg) or bag_time)
        col.bag_times.append(bag_time)
        col.conn_of.append(ci)
        col.ordinal.append(ordinal)
        col.payloads.append(payload)

    def _read_trial_info(self, reader, raw, msgtype: str) -> None:
        if self._trial_info:
            return
        try:
            text = reader.deserialize(raw, msgtype).data
            info = json.loads(text)
            if not isinstance(info, dict):
                raise ValueError("not a JSON object")
        except Exception as exc:
            self._warn(f"trial info is not a JSON object ({_describe(exc)})", "object/pattern/condition stay unknown", TRIAL_INFO_TOPIC)
            return
        self._trial_info = info

    def _finish(self, col: _Collector) -> None:
        total = len(col.stamps) + col.failures
        if not col.stamps:
            if col.failures:
                self._warn(
                    f"all {col.failures} messages failed to decode ({col.first_failure})",
                    f"role {col.role} dropped",
                    col.topic,
                )
            elif col.header_count > 0:
                self._warn(
                    f"metadata counts {col.header_count} messages but none came out",
                    f"role {col.role} dropped; the bag's metadata (e.g. QoS) may not match its storage",
                    col.topic,
                )
            else:
                self._warn("topic has no messages", f"role {col.role} dropped", col.topic)
            return
        if col.failures:
            self._warn(
                f"skipped {col.failures} of {total} messages ({col.first_failure})", "the rest is used", col.topic
            )
        stamps = np.asarray(col.stamps, dtype=np.int64)
        outlier = _stamp_outliers(stamps, np.asarray(col.bag_times, dtype=np.int64))
        if outlier.any():
            first = int(np.flatnonzero(outlier)[0])
            self._warn(
                f"{int(outlier.sum())} of {len(stamps)} header stamps lie far from the others "
                f"(e.g. message {first} at {int(stamps[first])} ns)",
                "those messages are dropped",
                col.topic,
            )
            if outlier.all():
                return
            keep_in = ~outlier
            stamps = stamps[keep_in]
            col.bag_times = [t for t, k in zip(col.bag_times, keep_in) if k]
            col.conn_of = [t for t, k in zip(col.conn_of, keep_in) if k]
            col.ordinal = [t for t, k in zip(col.ordinal, keep_in) if k]
            col.payloads = [t for t, k in zip(col.payloads, keep_in) if k]
        if np.any(np.diff(stamps) < 0):
            self._warn("stamps arrive out of order", "sorted by stamp", col.topic)
        order = np.argsort(stamps, kind="stable")
        stamps = stamps[order]
        keep = np.ones(len(stamps), bool)
        keep[1:] = np.diff(stamps) != 0
        if not keep.all():
            self._warn(f"{int((~keep).sum())} duplicate stamps", "kept the first message of each", col.topic)
        order = order[keep]
        index = _RoleIndex(
            topic=col.topic,
            msgtype=col.msgtype,
            stamps=stamps[keep],
            bag_times=np.asarray(col.bag_times, np.int64)[order],
            conn_of=np.asarray(col.conn_of, np.int64)[order],
            ordinal=np.asarray(col.ordinal, np.int64)[order],
            payloads=[col.payloads[i] for i in order],
            frame_id=col.frame_id,
        )
        self._index[col.role] = index
        self.streams[col.role] = StreamInfo(col.role, col.topic, col.msgtype, len(index.stamps), index.stamps)

    def _content_hash(self) -> str:
        digest = hashlib.sha1()
        for topic in sorted(self.topics):
            msgtype, count = self.topics[topic]
            digest.update(f"{topic}|{msgtype}|{count}\n".encode())
        for role in sorted(self.streams):
            s = self.streams[role].stamps_ns
            digest.update(f"{role}|{len(s)}|{int(s[0])}|{int(s[-1])}\n".encode())
        return digest.hexdigest()[:8]

    def _make_meta(self) -> TrialMeta:
        stamps = [s.stamps_ns for s in self.streams.values() if len(s.stamps_ns)]
        start = int(min(s[0] for s in stamps)) if stamps else self._bag_span[0]
        end = int(max(s[-1] for s in stamps)) if stamps else self._bag_span[1]
        info = self._trial_info
        stem = self.path.name if self.path.is_dir() else self.path.stem
        truth = info.get("truth") if isinstance(info.get("truth"), dict) else {}

        def text(key: str) -> str | None:
            value = info.get(key)
            # ids from a bag reach terminals, file names and label stores: printable, one line, bounded
            return clean(value, 200) if value is not None else None

        return TrialMeta(
            trial_id=text("trial_id") or f"{stem}-{self._content_hash()}",
            source=str(self.path),
            format=self.format,
            start_ns=start,
            end_ns=end,
            object=text("object"),
            pattern=text("pattern"),
            condition=text("condition"),
            truth=dict(truth),
        )

    # --- Recording protocol -----------------------------------------------------------------

    def has(self, role: str) -> bool:
        return role in self.streams

    def _require(self, role: str) -> _RoleIndex:
        if role not in self._index:
            candidates = ", ".join(self.profile.candidates(role)) or "none"
            raise RecordingError(self.path, f"no usable {role} stream (looked for {candidates})", "pass a --profile naming the right topic")
        return self._index[role]

    def stamps(self, role: str) -> np.ndarray:
        return self._require(role).stamps

    def _open_reader(self):
        if self._reader is None:
            self._reader = open_reader(self.paths)
        return self._reader

    def images(self, role: str, indices: Sequence[int] | None = None, *, pixels: bool = True) -> Iterator[ImageFrame]:
        if role not in IMAGE_ROLES:
            raise ValueError(f"{role!r} is not an image role ({', '.join(IMAGE_ROLES)})")
        index = self._require(role)
        n = len(index.stamps)
        wanted = np.arange(n) if indices is None else np.unique(np.asarray(list(indices), dtype=np.int64))
        if len(wanted) and (wanted[0] < 0 or wanted[-1] >= n):
            raise IndexError(f"{role} has {n} frames; asked for index {int(wanted[0] if wanted[0] < 0 else wanted[-1])}")
        if len(wanted) == 0:
            return
        by_key = {(int(index.conn_of[i]), int(index.bag_times[i]), int(index.ordinal[i])): int(i) for i in wanted}
        reader = self._open_reader()
        conns = [reader.connections[ci] for ci in sorted(set(index.conn_of[wanted].tolist()))]
        conn_index = {id(c): i for i, c in enumerate(reader.connections)}
        start = int(index.bag_times[wanted].min())
        stop = int(index.bag_times[wanted].max()) + 1
        ready: dict[int, ImageFrame | None] = {}
        position = 0  # next entry of `wanted` to yield, so frames come out in stamp order
        seen: dict[tuple[int, int], int] = defaultdict(int)
        for conn, bag_time, raw in reader.messages(connections=conns, start=start, stop=stop):
            ci = conn_index[id(conn)]
            ordinal = seen[(ci, bag_time)]
            seen[(ci, bag_time)] += 1
            i = by_key.get((ci, bag_time, ordinal))
            if i is None:
                continue
            ready[i] = self._decode_frame(reader, raw, index, role, i, pixels)
            while position < len(wanted) and int(wanted[position]) in ready:
                frame = ready.pop(int(wanted[position]))
                position += 1
                if frame is not None:
                    yield frame

    def _decode_frame(self, reader, raw, index: _RoleIndex, role: str, i: int, pixels: bool = True) -> ImageFrame | None:
        stamp = int(index.stamps[i])
        try:
            msg = reader.deserialize(raw, index.msgtype)
            kept = None if pixels or index.msgtype == IMAGE else dec.compressed_payload(msg, is_depth_role(role))
            if kept is not None:  # bytes only: nothing decoded (see Recording.images)
                kind, payload = kept
                if kind == "jpeg":
                    return ImageFrame(stamp, np.empty((0, 0, 3), np.uint8), kind, jpeg=payload)
                return ImageFrame(stamp, np.empty((0, 0), np.float32), str(msg.format), png_depth=payload)
            frame = kind_of(role).decode(msg, index.msgtype, DecodeContext(role, self.profile))
            return ImageFrame(stamp, frame.data, frame.encoding, frame.jpeg)
        except Exception as exc:
            self._warn(f"frame {i} at {stamp} ns skipped ({_describe(exc)})", "the other frames are used", index.topic)
            return None

    def wrench(self) -> WrenchSeries:
        index = self._require("wrench")
        values = np.stack(index.payloads).astype(np.float64)
        return WrenchSeries(index.stamps.copy(), values, index.frame_id)

    def weight(self) -> ScalarSeries:
        series = self.wrench()
        return ScalarSeries(series.stamps_ns, series.weight_grams())

    def joints(self) -> JointSeries:
        if "joint_states" not in self._index:
            return JointSeries(np.zeros(0, np.int64), (), np.zeros((0, 0)), np.zeros((0, 0)))
        index = self._index["joint_states"]
        names: list[str] = []
        for reading in index.payloads:
            names.extend(n for n in reading.names if n not in names)
        column = {n: j for j, n in enumerate(names)}
        position = np.full((len(index.payloads), len(names)), np.nan)
        effort = np.full_like(position, np.nan)
        for row, reading in enumerate(index.payloads):
            cols = [column[n] for n in reading.names]
            position[row, cols] = reading.position
            effort[row, cols] = reading.effort
        return JointSeries(index.stamps.copy(), tuple(names), position, effort)

    def payloads(self, role: str) -> tuple[np.ndarray, list]:
        """A role's stamps and decoded payloads (the message table's decode), for kinds read generically (IMU,
        laser scan, ...); images are read with `images`."""
        if role in IMAGE_ROLES:
            raise ValueError(f"{role!r} is an image role: read it with images()")
        index = self._require(role)
        return index.stamps.copy(), list(index.payloads)

    def gripper_commands(self) -> ScalarSeries:
        if "gripper_command" not in self._index:
            return ScalarSeries(np.zeros(0, np.int64), np.zeros(0))
        index = self._index["gripper_command"]
        return ScalarSeries(index.stamps.copy(), np.asarray(index.payloads, dtype=np.float64))

    def audio_format(self, guess: bool = False) -> dec.AudioFormat | None:
        """The audio_info format; without one, None, or with `guess` what the payload looks like."""
        if "audio_info" in self._index:
            return self._index["audio_info"].payloads[0]
        if guess and "audio" in self._index:
            return sniff_audio_format(self._index["audio"].payloads)
        return None

    def audio(self) -> AudioClip:
        if self._audio is not None:
            return self._audio
        index = self._require("audio")
        chunks: list[bytes] = index.payloads
        fmt = self.audio_format()
        if fmt is None:
            fmt = sniff_audio_format(chunks)
            self._warn(
                f"no audio info; assuming {fmt.coding_format} {fmt.sample_format} {fmt.channels} ch {fmt.sample_rate} Hz",
                "record /audio/audio_info too",
                index.topic,
            )
        try:
            samples = dec.decode_audio(chunks, fmt)
        except DecodeError as exc:
            raise RecordingError(self.path, f"audio cannot be decoded ({exc})", "check the audio_info format", index.topic) from None
        sizes = np.asarray([len(c) for c in chunks], dtype=np.float64)
        if fmt.frame_bytes:
            offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]) // fmt.frame_bytes
        else:  # MP3 frames do not align with chunks: spread by byte share
            offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]) / sizes.sum() * len(samples)
        self._audio = AudioClip(
            samples=samples,
            rate=fmt.sample_rate,
            start_ns=int(index.stamps[0]),
            chunk_stamps_ns=index.stamps.copy(),
            chunk_offsets=offsets.astype(np.int64),
        )
        return self._audio

    # --- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        if self._reader is not None:
            try:
                self._reader.close()
            finally:
                self._reader = None

    def __enter__(self) -> "BagRecording":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # best effort: a forgotten recording must not leak a file handle
        try:
            self.close()
        except Exception:
            pass

    def __repr__(self) -> str:
        return f"BagRecording({str(self.path)!r}, roles={sorted(self.streams)})"


#: a stamp this much further from its stream's bulk than the bulk is wide is a broken header, not data
STAMP_SLACK_NS = 300 * 1_000_000_000
STAMP_SPREAD_FACTOR = 10.0


def _far_from_bulk(values: np.ndarray) -> np.ndarray:
    """True where a value lies far outside the 10-90 % range of the others (robust: one outlier cannot move it)."""
    values = values.astype(np.float64)  # float: differences of arbitrary int64 stamps must not wrap
    low, mid, high = np.percentile(values, [10, 50, 90])
    return np.abs(values - mid) > STAMP_SLACK_NS + STAMP_SPREAD_FACTOR * (high - low)


def _stamp_outliers(stamps: np.ndarray, bag_times: np.ndarray) -> np.ndarray:
    """Messages whose header stamp (or its offset to the bag time) is far from the rest of the stream.

    The grid of every modality is sized from the stamps: one stamp in 2038 must not
    make a 5-second trial 17 years long. Streams whose clock differs from the
    recorder's by a constant offset are fine: the offsets then agree.
    """
    if len(stamps) < 3:
        return np.zeros(len(stamps), bool)
    return _far_from_bulk(stamps) | _far_from_bulk(stamps.astype(np.float64) - bag_times.astype(np.float64))


def sniff_audio_format(chunks: list[bytes]) -> dec.AudioFormat:
    head = chunks[0][:3]
    if head.startswith(b"ID3") or (len(head) >= 2 and head[0] == 0xFF and head[1] & 0xE0 == 0xE0):
        import soundfile as sf

        try:
            info = sf.info(io.BytesIO(b"".join(chunks)))
            return dec.AudioFormat(info.channels, int(info.samplerate), "S16LE", "mp3")
        except Exception:
            pass
    return FALLBACK_AUDIO


def _replace(meta: TrialMeta, **changes) -> TrialMeta:
    from dataclasses import replace

    return replace(meta, **changes)
