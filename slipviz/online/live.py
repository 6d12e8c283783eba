"""The online detector on a running robot: a client of the Foxglove WebSocket protocol.

foxglove_bridge serves it on ROS 1 and ROS 2 robots (`slipviz serve` plays bags
the same way). The client offers both subprotocol names (`foxglove.websocket.v1`,
the bridge's; `foxglove.sdk.v1`, the SDK server's: REFERENCE.md section 7),
subscribes to the profile's topics among the channels the server advertises,
builds each channel's types from the schema text it advertises (rosbags
get_types_from_msg), and decodes ROS 1 or CDR payloads with them. Messages are
decoded by the message table and fed to the OnlineDetector in arrival order
through the replay's own per-message step, so live and replay give the same
ticks for the same messages (`record` keeps them as an MCAP bag to check that).

Two threads: the receiver reads the socket and puts frames on a bounded queue
(a full queue drops the frame, counted: memory never grows with a burst); the
caller's thread decodes, records, scores and logs. The receiver reconnects with
backoff (0.1 s doubling to 1 s) when the server goes away, for `give_up_s`.
"""

from __future__ import annotations

import json
import queue
import re
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from slipviz.errors import SlipvizError, Terminated, clean
from slipviz.evaluation.unseen import (LONGER_FIX, OUTSIDE_FIX, RangeWatch, longer_problem, runs_longer_than_trained,
                                        trained_trial_s)
from slipviz.features.modalities import FEATURE_ROLES, GRID_ROLES
from slipviz.online.detector import OnlineDetector, TickScore
from slipviz.online.replay import (
    AlarmOnset,
    AudioStreamDecoder,
    ReplaySink,
    TickTaker,
    TrialReplay,
    decode_message,
    feed,
    finish,
)
from slipviz.recordings.messages import ROLE_TYPES, kind_of
from slipviz.recordings.profile import HSR, ROLES, TopicProfile
from slipviz.recordings.typestore import TRIAL_INFO_TOPIC
from slipviz.recordings.types import TrialMeta

SUBPROTOCOLS = ("foxglove.websocket.v1", "foxglove.sdk.v1")
MESSAGE_DATA = 0x01  # binary opcode of a server's message frame
CLIENT_MESSAGE_DATA = 0x01  # binary opcode of a client's published message
ALARM_CHANNEL_ID = 1  # the one channel a client advertises (--publish-alarm)
BACKOFF_S = (0.1, 0.2, 0.4, 0.8, 1.0)  # reconnect waits: back within 2 s of the server's return
CLOCK_JUMP_NS = 1_000_000_000
JUMP_SAID_S = 2.0  # a jump of every topic's clock within this is one line
WARM_AUDIO_RATE = 16_000  # librosa compiles its MFCC once whatever the rate; the real one is known only later  # a receive time this far behind its topic's last one is a new clock


#: ticks a live session keeps in its result (10 minutes at 10 Hz, ~11 MB): an hour kept them all and grew ~60 MB
KEEP_TICKS = 6000


class LiveError(SlipvizError):
    pass


def msg_name(schema_name: str) -> str:
    """A schema name as rosbags names types: sensor_msgs/Image (ROS 1) -> sensor_msgs/msg/Image."""
    parts = schema_name.split("/")
    return f"{parts[0]}/msg/{parts[1]}" if len(parts) == 2 else schema_name


@dataclass
class Channel:
    """One advertised channel the client subscribed to, with the types its schema defines."""

    id: int
    topic: str
    encoding: str  # ros1 or cdr
    msgtype: str  # rosbags-style name (pkg/msg/Type)
    schema: str  # the definition text as advertised
    role: str | None  # its profile role; None for the trial info
    store: Any = None

    @classmethod
    def from_advert(cls, advert: dict, role: str | None) -> "Channel":
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        name = msg_name(str(advert.get("schemaName", "")))
        text = str(advert.get("schema", ""))
        store = get_typestore(Stores.EMPTY)
        store.register(get_types_from_msg(text, name))
        return cls(int(advert["id"]), str(advert["topic"]), str(advert["encoding"]), name, text, role, store)

    def deserialize(self, payload: bytes):
        if self.encoding == "ros1":
            return self.store.deserialize_ros1(payload, self.msgtype)
        return self.store.deserialize_cdr(payload, self.msgtype)

    def as_cdr(self, payload: bytes) -> bytes:
        """The payload as a ROS 2 bag stores it: CDR of the channel's own types (a ROS 1 Header keeps its seq, so
        the bag's definition, made from the same types, reads it back; rosbags' ros1_to_cdr assumes ROS 2's Header)."""
        if self.encoding != "ros1":
            return payload
        return bytes(self.store.serialize_cdr(self.deserialize(payload), self.msgtype))


def choose_channels(adverts: list[dict], profile: TopicProfile) -> tuple[dict[str, dict], list[str]]:
    """role -> the advertised channel that serves it (the profile's first candidate of an accepted type), and one
    warning per candidate topic of another type. The trial info is chosen under its topic."""
    by_topic = {str(a.get("topic")): a for a in adverts}
    chosen: dict[str, dict] = {}
    problems: list[str] = []
    for role in ROLES:
        for topic in profile.resolve(role, by_topic):
            advert = by_topic[topic]
            msgtype = msg_name(str(advert.get("schemaName", "")))
            encoding = str(advert.get("encoding", ""))
            if msgtype not in ROLE_TYPES[role]:
                problems.append(f"{topic}: type {msgtype} cannot serve role {role} (expected {' or '.join(ROLE_TYPES[role])}); "
                                "that topic is not used")
                continue
            if encoding not in ("ros1", "cdr"):
                problems.append(f"{topic}: message encoding {encoding!r} is not ros1 or cdr; that topic is not used")
                continue
            chosen[role] = advert
            break
    if TRIAL_INFO_TOPIC in by_topic:
        chosen[TRIAL_INFO_TOPIC] = by_topic[TRIAL_INFO_TOPIC]
    return chosen, problems


@dataclass
class LiveCounters:
    frames: int = 0  # message frames received
    dropped: int = 0  # frames dropped because the queue was full (the detector fell behind)
    malformed: dict = field(default_factory=dict)  # topic -> payloads that could not be decoded
    reconnects: int = 0
    clock_jumps: int = 0
    max_queue: int = 0
    published: int = 0  # alarms sent back through the server (--publish-alarm)
    ticks: int = 0  # ticks scored (the result keeps the last `keep_ticks` of them)


class Receiver(threading.Thread):
    """Reads the server's frames onto a bounded queue; says (on `events`) when it connects, advertises or loses it."""

    def __init__(self, url: str, profile: TopicProfile, frames: "queue.Queue", events: "queue.Queue",
                 counters: LiveCounters, stop: threading.Event, give_up_s: float, publish: str | None = None):
        super().__init__(name="slipviz-live-receiver", daemon=True)
        self.url, self.profile, self.frames, self.events = url, profile, frames, events
        self.counters, self.stop, self.give_up_s = counters, stop, give_up_s
        self.publish = publish  # the topic alarms go back on (None: none)
        self._ws = None
        self._encoding: str | None = None  # what the server takes alarms in, once advertised
        self._send_lock = threading.Lock()

    def send_alarm(self, alarm: dict) -> bool:
        """Publish one alarm through the server (its client-publish capability); False when not connected."""
        with self._send_lock:
            if self._ws is None or self._encoding is None:
                return False
            try:
                self._ws.send(struct.pack("<BI", CLIENT_MESSAGE_DATA, ALARM_CHANNEL_ID) + alarm_payload(alarm, self._encoding))
                return True
            except Exception:  # the connection went away meanwhile: the receiver says so
                return False

    def _offer_publish(self, ws, info: dict) -> None:
        """Advertise the alarm channel on a server that takes client messages, in an encoding it supports."""
        if self.publish is None:
            return
        supported = [e for e in ("json", "cdr", "ros1") if e in info.get("supportedEncodings", [])]
        if "clientPublish" not in info.get("capabilities", []) or not supported:
            self.events.put(("no_publish", f"{self.url} takes no client messages (capabilities "
                             f"{', '.join(info.get('capabilities', [])) or 'none'}); alarms are not published"))
            return
        encoding = supported[0]
        ros1 = encoding == "ros1"
        ws.send(json.dumps({"op": "advertise", "channels": [{
            "id": ALARM_CHANNEL_ID, "topic": self.publish, "encoding": encoding,
            "schemaName": "std_msgs/String" if ros1 else "std_msgs/msg/String",
            "schemaEncoding": "ros1msg" if ros1 else "ros2msg", "schema": "string data\n"}]}))
        with self._send_lock:
            self._encoding = encoding

    def run(self) -> None:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI
        from websockets.sync.client import connect

        attempt = 0
        lost_at: float | None = None
        while not self.stop.is_set():
            try:
                with connect(self.url, subprotocols=list(SUBPROTOCOLS), max_size=None, open_timeout=2.0,
                             ping_interval=None, compression=None) as ws:
                    self.events.put(("connected", ws.subprotocol, lost_at))
                    attempt, lost_at = 0, None
                    with self._send_lock:
                        self._ws = ws
                    try:
                        self._session(ws)
                    finally:
                        with self._send_lock:
                            self._ws, self._encoding = None, None
                    if self.stop.is_set():
                        return
                    raise ConnectionError("the server closed the connection")
            except InvalidURI as exc:
                self.events.put(("fatal", f"{self.url}: not a WebSocket URL ({clean(exc, 120)}); give ws://HOST:PORT"))
                return
            except (OSError, ConnectionClosed, InvalidHandshake, TimeoutError, ConnectionError) as exc:
                now = time.monotonic()
                if lost_at is None:
                    lost_at = now
                    self.events.put(("lost", clean(str(exc) or type(exc).__name__, 120)))
                if now - lost_at > self.give_up_s:
                    self.events.put(("gone", f"no server at {self.url} for {self.give_up_s:.0f} s"))
                    return
                self.stop.wait(BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)])
                attempt += 1

    def _session(self, ws) -> None:
        from websockets.exceptions import ConnectionClosedOK

        channels: dict[int, Channel] = {}  # subscription id -> channel
        taken: dict[str, int] = {}  # role (or trial info topic) -> channel id subscribed
        adverts: dict[int, dict] = {}
        next_id = 1
        while not self.stop.is_set():
            try:
                frame = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosedOK:
                return
            arrival = time.perf_counter_ns()
            if isinstance(frame, bytes):
                if len(frame) < 13 or frame[0] != MESSAGE_DATA:
                    continue
                sub, log_time = struct.unpack_from("<IQ", frame, 1)
                channel = channels.get(sub)
                if channel is None:
                    continue
                self.counters.frames += 1
                try:
                    self.frames.put_nowait((channel, int(log_time), frame[13:], arrival))
                except queue.Full:
                    self.counters.dropped += 1
                self.counters.max_queue = max(self.counters.max_queue, self.frames.qsize())
                continue
            try:
                message = json.loads(frame)
            except ValueError:
                continue
            op = message.get("op")
            if op == "serverInfo":
                self._offer_publish(ws, message)
            elif op == "advertise":
                for advert in message.get("channels", []):
                    adverts[int(advert["id"])] = advert
                chosen, problems = choose_channels(list(adverts.values()), self.profile)
                subscribe = []
                for key, advert in chosen.items():
                    if key in taken:
                        continue
                    role = None if key == TRIAL_INFO_TOPIC else key
                    try:
                        channel = Channel.from_advert(advert, role)
                    except Exception as exc:  # a schema rosbags cannot parse: that topic is not used
                        problems.append(f"{advert.get('topic')}: schema {advert.get('schemaName')} cannot be parsed "
                                        f"({clean(exc, 120)}); that topic is not used")
                        continue
                    channels[next_id] = channel
                    taken[key] = channel.id
                    subscribe.append({"id": next_id, "channelId": channel.id})
                    next_id += 1
                if subscribe:
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subscribe}))
                self.events.put(("advertise", {ch.role: ch.topic for ch in channels.values() if ch.role}, problems))
            elif op == "unadvertise":
                gone = set(message.get("channelIds", []))
                for sub in [s for s, ch in channels.items() if ch.id in gone]:
                    channel = channels.pop(sub)
                    taken.pop(channel.role or TRIAL_INFO_TOPIC, None)
                    self.events.put(("unadvertise", channel.topic))


def alarm_payload(alarm: dict, encoding: str) -> bytes:
    """An alarm as a std_msgs/String holding its JSON, in the server's encoding (json, cdr or ros1)."""
    text = json.dumps(alarm, sort_keys=True)
    if encoding == "json":
        return json.dumps({"data": text}).encode()
    from slipviz.recordings.typestore import ros1_typestore, ros2_typestore

    store = ros1_typestore() if encoding == "ros1" else ros2_typestore()
    msg = store.types["std_msgs/msg/String"](data=text)
    data = store.serialize_ros1(msg, "std_msgs/msg/String") if encoding == "ros1" else store.serialize_cdr(msg, "std_msgs/msg/String")
    return bytes(data)


@dataclass
class LiveResult:
    replay: TrialReplay | None
    counters: LiveCounters
    record: Path | None = None  # the first bag written (`records[0]`)
    stopped_by: str = ""  # "Ctrl-C", or why the server is gone
    latency_ms: list = field(default_factory=list)  # frame arrival to alarm line, per alarm
    #: every bag written, one per clock: OUT, then OUT-2, OUT-3, ... after each clock jump (each replays as it ran)
    records: list = field(default_factory=list)


class _LiveTrial:
    """What a viewer sink's `begin` reads of a recording: its meta and topic profile."""

    def __init__(self, meta: TrialMeta, profile: TopicProfile):
        self.meta, self.profile = meta, profile


def later_bags(record: Path) -> list[Path]:
    """The bags a session recording at `record` wrote after its first clock: ``OUT-2``, ``OUT-3``, ..."""
    record = Path(record)
    if not record.parent.is_dir():
        return []
    return sorted((p for p in record.parent.iterdir() if re.fullmatch(re.escape(record.name) + r"-[0-9]+", p.name)),
                  key=lambda p: int(p.name.rsplit("-", 1)[1]))


def check_new_recording(record: Path, *others: Path) -> None:
    """LiveError when a recording is already at `record` (or its later clocks' bags, or `others`): what arrived in
    an earlier session cannot arrive again, so it is replaced only when asked (`--force`)."""
    for path in [Path(record), *later_bags(record), *map(Path, others)]:
        if path.exists():
            raise LiveError(f"{path}: a recording is already there (an earlier session's, which cannot be recorded "
                            "again); give another --record path, or --force to replace it")


def remove_later_bags(record: Path) -> list[Path]:
    """An earlier session's ``OUT-2``, ``OUT-3``, ... removed (``--force``: its recording is being replaced, and a
    left-over later clock would read as part of the new one)."""
    import shutil

    gone = later_bags(record)
    for path in gone:
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    return gone


class LiveSession:
    """One session of `slipviz live`: connect, subscribe, score, log, record; see the module doc."""

    def __init__(self, url: str, detector, *, profile: TopicProfile = HSR, sink: ReplaySink | None = None,
                 record: Path | None = None, on_alarm: Callable[[AlarmOnset, int], None] | None = None,
                 say: Callable[[str], None] = print, queue_size: int = 4096, give_up_s: float = 30.0,
                 stop: threading.Event | None = None, publish_alarm: str | None = None,
                 keep_ticks: int | None = KEEP_TICKS, replace_record: bool = False, **online_options):
        if not url.startswith(("ws://", "wss://")):
            raise LiveError(f"{url}: not a WebSocket URL; give ws://HOST:PORT (foxglove_bridge listens on 8765)")
        if record is not None and not replace_record:
            check_new_recording(record)
        elif record is not None:
            for path in remove_later_bags(record):
                say(f"removed {path}: the earlier session's recording is replaced (--force)")
        self.url, self.detector, self.profile, self.sink, self.record = url, detector, profile, sink, record
        self.on_alarm, self.say, self.give_up_s = on_alarm, say, give_up_s
        self.online_options = online_options
        self.publish_alarm = publish_alarm
        self.keep_ticks = keep_ticks  # a session of hours keeps bounded memory; --record keeps every message
        self.stop = stop or threading.Event()
        self.frames: queue.Queue = queue.Queue(maxsize=queue_size)
        self.events: queue.Queue = queue.Queue()
        self.counters = LiveCounters()
        self.roles: dict[str, str] = {}  # role -> topic subscribed
        self._online: OnlineDetector | None = None
        self._take: TickTaker | None = None
        self._audio: AudioStreamDecoder | None = None
        self._pushed: set[str] = set()
        self._decode_roles: set[str] = set()
        self._trial_info: dict = {}
        self._clock_trial: str | None = None  # the trial id the server gave on this clock (a new one: a new trial)
        self._last_trial: str | None = None  # the last trial id the server gave, on any clock
        self._ids_in_bags: set[str] = set()  # trial ids the earlier bags hold: a bag of one again gets a suffix
        self._ids_in_bag: set[str] = set()
        self._carried: dict[str, bytes] = {}  # topic -> what was carried over into the current bag, not yet sent again
        self._last_time: dict[str, int] = {}
        self._bag = None
        self._conns: dict[str, Any] = {}
        self._records: list[Path] = []  # the bags written so far, one per clock
        #: topic -> (channel, payload) of what a server sends once per clock (the trial info, the audio format): the
        #: latest opens every later clock's bag too, since it may arrive before the jump is seen on another topic
        self._once_per_clock: dict[str, tuple] = {}
        self._warned: set[str] = set()
        self._clock_start_ns: int | None = None  # the first message time of the current clock
        self._trained_s = trained_trial_s(detector)  # read once: the check runs on every message
        # the session's out-of-range counts, across clocks: one line once it sits outside what the model learned on
        self._watch = RangeWatch(detector, lambda problem: self._warn_once("outside range", f"{problem}; {OUTSIDE_FIX}"))
        self._arrivals: dict[int, int] = {}  # tick stamp -> arrival of the frame whose push scored it (latency)
        self._latency: list[float] = []
        self._jump_said = -1e9
        self._was_connected = False  # a first connection that fails is "not yet", not "lost"
        #: what the model reads, known before connecting; warmed up then, so the first frames do not queue behind it
        self._probe = OnlineDetector(detector, profile=profile, **online_options)

    def ticks_since(self, ticks_seen: int, alarms_seen: int) -> tuple[list[TickScore], list[float], int, int]:
        """While it runs (from another thread), for a long session's monitor: the ticks scored since `ticks_seen`
        (those the session still keeps; `latency_ns` runs from message arrival to score, `stages` say where it
        went), the latencies in ms of the alarm lines since `alarms_seen` (arrival to the line), and the counts now."""
        take = self._take
        if take is None:
            return [], [], 0, 0
        taken, alarms = take.taken, list(self._latency)
        for _ in range(5):  # the session's thread appends meanwhile
            try:
                kept = list(take.result.ticks)
                break
            except RuntimeError:
                continue
        else:
            kept = []
        fresh = kept[len(kept) - min(len(kept), max(0, taken - ticks_seen)):]
        return fresh, alarms[alarms_seen:], taken, len(alarms)

    # ------------------------------------------------------------ the loop

    def run(self) -> LiveResult:
        self._probe.warm_up(WARM_AUDIO_RATE)  # the model's first call and librosa's compilation: seconds, before data
        receiver = Receiver(self.url, self.profile, self.frames, self.events, self.counters, self.stop, self.give_up_s,
                            self.publish_alarm)
        self._receiver = receiver
        receiver.start()
        stopped_by = ""
        try:
            try:
                stopped_by = self._loop()
            except KeyboardInterrupt as exc:
                stopped_by = "SIGTERM" if isinstance(exc, Terminated) else "Ctrl-C"
            self.stop.set()
            receiver.join(timeout=2.0)
            self._events()
            self._drain()
            return self._finish(stopped_by)
        except BaseException:
            self.stop.set()
            self._abort()
            raise

    def _loop(self) -> str:
        while True:
            ended = self._events()
            if ended:
                return ended
            if self.stop.is_set():
                return "stopped"
            try:
                item = self.frames.get(timeout=0.05)
            except queue.Empty:
                continue
            ended = self._events()  # the receiver says what it subscribed to before the frames of it come
            self._frame(*item)
            if self.counters.dropped and "dropped" not in self._warned:
                self._warn_once("dropped", f"the detector falls behind the server: messages are dropped (queue of "
                                f"{self.frames.maxsize} full); the count is in the summary (--queue holds more)")
            if ended:
                return ended

    def _events(self) -> str:
        ended = ""
        while True:
            try:
                event = self.events.get_nowait()
            except queue.Empty:
                return ended
            ended = self._event(event) or ended

    def _drain(self) -> None:
        """Frames already received when the session ends are scored and recorded too."""
        while True:
            try:
                item = self.frames.get_nowait()
            except queue.Empty:
                return
            self._frame(*item)

    def _event(self, event) -> str:
        kind = event[0]
        if kind == "connected":
            _, subprotocol, lost_at = event
            if lost_at is None or not self._was_connected:  # a server not up yet at first is no reconnect
                self.say(f"connected to {self.url} ({subprotocol})")
            else:
                self.counters.reconnects += 1
                self.say(f"reconnected to {self.url} after {time.monotonic() - lost_at:.1f} s")
            self._was_connected = True
        elif kind == "lost":
            if self._was_connected:
                self.say(f"lost {self.url} ({event[1]}); reconnecting")
            else:
                self._warn_once("not yet", f"{self.url}: no server answers yet ({event[1]}); trying again")
        elif kind == "advertise":
            _, roles, problems = event
            for line in problems:
                self._warn_once(line, line)
            self.roles.update(roles)
            if self._online is None:
                used = self._used_roles()
                missing = [r for r in used if r not in self.roles]
                for role in missing:
                    self._warn_once(f"missing {role}", f"no topic for role {role} (looked for "
                                    f"{', '.join(self.profile.candidates(role)) or 'none'}); its modality stays stale "
                                    "(pass a --profile naming the right topic)")
        elif kind == "unadvertise":
            self._warn_once(f"unadvertise {event[1]}", f"{event[1]}: the server stopped advertising it")
        elif kind == "no_publish":
            self._warn_once("no_publish", event[1])
        elif kind in ("gone", "fatal"):
            self.say(event[1])
            return event[1]
        return ""

    def _used_roles(self) -> tuple[str, ...]:
        return self._probe.used_roles

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.say(f"warning: {text}")

    # ------------------------------------------------------------ one frame

    def _frame(self, channel: Channel, log_time: int, payload: bytes, arrival: int) -> None:
        last = self._last_time.get(channel.topic)
        # a message the server sends once a clock, again no later than before: the next clock's (a loop shows its
        # jump on the other topics later) or a resend; carried into the next clock's bag, never twice into this one
        repeat = last is not None and log_time <= last
        if last is not None and log_time < last - CLOCK_JUMP_NS:
            self.counters.clock_jumps += 1  # per topic; said once per jump (every topic's clock jumps with it)
            recording = self._bag is not None
            self._new_clock()
            repeat = False  # the first of the new clock
            now = time.monotonic()
            if now - self._jump_said > JUMP_SAID_S:
                bag = f"; the recording goes on in {self._next_bag_path().name}" if recording else ""
                self.say(f"clock jumped back {(last - log_time) / 1e9:.1f} s ({channel.topic}): a new clock; the detector "
                         f"starts over{bag}")
            self._jump_said = now
        self._last_time[channel.topic] = log_time
        self._check_session_length(log_time)
        if channel.role is None:  # the trial info: who the trial is, recorded for `view` and `label review`
            info = _trial_info_of(channel, payload)
            trial = info.get("trial_id") if info is not None else None
            if trial is not None and self._last_trial is not None and trial != self._last_trial:
                if self._clock_trial is not None:
                    # another trial on a clock that went on (forward, as `serve A B` plays B): one bag, one trial
                    recording = self._bag is not None
                    self._new_clock()
                    self._last_time[channel.topic] = self._clock_start_ns = log_time  # B's clock: a wrap back shows
                    bag = f"; the recording goes on in {self._next_bag_path().name}" if recording else ""
                    self.say(f"a new trial from the server ({clean(str(trial), 80)}): the detector starts over{bag}")
                # what the server sent once for the trial before (its audio format) is not this one's: it sends its own
                self._once_per_clock.clear()
                self._audio = None
            if trial is not None:
                self._last_trial = trial
                self._clock_trial = self._clock_trial or trial
            self._once_per_clock[channel.topic] = (channel, payload)
            if not repeat:
                self._record(channel, log_time, payload)
            if not self._trial_info and info is not None:
                self._trial_info = info
            return
        role = channel.role
        if self._online is None:
            self._start(log_time)
        if kind_of(role).name == "audio_info":
            self._once_per_clock[channel.topic] = (channel, payload)
            if not repeat:
                self._record(channel, log_time, payload)
            self._audio_info(channel, payload)
            return
        if role == "audio" and self._audio is None:
            self._audio_guess(channel, payload)
        wanted = role in self._pushed or role in self._decode_roles
        if not wanted:
            self._record(channel, log_time, payload)
            return
        message = decode_message(role, lambda: channel.deserialize(payload), channel.msgtype, log_time, arrival,
                                 self._audio, self._decode_roles, self.profile, lazy_images=self.sink is None)
        if message.problem:
            bad = self.counters.malformed.get(channel.topic, 0) + 1
            self.counters.malformed[channel.topic] = bad
            if bad == 1:
                self.say(f"warning: {channel.topic}: a payload of {len(payload)} bytes cannot be decoded "
                         f"({message.problem}); such messages are counted and skipped")
            return  # what cannot be decoded is not recorded: the recording replays as it was scored
        self._record(channel, log_time, payload)
        self._arrival = arrival
        feed(message, self._online, self._take, self.sink, self._pushed)

    def _check_session_length(self, log_time: int) -> None:
        """One warning once the current clock has run well past the longest trial the model was tuned on."""
        if self._clock_start_ns is None:
            self._clock_start_ns = log_time
        ran_s = (log_time - self._clock_start_ns) / 1e9
        if runs_longer_than_trained(self._trained_s, ran_s):
            self._warn_once("longer than trained", f"{longer_problem(f'this session has run {ran_s:.0f} s', self._trained_s)}; "
                            f"{LONGER_FIX}")

    def _start(self, first_ns: int) -> None:
        info = self._trial_info
        trial_id = clean(info.get("trial_id"), 200) if info.get("trial_id") else f"live-{time.strftime('%Y%m%d-%H%M%S')}"
        meta = TrialMeta(trial_id=trial_id, source=self.url, format="foxglove-websocket", start_ns=int(first_ns),
                         end_ns=int(first_ns), object=info.get("object"), pattern=info.get("pattern"),
                         condition=info.get("condition"))
        present = set(self.roles)
        start_roles = [r for r in GRID_ROLES if r in present]
        online = OnlineDetector(self.detector, start_roles=start_roles, profile=self.profile, **self.online_options)
        self._start_roles = start_roles
        self._pushed = {r for r in FEATURE_ROLES if r in present and (r in GRID_ROLES or r in online.used_roles)}
        shown = {r for r in present if self.sink is not None and r not in self._pushed and kind_of(r).view is not None}
        self._decode_roles = self._pushed | shown if self.sink is not None else set(online.used_roles)
        result = TrialReplay(
            trial_id=trial_id, path=self.url, meta=meta, drop_ns=None, drop_source="none", excluded=False,
            modalities=online.modalities, threshold=online.threshold, speed=1.0, role=None,
            rule="" if self.detector.alarm_policy_ is None else self.detector.alarm_policy_.describe(),
            score_name=self.detector.score_name,
        )
        if self.keep_ticks is not None:
            result.ticks = deque(maxlen=int(self.keep_ticks))
        self._online = online
        self._arrival = 0
        self._take = TickTaker(online, result, self.sink, None, self._alarmed, self._watch)
        if self.sink is not None:
            self.sink.begin(_LiveTrial(meta, self.profile), result)

    def _new_clock(self) -> None:
        """The server's clock went back (a restarted robot, a looping bag) or a new trial began on it: what is
        pending is scored, then a fresh detector takes the new clock; the ticks go on into the same result and
        viewer trial, the recording into a new bag."""
        self._last_time.clear()
        self._clock_start_ns = None
        self._clock_trial = None
        self._close_bag()  # one clock a bag: a bag whose clock goes back replays as something else than what ran
        if self._online is None:
            return
        finish(self._online, self._audio, self._take)
        self._take.result.counters = self._online.counters
        fresh = OnlineDetector(self.detector, start_roles=self._start_roles, profile=self.profile, **self.online_options)
        self._online = self._take.online = fresh
        self._take.previous_alarm = False
        if self._audio is not None:
            self._audio = AudioStreamDecoder(self._audio.fmt)

    def _alarmed(self, onset: AlarmOnset) -> None:
        latency_ns = time.perf_counter_ns() - self._arrival if self._arrival else 0
        self._latency.append(latency_ns / 1e6)
        if self.publish_alarm is not None:
            # the trial the server says is on now (the session's one result keeps the first trial's id)
            alarm = {"trial_id": self._clock_trial or onset.trial_id, "stamp_ns": onset.stamp_ns, "score": onset.score,
                     "channel": onset.channel}
            if self._receiver.send_alarm(alarm):
                self.counters.published += 1
        if self.on_alarm is not None:
            self.on_alarm(onset, latency_ns)

    def _audio_info(self, channel: Channel, payload: bytes) -> None:
        if self._audio is not None:
            return
        message = decode_message("audio_info", lambda: channel.deserialize(payload), channel.msgtype, 0, 0, None,
                                 {"audio_info"}, self.profile)
        if message.data is None:
            self._warn_once("audio_info", f"{channel.topic}: audio info cannot be decoded ({message.problem}); "
                            "the format is guessed from the audio")
            return
        self._audio = AudioStreamDecoder(message.data)

    def _audio_guess(self, channel: Channel, payload: bytes) -> None:
        from slipviz.recordings.bag import sniff_audio_format

        message = decode_message("audio", lambda: channel.deserialize(payload), channel.msgtype, 0, 0, None,
                                 {"audio"}, self.profile)
        if message.data is None:
            return
        fmt = sniff_audio_format([message.data])
        self._warn_once("no audio info", f"no audio info before the first audio chunk; assuming {fmt.coding_format} "
                        f"{fmt.sample_format} {fmt.channels} ch {fmt.sample_rate} Hz")
        self._audio = AudioStreamDecoder(fmt)

    # ------------------------------------------------------------ recording

    def _next_bag_path(self) -> Path:
        """Where the next clock's bag goes: OUT first, then OUT-2, OUT-3, ... (an earlier session's were refused or,
        with `replace_record`, removed when the session began)."""
        n = len(self._records) + 1
        return self.record if n == 1 else self.record.with_name(f"{self.record.name}-{n}")

    def _close_bag(self) -> None:
        bag, self._bag, self._conns = self._bag, None, {}  # detached first: a Ctrl-C while it closes does not close it twice
        if bag is not None:
            bag.__exit__(None, None, None)
            self._records.append(Path(bag.final))
            self._ids_in_bags |= self._ids_in_bag
            self._ids_in_bag = set()

    def _record(self, channel: Channel, log_time: int, payload: bytes) -> None:
        if self.record is None:
            return
        if self._bag is None:
            from slipviz.recordings.synth.writer import AtomicBag

            path = self._next_bag_path()
            path.parent.mkdir(parents=True, exist_ok=True)
            self._bag = AtomicBag(path.parent, path.name, "ros2-mcap")
            self._bag.__enter__()
            self._carried = {}
            if self._records:  # a later clock: what the server sent once, again (the trial info as a trial of its own)
                for once, data in self._once_per_clock.values():
                    if once is not channel:
                        self._write(once, log_time, data)
                        self._carried[once.topic] = data
        if self._carried.pop(channel.topic, None) == payload:
            return  # the server sent it again on this clock, as carried over: once in the bag (twice read as duplicates)
        self._write(channel, log_time, payload)

    def _write(self, channel: Channel, log_time: int, payload: bytes) -> None:
        data = channel.as_cdr(payload)
        info = _trial_info_of(channel, payload) if channel.role is None else None
        if info is not None and isinstance(info.get("trial_id"), str):
            trial = info["trial_id"]
            if trial in self._ids_in_bags:  # each bag its own trial: a second bag of one id is refused by datasets
                info["trial_id"] = f"{trial}-{len(self._records) + 1}"
                message = channel.deserialize(payload)
                data = bytes(channel.store.serialize_cdr(type(message)(data=json.dumps(info, sort_keys=True)),
                                                         channel.msgtype))
            self._ids_in_bag.add(trial)
        conn = self._conns.get(channel.topic)
        if conn is None:
            conn = self._bag.connection(channel.topic, channel.msgtype, channel.store)
            self._conns[channel.topic] = conn
        self._bag.write(conn, log_time, data)

    # ------------------------------------------------------------ the end

    def _finish(self, stopped_by: str) -> LiveResult:
        result = None
        if self._online is not None:
            finish(self._online, self._audio, self._take)
            result = self._take.result
            result.counters = self._online.counters
            if self.sink is not None:
                self.sink.end(result)
        if self._take is not None:
            self.counters.ticks = self._take.taken
        self._close_bag()
        written = self._records[0] if self._records else None
        return LiveResult(result, self.counters, written, stopped_by, self._latency, list(self._records))

    def _abort(self) -> None:
        bag, self._bag = self._bag, None
        if bag is not None:
            bag.__exit__(LiveError, LiveError("aborted"), None)
        if self._records:  # the earlier clocks' bags were finished whole: kept, and said, since the session failed
            self.say(f"kept {', '.join(map(str, self._records))} (the clocks before the failure, whole)")
        abort = getattr(self.sink, "abort", None)
        if abort is not None:
            abort()


def _trial_info_of(channel: Channel, payload: bytes) -> dict | None:
    """The JSON object of a trial info message (slipviz's own topic); None for anything else or what cannot be read."""
    try:
        info = json.loads(channel.deserialize(payload).data)
    except Exception:
        return None
    return info if isinstance(info, dict) else None
