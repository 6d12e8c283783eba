"""Replay bags through the online detector as if they were live.

Each bag's messages come out of rosbags' AnyReader in bag-time (receive)
order, are decoded one by one (slipviz/recordings/decoders.py, the stamp
rule of the bag reader: header stamp, else receive time) and pushed into an
OnlineDetector. With `speed` set, the loop sleeps so that bag time runs at
`speed` x wall time; `speed=None` plays as fast as possible.

Latency per tick is measured inside the loop: from the moment the message
that completed the tick came out of the reader (before it was deserialised
and decoded) to the moment its score was ready. Without a sink, camera frames
are passed as LazyPayload: a frame stamped after the pending ticks is decoded
after they are scored (none of them takes it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from slipviz.evaluation.metrics import TrialEvent, event_summary, false_alarms_per_min, trial_events
from slipviz.evaluation.split import trial_role
from slipviz.evaluation.unseen import (LONGER_FIX, OUTSIDE_FIX, RangeWatch, longer_problem, runs_longer_than_trained,
                                        trained_trial_s)
from slipviz.features.sync import slip_labels
from slipviz.online.detector import AudioChunk, LazyPayload, OnlineCounters, OnlineDetector, TickScore, latency_percentiles
from slipviz.recordings import decoders as dec
from slipviz.errors import DecodeError, SlipvizError, clean, warn
from slipviz.features.modalities import FEATURE_ROLES, GRID_ROLES
from slipviz.recordings.messages import decode, kind_of
from slipviz.recordings.profile import HSR, ROLES, TopicProfile
from slipviz.recordings.types import TrialLabel, TrialMeta, effective_drop

#: MP3 is re-decoded from its start as bytes arrive; the newest samples wait for the next frames
#: (a decoder's last output frames change once more data follows)
MP3_HOLDBACK_FRAMES = 2304


class ReplayError(SlipvizError):
    pass


# ---------------------------------------------------------------- audio


class AudioStreamDecoder:
    """Audio chunks -> float32 (n, channels) samples as they arrive (the same samples as decode_audio on all)."""

    def __init__(self, fmt: dec.AudioFormat):
        fmt.validate()
        self.fmt = fmt
        self._rest = b""
        self._mp3 = bytearray()
        self._emitted = 0
        self._first_ns: int | None = None

    def feed(self, chunk: bytes, stamp_ns: int) -> tuple[int, np.ndarray]:
        """(stamp of the first sample returned, samples); samples may be empty.

        PCM keeps the chunk's stamp. MP3 output does not line up with chunks:
        its samples are stamped from the first chunk's stamp and their position,
        the offline reader's convention.
        """
        if self._first_ns is None:
            self._first_ns = int(stamp_ns)
        if self.fmt.coding_format == "mp3":
            self._mp3 += chunk
            start = self._emitted
            return self._stamp_of(start), self._mp3_samples(final=False)
        data = self._rest + chunk
        usable = len(data) - len(data) % self.fmt.frame_bytes
        self._rest = data[usable:]
        if usable == 0:
            return int(stamp_ns), np.zeros((0, self.fmt.channels), np.float32)
        return int(stamp_ns), dec.decode_audio([data[:usable]], self.fmt)

    def finish(self) -> tuple[int, np.ndarray]:
        start = self._emitted
        if self.fmt.coding_format == "mp3" and self._mp3:
            return self._stamp_of(start), self._mp3_samples(final=True)
        return self._stamp_of(start), np.zeros((0, self.fmt.channels), np.float32)

    def _stamp_of(self, position: int) -> int:
        return (self._first_ns or 0) + int(round(position * 1e9 / self.fmt.sample_rate))

    def _mp3_samples(self, final: bool) -> np.ndarray:
        try:
            samples = dec.decode_audio([bytes(self._mp3)], self.fmt)
        except DecodeError:
            return np.zeros((0, self.fmt.channels), np.float32)  # too few bytes for a frame yet
        upto = len(samples) if final else max(self._emitted, len(samples) - MP3_HOLDBACK_FRAMES)
        out = samples[self._emitted : upto]
        self._emitted = upto
        return out


# ---------------------------------------------------------------- results


@dataclass(frozen=True)
class AlarmOnset:
    trial_id: str
    stamp_ns: int
    score: float
    after_drop_s: float | None  # negative: before the drop (a false alarm); None: no drop known
    channel: str = "model"  # which member made the score (a fused model: "learned", "early", ...)


@dataclass
class TrialReplay:
    """One trial played through the online detector."""

    trial_id: str
    path: str
    meta: TrialMeta
    drop_ns: int | None
    drop_source: str
    excluded: bool
    modalities: tuple[str, ...]
    threshold: float
    ticks: list[TickScore] = field(default_factory=list)
    onsets: list[AlarmOnset] = field(default_factory=list)
    counters: OnlineCounters = field(default_factory=OnlineCounters)
    messages: int = 0
    wall_s: float = 0.0
    bag_s: float = 0.0
    speed: float | None = None
    role: str | None = None  # what the model's training did with this trial (evaluation.split.trial_role)
    rule: str = ""  # the stored alarm policy whose level `threshold` is ("" = each tick over the threshold)
    score_name: str = "NAP"  # what the model's score is called

    @property
    def stamps_ns(self) -> np.ndarray:
        return np.array([t.stamp_ns for t in self.ticks], np.int64)

    @property
    def scores(self) -> np.ndarray:
        return np.array([t.score for t in self.ticks], np.float64)

    @property
    def alarms(self) -> np.ndarray:
        return np.array([t.alarm for t in self.ticks], bool)

    @property
    def stale(self) -> np.ndarray:
        """bool (n, len(modalities))."""
        return np.array([[t.stale[m] for m in self.modalities] for t in self.ticks], bool).reshape(-1, len(self.modalities))

    @property
    def latency(self) -> dict[str, float]:
        return latency_percentiles([t.latency_ns for t in self.ticks])

    @property
    def event(self) -> TrialEvent:
        stamps = self.stamps_ns
        t_drop = (stamps - self.drop_ns) / 1e9 if self.drop_ns is not None else np.full(len(stamps), np.nan)
        label = slip_labels(stamps, self.drop_ns)
        return trial_events(np.full(len(stamps), self.trial_id), t_drop, label, self.alarms)[0]

    @property
    def false_alarms_per_min(self) -> float:
        return false_alarms_per_min(self.event.false_alarms, self.event.normal_s)


class ReplaySink(Protocol):
    """Where a replay streams to (the live Rerun logger implements it)."""

    def begin(self, recording, replay: TrialReplay) -> None: ...

    def message(self, role: str, stamp_ns: int, data: Any, jpeg: bytes | None) -> None: ...

    def tick(self, tick: TickScore) -> None: ...

    def alarm(self, onset: AlarmOnset) -> None: ...

    def end(self, replay: TrialReplay) -> None: ...


# ---------------------------------------------------------------- decoding


def _audio_format(recording) -> dec.AudioFormat | None:
    if not recording.has("audio"):
        return None
    # the bag reader's own guess when audio_info is missing, so online and offline decode the same samples
    return recording.audio_format(guess=True)



# ---------------------------------------------------------------- the loop


def replay_recording(
    path: Path | str,
    detector,
    *,
    speed: float | None = None,
    sink: ReplaySink | None = None,
    label: TrialLabel | None = None,
    labels: Mapping[str, TrialLabel] | None = None,
    profile: TopicProfile = HSR,
    on_alarm: Callable[[AlarmOnset], None] | None = None,
    keep_features: bool = False,
    lazy_images: bool = True,
    warn_longer: bool = True,
    watch: RangeWatch | None = None,
    **online_options,
) -> TrialReplay:
    """Play one bag through a fresh OnlineDetector; see the module doc.

    `label` (or the entry of `labels` for the bag's trial id) overrides the detected drop.
    `lazy_images` (without a sink): camera frames are decoded after the ticks their stamps complete.
    `warn_longer`: a warning, before it plays, when the bag runs well past the longest trial the model was tuned on.
    `watch`: the replay's out-of-range counts (`unseen.RangeWatch`), which this bag's ticks go on.
    """
    from slipviz.recordings.bag import BagRecording

    if speed is not None and not speed > 0:
        raise ReplayError(f"speed {speed} must be above 0 (or None: as fast as possible)")
    recording = BagRecording(path, profile)
    try:
        meta = recording.meta
        if label is None and labels:
            label = labels.get(meta.trial_id)
        drop_ns, drop_source = effective_drop(meta, label)
        # as offline: the grid spans every grid-defining stream the bag has; other streams only when the model reads them
        online = OnlineDetector(detector, start_roles=[r for r in GRID_ROLES if recording.has(r)],
                                keep_features=keep_features, profile=profile, **online_options)
        present = [r for r in FEATURE_ROLES if recording.has(r) and (r in GRID_ROLES or r in online.used_roles)]
        missing = [r for r in online.used_roles if r not in present]
        if missing:
            warn(path, f"trial {meta.trial_id} has no {', '.join(missing)} stream", "those modalities stay stale (zeros) in the replay")
        trained_s = trained_trial_s(detector)
        if warn_longer and runs_longer_than_trained(trained_s, meta.duration_s):
            warn(path, longer_problem(f"trial {meta.trial_id} runs {meta.duration_s:.1f} s", trained_s), LONGER_FIX)
        result = TrialReplay(
            trial_id=meta.trial_id, path=str(path), meta=meta, drop_ns=drop_ns, drop_source=drop_source,
            excluded=bool(label is not None and label.excluded), modalities=online.modalities,
            threshold=online.threshold, speed=speed,
            role=trial_role(detector.training_context_, meta.trial_id),
            rule="" if detector.alarm_policy_ is None else detector.alarm_policy_.describe(),
            score_name=detector.score_name,
        )
        fmt = _audio_format(recording)
        audio = AudioStreamDecoder(fmt) if fmt is not None else None
        online.warm_up(fmt.sample_rate if fmt is not None else None)  # outside the timed loop
        # a viewer also plots the streams the detector does not read (the gripper's joints and commands)
        shown = [r for r in ROLES if sink is not None and recording.has(r) and r not in present and kind_of(r).view is not None]
        decode_roles = set(present) | set(shown) if sink is not None else set(online.used_roles)
        if sink is not None:
            sink.begin(recording, result)
        if result.role in ("train", "validation"):
            watch = None  # in-sample: as offline, a trial that trained or tuned the model says nothing of the range
        try:
            _play(recording, online=online, result=result, sink=sink, speed=speed, present=present, shown=shown, audio=audio,
                  decode_roles=decode_roles, drop_ns=drop_ns, on_alarm=on_alarm, lazy=lazy_images and sink is None,
                  watch=watch)
        except BaseException:
            abort = getattr(sink, "abort", None)
            if abort is not None:
                abort()
            raise
        result.counters = online.counters
        if sink is not None:
            sink.end(result)
        return result
    finally:
        recording.close()


def feed(message: "DecodedMessage", online, take: "TickTaker", sink: ReplaySink | None, pushed: set[str]) -> None:
    """One decoded message into the sink and, for the roles in `pushed`, the detector (replay and live alike)."""
    if message.role not in pushed:  # shown only: the detector's input (and its counts) stay what they were
        if sink is not None and message.data is not None:
            sink.message(message.role, message.stamp_ns, message.data, message.jpeg)
        return
    take.result.messages += 1
    if message.data is None and message.role == "audio" and message.empty:
        return  # a partial PCM frame or MP3 held back: nothing new to hear yet
    if sink is not None and message.data is not None:
        sink.message(message.role, message.stamp_ns, message.data, message.jpeg)
    take(online.push(message.role, message.stamp_ns, message.data, message.arrival_ns))


def finish(online, audio: AudioStreamDecoder | None, take: "TickTaker") -> None:
    """The end of a stream: the audio decoder's held-back samples, then the ticks still pending."""
    if audio is not None:
        tail_stamp, tail = audio.finish()
        if len(tail):
            take(online.push("audio", tail_stamp, AudioChunk(tail, audio.fmt.sample_rate)))
    take(online.flush())


class TickTaker:
    """Scored ticks into a TrialReplay, its sink and the alarm callback: an alarm onset where a tick alarms after one
    that did not (the replay and the live client share it, so their alarms are made alike)."""

    def __init__(self, online, result: TrialReplay, sink: ReplaySink | None, drop_ns: int | None,
                 on_alarm: Callable[[AlarmOnset], None] | None, watch: RangeWatch | None = None):
        self.online, self.result, self.sink, self.drop_ns, self.on_alarm = online, result, sink, drop_ns, on_alarm
        self.watch = watch  # the session's out-of-range counts (`unseen.RangeWatch`), fed after each push's ticks
        self.previous_alarm = False
        self.taken = 0  # ticks taken (a live result may keep only the last of them)

    def __call__(self, ticks: list[TickScore]) -> None:
        result, sink = self.result, self.sink
        for tick in ticks:
            result.ticks.append(tick)
            self.taken += 1
            if sink is not None:
                sink.tick(tick)
            if tick.alarm and not self.previous_alarm:
                after = (tick.stamp_ns - self.drop_ns) / 1e9 if self.drop_ns is not None else None
                fired = self.online.detector.channel(tick.members) if tick.members else "model"
                onset = AlarmOnset(result.trial_id, tick.stamp_ns, tick.score, after, fired)
                result.onsets.append(onset)
                if sink is not None:
                    sink.alarm(onset)
                if self.on_alarm is not None:
                    self.on_alarm(onset)
            self.previous_alarm = tick.alarm
        # the ticks before the drop: the reference is normal operation, and a slip leaves the range by design
        if ticks and self.watch is not None and (self.drop_ns is None or ticks[-1].stamp_ns < self.drop_ns):
            self.watch.update(self.online, self.online.outside_counts())


def _play(recording, *, online, result, sink, speed, present, shown, audio, decode_roles, drop_ns, on_alarm, lazy,
          watch) -> None:
    """The timed loop: read, pace, decode, push, collect."""
    take = TickTaker(online, result, sink, drop_ns, on_alarm, watch)
    wall0 = time.perf_counter()

    def pace(bag_time: int, bag0: int) -> int:
        if speed is not None:
            ahead = (bag_time - bag0) / 1e9 / speed - (time.perf_counter() - wall0)
            if ahead > 0:
                time.sleep(ahead)
        return time.perf_counter_ns()

    first = last = None
    # lazy (no viewer to show them first): camera frames are decoded after the ticks their stamps complete
    pushed = set(present)
    for message in decoded_messages(recording, [*present, *shown], audio, decode_roles, pace, lazy_images=lazy):
        if message.role in pushed:
            first = message.bag_ns if first is None else first
            last = message.bag_ns
        feed(message, online, take, sink, pushed)
    finish(online, audio, take)
    result.wall_s = time.perf_counter() - wall0
    result.bag_s = (last - first) / 1e9 if last is not None else 0.0


@dataclass(frozen=True)
class DecodedMessage:
    role: str
    stamp_ns: int  # header stamp, else receive time (the bag reader's rule)
    bag_ns: int  # receive time
    arrival_ns: int  # perf_counter_ns when it came out of the reader, before decoding
    data: Any  # decoded payload; None when it could not be decoded (or was not asked for)
    jpeg: bytes | None = None
    empty: bool = False  # audio that decoded to no new samples yet
    problem: str = ""  # why it could not be decoded ("" when it was)


def decode_message(role: str, deserialize: Callable[[], Any], msgtype: str, bag_time: int, arrival: int,
                   audio: AudioStreamDecoder | None, decode_roles: set[str], profile: Any = None,
                   lazy_images: bool = False) -> DecodedMessage:
    """One message of `role` as the detector takes it (replay and live alike): stamped by its header, else `bag_time`
    (the receive time); decoded by the message table; None data when it cannot be (the detector counts it)."""
    data = jpeg = None
    empty = False
    problem = ""
    stamp = int(bag_time)
    try:
        msg = deserialize()
        stamp = dec.header_stamp_ns(msg) or stamp
        if role == "audio" and audio is not None:  # the one stateful stream: chunks decode against the ones before
            stamp, samples = audio.feed(dec.audio_data_bytes(msg), stamp)
            empty = len(samples) == 0
            data = None if empty else AudioChunk(samples, audio.fmt.sample_rate)
        elif role in decode_roles and lazy_images and kind_of(role).image:
            data = LazyPayload(lambda: decode(role, msg, msgtype, profile).data)
        elif role in decode_roles:
            decoded = decode(role, msg, msgtype, profile)
            data, jpeg = decoded.data, decoded.jpeg
    except Exception as exc:  # an undecodable message: the detector counts and skips it
        data = None
        problem = clean(str(exc) or type(exc).__name__, 160)
    return DecodedMessage(role, int(stamp), int(bag_time), int(arrival), data, jpeg, empty, problem)


def _readable(messages, path):
    """(conn, bag_time, raw) while the bag can be read: a corrupt chunk part-way ends the replay with a warning,
    and rows whose bag time is no integer (an edited sqlite3 row) are skipped, as the offline reader does."""
    from slipviz.errors import clean, warn

    count = 0
    while True:
        try:
            conn, bag_time, raw = next(messages)
        except StopIteration:
            return
        except Exception as exc:  # rosbags raises many types for a damaged chunk
            warn(path, f"reading stopped after {count} messages ({clean(exc, 160)})", "the replay ends there")
            return
        if type(bag_time) is not int:
            continue
        count += 1
        yield conn, bag_time, raw


def decoded_messages(recording, roles: Sequence[str], audio: AudioStreamDecoder | None = None,
                     decode_roles: set[str] | None = None, pace: Callable[[int, int], int] | None = None,
                     lazy_images: bool = False):
    """The recording's messages of `roles` in bag-time order, decoded one by one.

    `pace(bag_ns, first_bag_ns)` runs before each message is decoded (sleep there
    to replay in real time) and returns its arrival time (perf_counter_ns).
    `lazy_images`: camera frames come as LazyPayload (decoded when the detector
    asks; their JPEG bytes are not kept).
    """
    from slipviz.recordings.bag import open_reader

    decode_roles = set(roles) if decode_roles is None else decode_roles
    profile = getattr(recording, "profile", None)
    reader = open_reader(recording.paths)
    try:
        wanted = {(recording.streams[r].topic, recording.streams[r].msgtype): r for r in roles}
        conns = [c for c in reader.connections if (c.topic, c.msgtype) in wanted]
        role_of = {id(c): wanted[(c.topic, c.msgtype)] for c in conns}
        bag0 = None
        for conn, bag_time, raw in _readable(reader.messages(connections=conns), recording.path):
            bag0 = bag_time if bag0 is None else bag0
            arrival = pace(bag_time, bag0) if pace is not None else time.perf_counter_ns()
            yield decode_message(role_of[id(conn)], lambda raw=raw, t=conn.msgtype: reader.deserialize(raw, t), conn.msgtype,
                                 bag_time, arrival, audio, decode_roles, profile, lazy_images)
    finally:
        reader.close()


def replay(
    paths: Sequence[Path | str],
    model,
    speed: float | None = 1.0,
    sink: ReplaySink | None = None,
    *,
    labels: Mapping[str, TrialLabel] | None = None,
    profile: TopicProfile = HSR,
    on_alarm: Callable[[AlarmOnset], None] | None = None,
    on_trial: Callable[[TrialReplay], None] | None = None,
    **online_options,
) -> list[TrialReplay]:
    """Replay every bag under `paths` (folders expand) through the detector `model` (a SlipDetector or its file).

    A bag that cannot be opened is skipped with a warning when there are others.
    """
    from slipviz.recordings.source import find_recordings, is_authors_trial

    detector = model
    if isinstance(model, (str, Path)):
        from slipviz.model.contract import load_model

        detector = load_model(model)
    found = [p for p in find_recordings(paths) if not is_authors_trial(p)]
    if not found:
        raise ReplayError(f"no bag found under {', '.join(str(p) for p in paths)}; pass ROS 1 / ROS 2 bags or folders of them")
    labels = labels or {}
    results: list[TrialReplay] = []
    trained_s, warned_longer = trained_trial_s(detector), False  # one such warning a replay, not one a bag
    # one for the whole replay: a session of short trials is judged on all its ticks
    watch = RangeWatch(detector, lambda problem: warn("replay", problem, OUTSIDE_FIX))
    for path in found:
        try:
            result = replay_recording(path, detector, speed=speed, sink=sink, labels=labels, profile=profile,
                                      on_alarm=on_alarm, warn_longer=not warned_longer, watch=watch, **online_options)
        except SlipvizError as exc:
            if len(found) == 1:
                raise
            warn(path, f"not replayed ({exc})", "the other trials are replayed")
            continue
        results.append(result)
        warned_longer = warned_longer or runs_longer_than_trained(trained_s, result.meta.duration_s)
        if on_trial is not None:
            on_trial(result)
    if not results:
        raise ReplayError(f"none of the {len(found)} bags could be replayed; see the warnings above")
    return results


def replay_summary(results: Sequence[TrialReplay]) -> dict[str, Any]:
    """What a replay of several trials came to: the event summary of the trials not excluded, and the latency.

    Slips count where a drop is known; false alarms are alarm onsets of normal
    operation per minute of it (evaluation.metrics.false_alarms_per_min).
    """
    kept = [r for r in results if not r.excluded]
    summary = event_summary([r.event for r in kept])
    summary["latency"] = latency_percentiles([t.latency_ns for r in results for t in r.ticks])
    summary["dropped_messages"] = int(sum(r.counters.backwards + r.counters.invalid for r in results))
    return summary


def verdict(result: TrialReplay) -> str:
    """One trial's outcome in words."""
    if result.excluded:
        return "excluded"
    if result.drop_ns is None:
        return "no drop known"
    event = result.event
    return f"detected {event.delay_s * 1000:.0f} ms after the drop" if event.detected else "missed"
