"""The slip detector as it runs on the robot: messages in, one score per 10 Hz tick out.

`OnlineDetector.push` takes decoded messages in arrival order, any role at
any rate, and returns the ticks that became complete. It computes exactly
the offline features (features/extract.py) from what has arrived so far:

- grid: starts when every stream in use has delivered its first message, at
  the latest first stamp (the offline grid's start); ticks every 100 ms.
- tick t takes from each stream the latest sample stamped <= t; older than
  the tolerance -> stale (offline rule, features/sync.py).
- tick t is *complete* once every stream in use has delivered a message
  stamped >= t (audio: samples up to t). A stream that lags more than
  `max_wait_ns` of stream time behind the newest stamp seen is not waited
  for: the tick is *forced*, the lagging modality marked stale and its last
  value reused (zeros before its first message).
- kept state is small: the samples per stream that a pending tick may still
  need (images resized to 32x32 on arrival), the first wrench reading (the
  weight's reference), and a rolling mono audio buffer indexed by absolute
  sample position from the first chunk's stamp.
- after a push's ticks are out, each stream may compute ahead what the next
  ticks will take from it (`OnlineStream.prepare`: the MFCC of a tick whose
  audio has arrived), so a tick completed by another stream waits only for
  the model. Each tick's latency is split into STAGES (TickScore.stages).
- a payload may be a LazyPayload: the ticks before its stamp are emitted
  on the stamp alone (they take nothing from it), then it is decoded, so
  the camera frame that completes a tick is decoded after that tick's score.
- the ticks one push completes (those that waited on a stalled camera, say)
  are scored in one call of the model, which reads its weights once for
  them all (`batch_ticks`): the last of them no longer waits for the scores
  of the others one by one. Rows are scored in a batch as offline.
- a camera frame is integrated (its conv branch of the model run) after the
  push that brought it, when the stream's next frame is not due before the
  next tick (the frame that tick will take), so the tick's score runs the
  autoencoder and NAP only; the same block, computed at the tick otherwise.
  For a fused or hybrid model a frame's block is everything its members take
  of that camera alone (`FusedDetector.integrated_block`): the whole score of
  a member on that camera, other members' conv branches, the learned
  member's branch means; the tick runs what needs its other sensors. Frames
  are integrated for every pending tick, not only the next: a microphone
  chunk completes several ticks at once, after their frames have arrived.
- opt-in (`parallel_members`, `--member-thread`): a fused model's member with
  the widest input (the hybrid's early member, whose weights dominate a tick)
  scores on one worker thread while the other members score on the caller's;
  the same scores. Off by default: the members read memory, not compute, and
  on a busy host and on a second, idle one the thread made the tick slower.
- a tick that waits only on a stream overdue by `speculate_after_ns` of
  stream time (a stalled camera: its next frame, due within ~70 ms, has not
  come) is scored ahead on what has arrived, one such tick per push, while
  the robot's CPU would otherwise idle. When the tick completes, its rows are
  compared with those it was scored on: equal (the stalled frames never came:
  a dropped run) -> that score is used, so the ticks a resuming camera
  completes together wait for the newest of them alone; different (a frame
  stamped before the tick came late) -> scored afresh. Exact either way.
- a model whose scores have history (a fused model's causal context member,
  a learned or hybrid model's windows): the detector keeps its
  `history_stream()` for the trial (one OnlineDetector per trial) and feeds
  it every emitted tick's rows, as offline's windows are taken over the
  trial's rows. A tick of such a model scored ahead pushes its rows into a
  fork of that history (`fork()`); used, the fork becomes the trial's
  history; a tick scored afresh drops every later score ahead.

Robustness (never raises on data; every case has a counter in `counters`):
- a stamp not after its stream's previous one (clock going back, duplicate)
  is dropped; after `resync_after` such drops in a row the stream adopts the
  new clock (the earlier stamp was the outlier).
- NaN / wrong-shaped wrench or images are dropped (the last good value is
  reused, stale by the tolerance rule); NaN audio is zeroed and its windows
  are stale.
- an audio chunk stamped more than 50 ms after the end of the previous one
  (a gap) is placed at its stamp; the gap is zero-filled and its windows stale.
- stream time (what max_wait counts on) is the second newest stream's stamp
  once three streams run, so one stream leaping ahead forces nothing.
- a forward clock jump: ticks inside it are emitted stale up to `jump_ns`;
  beyond that the grid re-anchors on its own phase just before the new time
  (the skipped ticks are counted, not emitted). When the newest stamp falls
  back more than `jump_ns` behind the grid (a clock reset), the grid
  re-anchors backwards the same way.
- a stream in use that never starts: after `start_wait_ns` of stream time the
  grid starts without it; that modality is stale (zeros) until it delivers.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from functools import cache
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence

import numpy as np

from slipviz.features import mfcc as mfcc_mod
from slipviz.features.modalities import GRID_LEAD_NS, GRID_ROLES, OnlineContext, OnlineStream, SampleStream, modality, ordered
from slipviz.features.sync import DEFAULT_TOLERANCE_NS, TICK_NS

if TYPE_CHECKING:
    from slipviz.model.contract import FrameDetector

DEFAULT_MAX_WAIT_NS = 300_000_000
DEFAULT_JUMP_NS = 2_000_000_000
DEFAULT_START_WAIT_NS = 1_000_000_000
#: the most ticks scored in one model call (a push completes a few: those that waited on a stalled stream)
MAX_BATCH = 16
#: a pending tick this far behind stream time waits on a stalled stream: scored ahead. A 30 Hz camera's frame
#: after tick t is stamped by t + 33 ms and arrives ~30 ms later, so a healthy stream never reaches this
DEFAULT_SPECULATE_AFTER_NS = 100_000_000


@dataclass(frozen=True)
class AudioChunk:
    """One microphone message, decoded: float32 samples (n, channels) or (n,) in [-1, 1]."""

    samples: np.ndarray
    rate: int


class LazyPayload:
    """A message's payload decoded only when the detector asks (`value()`: None when it cannot be decoded).

    A camera frame stamped after the next pending tick is not that tick's: the
    ticks before its stamp are emitted on the stamp alone, then the frame is
    decoded (the replay passes frames so, unless a viewer needs them first).
    """

    __slots__ = ("_decode",)

    def __init__(self, decode: Callable[[], Any]):
        self._decode = decode

    def value(self) -> Any:
        try:
            return self._decode()
        except Exception:  # an undecodable message: the detector counts and skips it
            return None


@dataclass(frozen=True)
class TickScore:
    stamp_ns: int
    score: float
    alarm: bool
    stale: dict[str, bool]  # modality -> stale at this tick
    latency_ns: int  # arrival of the message that completed the tick -> score ready
    forced: bool = False  # emitted because a stream lagged past max_wait (or at flush), not because all had passed it
    features: dict[str, np.ndarray] | None = None  # the 1-row model inputs, when keep_features is set
    members: dict[str, float] = field(default_factory=dict)  # a fused model: each member's calibrated surprise
    #: where latency_ns went, in ns (see STAGES); they add up to latency_ns
    stages: dict[str, int] = field(default_factory=dict)


#: The stages of a tick's latency, in order (TickScore.stages):
#: decode   arrival of the completing message -> push (the replay reads it there, and decodes it unless lazy)
#: accept   that message's own step (decoding a LazyPayload, validation, the 32 x 32 resize, appending audio)
#: queue    ticks the same push scored before this one's model call (without batch_ticks: one call each), and
#:          the grid's bookkeeping
#: rows     every modality's input row at the ticks of that call (an MFCC not computed ahead, scaling)
#: score    the call of the model: integration network, autoencoder, NAP (a fused model: every member, the rule)
#: alarm    the alarm policy and the result
STAGES: tuple[str, ...] = ("decode", "accept", "queue", "rows", "score", "alarm")


@dataclass
class OnlineCounters:
    messages: int = 0  # accepted
    backwards: int = 0  # dropped: stamp not after the stream's previous one
    resyncs: int = 0  # streams that adopted a clock that went back
    invalid: int = 0  # dropped: NaN, wrong shape, rate change
    unused: int = 0  # roles the model does not use and the grid does not wait for
    late: int = 0  # samples stamped before a tick already emitted
    forced_ticks: int = 0
    speculated_ticks: int = 0  # scored ahead while they waited on an overdue stream
    speculations_used: int = 0  # of those, emitted with that score (their rows had not changed)
    blocks_ahead: int = 0  # camera frames integrated before the tick that takes them
    blocks_used: int = 0  # a tick's camera blocks found integrated (ahead, or by an earlier scoring of the frame)
    blocks_at_tick: int = 0  # a tick's camera blocks not ready: integrated inside its score, which waits for them
    stale_ticks: int = 0  # ticks with at least one stale modality
    skipped_ticks: int = 0  # not emitted: inside a forward clock jump beyond jump_ns
    reanchors: int = 0  # grid moved back after a clock reset
    audio_gaps: int = 0
    started_without: list[str] = field(default_factory=list)  # roles the grid started without

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class OnlineDetector:
    """Feeds a fitted FrameDetector from a live message stream (see the module doc for every rule).

    Each modality the detector uses keeps its own stream state, built by its
    spec in the modality table (the same per-message steps as offline).
    `start_roles` are further roles that gate the grid's start and end as
    offline, where the grid spans every grid-defining stream a recording has
    (pass the roles of the bag to reproduce the offline ticks exactly). Unused
    roles may be pushed with data=None: only their stamps are looked at.
    `arrival_ns` is on the time.perf_counter_ns clock (default: now).
    """

    def __init__(
        self,
        detector: FrameDetector,
        tolerance_ns: int = DEFAULT_TOLERANCE_NS,
        max_wait_ns: int = DEFAULT_MAX_WAIT_NS,
        *,
        start_roles: Iterable[str] = (),
        jump_ns: int = DEFAULT_JUMP_NS,
        start_wait_ns: int = DEFAULT_START_WAIT_NS,
        resync_after: int = 10,
        keep_features: bool = False,
        profile: Any = None,
        compute_ahead: bool = True,
        batch_ticks: bool = True,
        speculate_after_ns: int | None = DEFAULT_SPECULATE_AFTER_NS,
        integrate_ahead: bool = True,
        parallel_members: bool = False,
    ):
        self.detector = detector
        self.modalities: tuple[str, ...] = ordered(detector.modalities)
        self.ft_mode = detector.ft_mode
        # the level alarms are raised over (the stored policy's, else the threshold): what a viewer draws
        self.threshold = float(detector.alarm_level_)
        # the model's alarm policy (k of n, refractory, hysteresis), the same rule as offline; else each tick over the threshold
        policy = detector.alarm_policy_
        self._alarms = policy.stream() if policy is not None else None
        self.tolerance_ns = int(tolerance_ns)
        self.max_wait_ns = int(max_wait_ns)
        self.jump_ns = int(jump_ns)
        self.start_wait_ns = int(start_wait_ns)
        self.resync_after = int(resync_after)
        self.keep_features = keep_features
        self.compute_ahead = compute_ahead  # False: every row computed at its tick (benchmarks/bench_online.py compares)
        self.batch_ticks = batch_ticks  # False: the ticks one push completes are scored one after the other
        self.context = OnlineContext(self.ft_mode, detector.feature_shapes_ or None, profile)
        specs = [modality(m) for m in self.modalities]
        self.used_roles: tuple[str, ...] = tuple(dict.fromkeys(spec.role for spec in specs))
        grid_used = [spec.role for spec in specs if spec.defines_grid]
        extra = [r for r in start_roles if r in GRID_ROLES and r not in grid_used]
        self.grid_roles: tuple[str, ...] = tuple(dict.fromkeys(grid_used + extra))
        self.counters = OnlineCounters()
        self._first: dict[str, int] = {}
        self._last: dict[str, int] = {}  # last accepted stamp per role
        self._back_run: dict[str, int] = {}
        self._streams: dict[str, OnlineStream] = {spec.name: spec.online_stream(self.context, self.tolerance_ns) for spec in specs}
        self._role_streams: dict[str, list[OnlineStream]] = {r: [] for r in self.used_roles}
        for spec in specs:
            self._role_streams[spec.role].append(self._streams[spec.name])
        # a model whose scores have history (context member, learned windows): this trial's, fed every tick's rows
        self._context = detector.history_stream()
        # None: no tick scored ahead. A score with history is scored ahead on a fork of the history after the
        # tick before it (emitted, or itself scored ahead): a chain that holds while each tick's rows hold
        self.speculate_after_ns = None if speculate_after_ns is None else int(speculate_after_ns)
        # tick -> (rows, score, members, the history fork after it or None)
        self._ahead: dict[int, tuple[dict[str, np.ndarray], float, dict[str, float], Any]] = {}
        # a model that works camera frames ahead (`integrated_block`): its camera modalities, worked per frame once
        blocks = detector.image_modalities_ if integrate_ahead else ()
        self._block_modalities: tuple[str, ...] = tuple(m for m in blocks if isinstance(self._streams.get(m), SampleStream))
        # (modality, frame stamp) -> its block: an array (1, width), or {member: array} for a fused model
        self._blocks: dict[tuple[str, int], Any] = {}
        # a fused model's widest member scores on a second thread while the others score on this one
        self._executor = member_executor() if parallel_members and detector.has_members else None
        self._next: int | None = None  # next tick to emit
        self._provisional: tuple[str, int] | None = None  # (role, stamp) of a lazy payload not decoded yet
        self._end = 0  # newest stamp of any grid role (the grid's end at flush)

    def warm_up(self, audio_rate: int | None = None) -> None:
        """Run the model and the MFCC once (librosa compiles on its first call: ~2 s) before data flows."""
        rows = {m: modality(m).empty_row(self.context) for m in self.modalities}
        if self._context is not None:  # warmed on a stream of its own: the trial's history starts with its first tick
            self.detector.score_samples(rows, **self.detector.history_stream().push(rows))
        else:
            self.detector.score_samples(rows)
        if audio_rate:
            mfcc_mod.mfcc_windows(np.zeros((1, mfcc_mod.window_length(audio_rate)), np.float32), audio_rate)

    # ------------------------------------------------------------ input

    def outside_counts(self) -> tuple[np.ndarray, int] | None:
        """The trial's ticks so far and how many were outside the training range, per feature the model's trees
        split on (`Detector.outside_report` reads them); None for a model without a record of its range."""
        return None if self._context is None else self._context.outside_counts()

    @property
    def started(self) -> bool:
        return self._next is not None

    def push(self, role: str, stamp_ns: int, data: Any = None, arrival_ns: int | None = None) -> list[TickScore]:
        """Take one decoded message; return the ticks it completed (often none)."""
        entered = time.perf_counter_ns()
        arrival = entered if arrival_ns is None else int(arrival_ns)
        stamp = int(stamp_ns)
        if role not in self.grid_roles and role not in self.used_roles:
            self.counters.unused += 1
            return []
        last = self._last.get(role)
        if last is not None and stamp <= last:
            run = self._back_run.get(role, 0) + 1
            self._back_run[role] = run
            if run < self.resync_after:
                self.counters.backwards += 1
                return []
            self._resync(role)
        early: list[TickScore] = []
        if isinstance(data, LazyPayload):
            if role in self.used_roles and self._next is not None and stamp > self._next:
                early = self._advance_before(role, stamp, (arrival, entered, entered))
            data = data.value()
        if role in self.used_roles and (data is None or not self._accept(role, stamp, data)):
            self.counters.invalid += 1
            return early
        self._back_run[role] = 0
        self._last[role] = stamp
        # where this role lets the grid start: its first stamp, plus the lead of a stream whose first row needs a
        # window of data (the microphone), as the offline grid (spec.grid_stamps)
        self._first.setdefault(role, stamp + GRID_LEAD_NS.get(role, 0))
        if role in self.grid_roles:
            self._end = max(self._end, stamp)
        self.counters.messages += 1
        if self._next is not None and role in self.used_roles and stamp < self._next - self.tolerance_ns:
            self.counters.late += 1
        return early + self._advance((arrival, entered, time.perf_counter_ns()))

    def _advance_before(self, role: str, stamp: int, clock: tuple[int, int, int]) -> list[TickScore]:
        """The ticks before `stamp` that a message of `role` stamped there completes: its payload is none of theirs."""
        self._provisional = (role, stamp)
        try:
            return self._advance(clock, before=stamp)
        finally:
            self._provisional = None

    def flush(self, arrival_ns: int | None = None) -> list[TickScore]:
        """Emit every remaining tick up to the newest stamp seen (end of a recording)."""
        entered = time.perf_counter_ns()
        arrival = entered if arrival_ns is None else int(arrival_ns)
        if self._next is None:
            if not any(r in self._first for r in self.used_roles):
                return []
            self._start(force=True)
        return self._advance((arrival, entered, entered), final=True)

    def _resync(self, role: str) -> None:
        self.counters.resyncs += 1
        self._last.pop(role, None)
        # the outlier stamp no longer marks the end
        self._end = max((v for r, v in self._last.items() if r in self.grid_roles), default=0)
        for stream in self._role_streams.get(role, ()):
            stream.reset()
        # frames of the adopted clock may repeat stamps of integrated frames before it
        self._blocks = {key: block for key, block in self._blocks.items() if modality(key[0]).role != role}

    def _accept(self, role: str, stamp: int, data: Any) -> bool:
        """Hand a payload to every stream of its role; False (dropped) unless all of them take it."""
        streams = self._role_streams[role]
        gaps = sum(getattr(s, "gaps", 0) for s in streams)
        try:
            accepted = all([stream.accept(stamp, data) for stream in streams])
        except (ValueError, TypeError):
            accepted = False
        self.counters.audio_gaps += sum(getattr(s, "gaps", 0) for s in streams) - gaps
        return accepted

    # ------------------------------------------------------------ ticks

    def _now(self) -> int:
        """Stream time: the newest stamp among the streams in use (audio: the end of its samples).

        With three or more streams it is the second newest, so one stream whose
        clock leaps ahead (a bad stamp) does not force every tick out stale.
        """
        times = []
        for role, streams in self._role_streams.items():
            reach = streams[0].reaches_ns()
            if self._provisional is not None and self._provisional[0] == role:
                reach = max(reach or 0, self._provisional[1])
            if reach is not None:
                times.append(reach)
        if not times:
            return 0
        times.sort()
        return times[-2] if len(times) >= 3 else times[-1]

    def _start(self, force: bool = False) -> bool:
        missing = [r for r in self.grid_roles if r not in self._first]
        if missing:
            firsts = [self._first[r] for r in self.grid_roles if r in self._first]
            if not firsts or not (force or self._now() - max(firsts) >= self.start_wait_ns):
                return False
            self.counters.started_without = missing
        starts = [self._first[r] for r in self.grid_roles if r in self._first]
        if not starts:  # only streams that do not bound the grid have spoken: wait for one that does
            return False
        self._next = max(starts)
        return True

    def _ready(self, role: str, t: int) -> bool:
        if self._provisional is not None and self._provisional[0] == role and t < self._provisional[1]:
            return True  # a message of this role stamped after t has arrived (its payload is decoded after)
        return all(stream.ready(t) for stream in self._role_streams[role])

    def _advance(self, clock: tuple[int, int, int], final: bool = False, before: int | None = None) -> list[TickScore]:
        """Emit the ticks that are complete (and before `before`); `clock` = (arrival, push entered, message accepted)
        in perf_counter ns."""
        if self._next is None and not self._start(force=final):
            return []
        out: list[TickScore] = []
        complete: list[tuple[int, tuple[str, ...]]] = []  # (tick, lagging roles) not scored yet
        now = self._now()
        if not final and now + self.jump_ns < self._next:  # the clock went back: re-anchor on the grid's phase
            steps = -(-(self._next - now) // TICK_NS)
            self._next -= steps * TICK_NS
            self.counters.reanchors += 1
        limit = self._end if final else now - self.max_wait_ns
        while True:
            t = self._next
            if (final and t > self._end) or (before is not None and t >= before):
                break
            lagging = [r for r in self.used_roles if not self._ready(r, t)]
            forced = bool(lagging)
            if forced and not final and now - t < self.max_wait_ns:
                break
            if limit - t > self.jump_ns:  # a forward jump: re-anchor just before the new time
                steps = (limit - t) // TICK_NS
                self._next = t + steps * TICK_NS
                self.counters.skipped_ticks += int(steps)
                continue
            # at flush nothing more will come: what arrived is the latest there is, as offline
            complete.append((t, () if final else tuple(lagging)))
            if not self.batch_ticks or len(complete) == MAX_BATCH:
                out += self._emit(complete, clock)
                complete = []
            self._next = t + TICK_NS
        if complete:
            out += self._emit(complete, clock)
        self._prune()
        if self.compute_ahead and not final:  # after this push's ticks are out: work the next ticks would otherwise wait for
            for stream in self._streams.values():
                stream.prepare(self._next)
        if self._block_modalities and not final and before is None:
            self._integrate_ahead()
        if self.speculate_after_ns is not None and not final and before is None:
            self._score_ahead(now)
        return out

    def _integrate_ahead(self) -> None:
        """Integrate now the frame each camera would give each pending tick, unless a newer one is due before it.

        Why every pending tick, not only the next: a stream that arrives in chunks (the microphone) holds the grid
        back while the cameras' frames for the ticks after it arrive; its chunk then completes several ticks at
        once, and a frame integrated only for the next tick left the later ones to integrate theirs inside their
        score (35 of 110 ticks of a demo replay, 3 ms each)."""
        newest = max((self._streams[name].reaches_ns() or self._next for name in self._block_modalities), default=self._next)
        t = self._next
        for _ in range(MAX_BATCH):
            if t > newest + TICK_NS:
                break
            for name, stamp in self._frame_stamps(t).items():
                if stamp is None or (name, stamp) in self._blocks:
                    continue
                stream = self._streams[name]
                if stream.period_ns is not None and stamp + stream.period_ns <= t:
                    continue  # the next frame is due by the tick and would replace this one
                self._blocks[(name, stamp)] = self.detector.integrated_block(name, stream.row(t)[0])
                self.counters.blocks_ahead += 1
            t += TICK_NS

    def _frame_stamps(self, t: int) -> dict[str, int | None]:
        """The stamp of the frame each camera gives tick t (None: none yet, the empty row)."""
        out = {}
        for name in self._block_modalities:
            sample = self._streams[name].at(t)
            out[name] = None if sample is None else sample[0]
        return out

    def _score_ahead(self, now: int) -> None:
        """Score the oldest pending tick that waits on an overdue stream and has no score ahead yet (one a push)."""
        t = self._next
        while now - t >= self.speculate_after_ns:
            if t not in self._ahead:
                rows = {name: stream.peek(t)[0] for name, stream in self._streams.items()}
                frames = {name: [stamp] for name, stamp in self._frame_stamps(t).items()}
                history = None
                if self._context is not None:  # the history after the tick before: emitted, or scored ahead
                    history = (self._context if t == self._next else self._ahead[t - TICK_NS][3]).fork()
                scores, members = self._score(rows, {name: [v] for name, v in rows.items()}, frames, history)
                self._ahead[t] = (rows, float(scores[0]), {name: float(v[0]) for name, v in members.items()}, history)
                self.counters.speculated_ticks += 1
                return
            t += TICK_NS

    def _prune(self) -> None:
        lower = self._next if self._next is not None else max(self._first.values(), default=0)
        for stream in self._streams.values():
            stream.prune(lower)
        for t in [t for t in self._ahead if t < lower]:
            del self._ahead[t]
        if self._blocks:
            oldest = {name: stamp for name, stamp in self._frame_stamps(lower).items() if stamp is not None}
            for key in [k for k in self._blocks if k[1] < oldest.get(k[0], k[1])]:
                del self._blocks[key]

    def _alarm(self, score: float) -> bool:
        return self._alarms.push(score) if self._alarms is not None else bool(score > self.threshold)

    def _score(self, features: dict[str, np.ndarray], rows: dict[str, list[np.ndarray]],
               frames: dict[str, list[int | None]], history_stream: Any = None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Scores (n,) of the model inputs `features` (n rows each; `rows`: the same, one array a tick; `frames`:
        each camera's frame stamp a tick) and, for a fused model, each member's calibrated surprise.
        `history_stream`: the history the ticks go into (the trial's own by default; a fork when scored ahead)."""
        history_stream = history_stream if history_stream is not None else self._context
        # the cameras' blocks of frames that arrived before their tick (integrated ahead), the others now
        integrated = self._integrated(rows, frames) if self._block_modalities else {}
        given = {"integrated": integrated} if integrated else {}

        def push_history() -> dict[str, np.ndarray]:  # each tick's rows into the trial's history, in time order
            pushed = [history_stream.push({name: v[i] for name, v in rows.items()},
                                         integrated={name: block_rows(b, i, i + 1) for name, b in integrated.items()})
                      for i in range(len(next(iter(rows.values()))))]
            return {key: np.concatenate([p[key] for p in pushed]) for key in pushed[0]}

        if not self.detector.has_members:
            history = push_history() if history_stream is not None else {}
            return np.asarray(self.detector.score_samples(features, **given, **history), np.float64), {}
        # a fused model: its members' surprises (the history pushed once its widest member is under way), then the rule
        surprises = self.detector.member_surprises(features, **given, executor=self._executor,
                                                   history=push_history if history_stream is not None else None)
        members = {name: np.asarray(v, np.float64) for name, v in surprises.items()}
        return np.asarray(self.detector.fuse(surprises), np.float64), members

    def _integrated(self, rows: dict[str, list[np.ndarray]], frames: dict[str, list[int | None]]) -> dict[str, np.ndarray]:
        """Each camera's integrated blocks of these ticks: those of frames integrated before, the others now."""
        out = {}
        for name in self._block_modalities:
            blocks = [self._blocks.get((name, stamp)) if stamp is not None else None for stamp in frames[name]]
            missing = [i for i, block in enumerate(blocks) if block is None]
            self.counters.blocks_used += len(blocks) - len(missing)
            self.counters.blocks_at_tick += len(missing)
            if missing:
                computed = self.detector.integrated_block(name, np.concatenate([rows[name][i] for i in missing]))
                for j, i in enumerate(missing):
                    blocks[i] = block_rows(computed, j, j + 1)
                    if frames[name][i] is not None:
                        self._blocks[(name, frames[name][i])] = blocks[i]
            out[name] = blocks[0] if len(blocks) == 1 else stack_blocks(blocks)
        return out

    def _emit(self, ticks: Sequence[tuple[int, tuple[str, ...]]], clock: tuple[int, int, int]) -> list[TickScore]:
        """Score ticks (in order) in one call of the model; `ticks` = (t, lagging roles)."""
        arrival, entered, accepted = clock
        started = time.perf_counter_ns()
        stales: list[dict[str, bool]] = []
        rows: dict[str, list[np.ndarray]] = {name: [] for name in self._streams}
        frames: dict[str, list[int | None]] = {name: [] for name in self._block_modalities}
        for t, lagging in ticks:
            stale: dict[str, bool] = {}
            for name, stream in self._streams.items():
                value, is_stale = stream.row(t)
                stale[name] = bool(is_stale or modality(name).role in lagging)
                rows[name].append(value)
            for name, stamp in self._frame_stamps(t).items():
                frames[name].append(stamp)
            stales.append(stale)
        rows_done = time.perf_counter_ns()
        scores = np.zeros(len(ticks))
        members: dict[str, np.ndarray] = {}
        fresh = []  # ticks without a score ahead on exactly these rows
        for i, (t, _) in enumerate(ticks):
            ahead = self._ahead.pop(t, None)
            # with history, a tick scored ahead holds only while every tick before it did (its history is theirs)
            chained = self._context is None or not fresh
            if chained and ahead is not None and all(np.array_equal(ahead[0][name], v[i]) for name, v in rows.items()):
                scores[i] = ahead[1]
                for name, value in ahead[2].items():
                    members.setdefault(name, np.zeros(len(ticks)))[i] = value
                if ahead[3] is not None:
                    self._context = ahead[3]  # the trial's history is now the fork that tick went into
                self.counters.speculations_used += 1
            else:
                fresh.append(i)
        if fresh and self._context is not None:
            self._ahead.clear()  # later ticks scored ahead went on from a history these ticks do not have
        if fresh:
            taken = {name: [v[i] for i in fresh] for name, v in rows.items()}
            features = {name: v[0] if len(v) == 1 else np.concatenate(v) for name, v in taken.items()}
            fresh_scores, fresh_members = self._score(features, taken, {name: [v[i] for i in fresh] for name, v in frames.items()})
            scores[fresh] = fresh_scores
            for name, values in fresh_members.items():
                members.setdefault(name, np.zeros(len(ticks)))[fresh] = values
        scored = time.perf_counter_ns()
        alarms = [self._alarm(float(score)) for score in scores]
        done = time.perf_counter_ns()
        stages = dict(zip(STAGES, (entered - arrival, accepted - entered, started - accepted, rows_done - started,
                                   scored - rows_done, done - scored)))
        out = []
        for i, ((t, lagging), stale) in enumerate(zip(ticks, stales)):
            if lagging:
                self.counters.forced_ticks += 1
            if any(stale.values()):
                self.counters.stale_ticks += 1
            out.append(TickScore(
                stamp_ns=int(t), score=float(scores[i]), alarm=alarms[i], stale=stale, latency_ns=int(done - arrival),
                forced=bool(lagging), features={name: v[i] for name, v in rows.items()} if self.keep_features else None,
                members={name: float(v[i]) for name, v in members.items()}, stages=dict(stages),
            ))
        return out


@cache
def member_executor() -> ThreadPoolExecutor:
    """The one worker thread every online detector shares for a fused model's widest member.

    Why: at batch 1 that member's autoencoder and NAP read most of a tick's weights (the demo hybrid's early
    member ~5 ms of ~8); torch leaves the GIL while it multiplies, so the other members score meanwhile."""
    return ThreadPoolExecutor(max_workers=1, thread_name_prefix="slipviz-member")


# a forked child (a process pool's worker) has no copy of the thread: it makes its own executor
os.register_at_fork(after_in_child=member_executor.cache_clear)


def block_rows(block: Any, start: int, stop: int) -> Any:
    """Rows start:stop of a detector's camera block: an array (n, ...), or {part: array} (a fused model's)."""
    if isinstance(block, Mapping):
        return {key: value[start:stop] for key, value in block.items()}
    return block[start:stop]


def stack_blocks(blocks: Sequence[Any]) -> Any:
    """Camera blocks of consecutive ticks, one after the other (`block_rows`' inverse)."""
    if isinstance(blocks[0], Mapping):
        return {key: np.concatenate([b[key] for b in blocks]) for key in blocks[0]}
    return np.concatenate(blocks)


def latency_percentiles(latencies_ns: Sequence[int]) -> dict[str, float]:
    """median, p99 and max in milliseconds (NaN when empty)."""
    values = np.asarray(latencies_ns, np.float64) / 1e6
    if len(values) == 0:
        nan = math.nan
        return {"count": 0, "median_ms": nan, "p99_ms": nan, "max_ms": nan}
    return {
        "count": int(len(values)),
        "median_ms": float(np.median(values)),
        "p99_ms": float(np.percentile(values, 99)),
        "max_ms": float(values.max()),
    }
