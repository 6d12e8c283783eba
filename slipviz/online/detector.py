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
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from slipviz.features import mfcc as mfcc_mod
from slipviz.features.extract import MODALITY_ROLES, resize_depth, resize_rgb, scale_depth
from slipviz.features.sync import DEFAULT_TOLERANCE_NS, TICK_NS

DEFAULT_MAX_WAIT_NS = 300_000_000
DEFAULT_JUMP_NS = 2_000_000_000
DEFAULT_START_WAIT_NS = 1_000_000_000
#: an audio chunk starting this much later than the previous one ended is a gap
AUDIO_GAP_S = 0.05
#: a gap longer than this is a broken stamp: the chunk is refused instead of zero-filling up to it
MAX_AUDIO_GAP_S = 60.0
FEATURE_ROLES: tuple[str, ...] = tuple(dict.fromkeys(MODALITY_ROLES.values()))


@dataclass(frozen=True)
class AudioChunk:
    """One microphone message, decoded: float32 samples (n, channels) or (n,) in [-1, 1]."""

    samples: np.ndarray
    rate: int


@dataclass(frozen=True)
class TickScore:
    stamp_ns: int
    score: float
    alarm: bool
    stale: dict[str, bool]  # modality -> stale at this tick
    latency_ns: int  # arrival of the message that completed the tick -> score ready
    forced: bool = False  # emitted because a stream lagged past max_wait (or at flush), not because all had passed it
    features: dict[str, np.ndarray] | None = None  # the 1-row model inputs, when keep_features is set


@dataclass
class OnlineCounters:
    messages: int = 0  # accepted
    backwards: int = 0  # dropped: stamp not after the stream's previous one
    resyncs: int = 0  # streams that adopted a clock that went back
    invalid: int = 0  # dropped: NaN, wrong shape, rate change
    unused: int = 0  # roles the model does not use and the grid does not wait for
    late: int = 0  # samples stamped before a tick already emitted
    forced_ticks: int = 0
    stale_ticks: int = 0  # ticks with at least one stale modality
    skipped_ticks: int = 0  # not emitted: inside a forward clock jump beyond jump_ns
    reanchors: int = 0  # grid moved back after a clock reset
    audio_gaps: int = 0
    started_without: list[str] = field(default_factory=list)  # roles the grid started without

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class _Samples:
    """Samples of one stream that a pending tick may still need: latest <= t lookups."""

    def __init__(self) -> None:
        self.items: deque[tuple[int, Any]] = deque()

    def add(self, stamp_ns: int, value: Any) -> None:
        self.items.append((stamp_ns, value))

    def at(self, t_ns: int) -> tuple[int, Any] | None:
        found = None
        for item in self.items:
            if item[0] > t_ns:
                break
            found = item
        return found

    def prune(self, lower_ns: int) -> None:
        """Forget samples no tick >= lower can take: keep the latest <= lower and all after it."""
        items = self.items
        while len(items) >= 2 and items[1][0] <= lower_ns:
            items.popleft()

    def clear(self) -> None:
        self.items.clear()


class _AudioBuffer:
    """Rolling mono buffer; positions count samples from the first chunk's stamp (offline: clip.start_ns)."""

    def __init__(self, rate: int, start_ns: int):
        self.rate = rate
        self.start_ns = start_ns
        self.total = 0  # samples received (gaps zero-filled), i.e. the next absolute position
        self.base = 0  # absolute position of buf[0]
        self.buf = np.zeros(0, np.float32)
        self.bad: list[tuple[int, int]] = []  # absolute [begin, end) zero-filled: gaps, NaN
        self.length = mfcc_mod.window_length(rate)

    def end_position(self, t_ns: int) -> int:
        # the same float expression as mfcc.tick_windows, so the windows are the offline ones
        return int(np.floor((np.int64(t_ns) - np.int64(self.start_ns)) * self.rate / 1e9))

    def stamp_position(self, stamp_ns: int) -> int:
        return int(round((stamp_ns - self.start_ns) * self.rate / 1e9))

    def add(self, stamp_ns: int, mono: np.ndarray) -> bool:
        """Append a chunk; returns True when a gap before it was zero-filled."""
        gap = False
        expected = self.stamp_position(stamp_ns)
        if expected - self.total > MAX_AUDIO_GAP_S * self.rate:  # a broken stamp, not a pause: never zero-fill hours
            raise ValueError(f"audio chunk stamped {(expected - self.total) / self.rate:.0f} s after the last samples")
        if expected - self.total > AUDIO_GAP_S * self.rate:
            self._append(np.zeros(expected - self.total, np.float32), bad=True)
            gap = True
        finite = np.isfinite(mono)
        if not finite.all():
            mono = np.where(finite, mono, 0.0).astype(np.float32)
            self._append(mono, bad=True)
        else:
            self._append(mono, bad=False)
        return gap

    def _append(self, mono: np.ndarray, bad: bool) -> None:
        if bad and len(mono):
            self.bad.append((self.total, self.total + len(mono)))
        self.buf = np.concatenate([self.buf, mono.astype(np.float32, copy=False)])
        self.total += len(mono)

    def ready(self, t_ns: int) -> bool:
        return self.total >= self.end_position(t_ns)

    def window(self, t_ns: int) -> tuple[np.ndarray, bool]:
        end = self.end_position(t_ns)
        begin = end - self.length
        out = np.zeros(self.length, np.float32)
        lo, hi = max(begin, self.base), min(end, self.total)
        if hi > lo:
            out[lo - begin : hi - begin] = self.buf[lo - self.base : hi - self.base]
        stale = begin < 0 or end > self.total or begin < self.base
        stale = stale or any(b < end and e > begin for b, e in self.bad)
        return out, stale

    def prune(self, lower_ns: int) -> None:
        keep_from = max(0, self.end_position(lower_ns) - self.length)
        if keep_from > self.base:
            cut = min(keep_from - self.base, len(self.buf))
            self.buf = self.buf[cut:]
            self.base += cut
        self.bad = [(b, e) for b, e in self.bad if e > self.base]


class OnlineDetector:
    """Feeds a fitted SlipDetector from a live message stream (see the module doc for every rule).

    `start_roles` are further roles that gate the grid's start and end as
    offline, where the grid spans every feature stream a recording has (pass
    the roles of the bag to reproduce the offline ticks exactly). Unused
    roles may be pushed with data=None: only their stamps are looked at.
    `arrival_ns` is on the time.perf_counter_ns clock (default: now).
    """

    def __init__(
        self,
        detector,
        tolerance_ns: int = DEFAULT_TOLERANCE_NS,
        max_wait_ns: int = DEFAULT_MAX_WAIT_NS,
        *,
        start_roles: Iterable[str] = (),
        jump_ns: int = DEFAULT_JUMP_NS,
        start_wait_ns: int = DEFAULT_START_WAIT_NS,
        resync_after: int = 10,
        keep_features: bool = False,
    ):
        integration = getattr(detector, "integration_", None)
        self.detector = detector
        self.modalities: tuple[str, ...] = tuple(integration.modalities if integration is not None else detector.modalities)
        self.ft_mode = getattr(detector, "ft_mode", "weight")
        self.threshold = float(detector.threshold_)
        self.tolerance_ns = int(tolerance_ns)
        self.max_wait_ns = int(max_wait_ns)
        self.jump_ns = int(jump_ns)
        self.start_wait_ns = int(start_wait_ns)
        self.resync_after = int(resync_after)
        self.keep_features = keep_features
        self.used_roles: tuple[str, ...] = tuple(dict.fromkeys(MODALITY_ROLES[m] for m in self.modalities))
        extra = [r for r in start_roles if r in FEATURE_ROLES and r not in self.used_roles]
        self.grid_roles: tuple[str, ...] = self.used_roles + tuple(dict.fromkeys(extra))
        self.counters = OnlineCounters()
        self._first: dict[str, int] = {}
        self._last: dict[str, int] = {}  # last accepted stamp per role
        self._back_run: dict[str, int] = {}
        self._samples: dict[str, _Samples] = {r: _Samples() for r in self.used_roles if r != "audio"}
        self._audio: _AudioBuffer | None = None
        self._force0: np.ndarray | None = None  # the first wrench reading: the weight's reference
        self._next: int | None = None  # next tick to emit
        self._origin: int | None = None  # the grid's first tick
        self._end = 0  # newest stamp of any grid role (the grid's end at flush)

    def warm_up(self, audio_rate: int | None = None) -> None:
        """Run the model and the MFCC once (librosa compiles on its first call: ~2 s) before data flows."""
        features = {}
        for modality in self.modalities:
            if modality in ("hand_rgb", "head_rgb"):
                features[modality] = np.zeros((1, 3, 32, 32), np.uint8)
            elif modality == "head_depth":
                features[modality] = np.zeros((1, 1, 32, 32), np.float32)
            elif modality == "ft":
                features[modality] = np.zeros((1, 6 if self.ft_mode == "wrench" else 1), np.float32)
            else:
                width = tuple(getattr(self.detector, "feature_shapes_", {}).get("mic", (mfcc_mod.N_MFCC,)))
                features[modality] = np.zeros((1, *width), np.float32)
        self.detector.score_samples(features)
        if audio_rate:
            mfcc_mod.mfcc_windows(np.zeros((1, mfcc_mod.window_length(audio_rate)), np.float32), audio_rate)

    # ------------------------------------------------------------ input

    @property
    def started(self) -> bool:
        return self._next is not None

    @property
    def grid_start_ns(self) -> int | None:
        return self._origin

    def push(self, role: str, stamp_ns: int, data: Any = None, arrival_ns: int | None = None) -> list[TickScore]:
        """Take one decoded message; return the ticks it completed (often none)."""
        arrival = time.perf_counter_ns() if arrival_ns is None else int(arrival_ns)
        stamp = int(stamp_ns)
        if role not in self.grid_roles:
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
        if role in self.used_roles and data is not None and not self._accept(role, stamp, data):
            self.counters.invalid += 1
            return []
        if role in self.used_roles and data is None:
            self.counters.invalid += 1
            return []
        self._back_run[role] = 0
        self._last[role] = stamp
        self._first.setdefault(role, stamp)
        self._end = max(self._end, stamp)
        self.counters.messages += 1
        if self._next is not None and role in self.used_roles and stamp < self._next - self.tolerance_ns:
            self.counters.late += 1
        return self._advance(arrival)

    def flush(self, arrival_ns: int | None = None) -> list[TickScore]:
        """Emit every remaining tick up to the newest stamp seen (end of a recording)."""
        arrival = time.perf_counter_ns() if arrival_ns is None else int(arrival_ns)
        if self._next is None:
            if not any(r in self._first for r in self.used_roles):
                return []
            self._start(force=True)
        return self._advance(arrival, final=True)

    def _resync(self, role: str) -> None:
        self.counters.resyncs += 1
        self._last.pop(role, None)
        self._end = max(self._last.values(), default=0)  # the outlier stamp no longer marks the end
        if role in self._samples:
            self._samples[role].clear()
        if role == "audio":
            self._audio = None

    def _accept(self, role: str, stamp: int, data: Any) -> bool:
        """Validate and keep a message's payload; False drops it."""
        try:
            if role == "wrench":
                values = np.asarray(data, np.float64).reshape(-1)
                if values.shape != (6,) or not np.isfinite(values).all():
                    return False
                if self._force0 is None:
                    self._force0 = values[:3].copy()
                self._samples[role].add(stamp, values)
            elif role == "head_depth":
                depth = np.asarray(data)
                if depth.ndim != 2 or depth.size == 0:
                    return False
                self._samples[role].add(stamp, resize_depth(depth))
            elif role in ("hand_rgb", "head_rgb"):
                image = np.asarray(data)
                if image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
                    return False
                if image.dtype != np.uint8:
                    image = np.clip(np.nan_to_num(image, nan=0.0), 0, 255).astype(np.uint8)
                self._samples[role].add(stamp, resize_rgb(image))
            elif role == "audio":
                return self._accept_audio(stamp, data)
        except (ValueError, TypeError):
            return False
        return True

    def _accept_audio(self, stamp: int, data: Any) -> bool:
        if isinstance(data, AudioChunk):
            samples, rate = data.samples, data.rate
        else:
            samples, rate = data
        samples = np.asarray(samples, np.float32)
        if samples.ndim not in (1, 2) or len(samples) == 0 or int(rate) <= 0:
            return False
        mono = samples.mean(axis=1) if samples.ndim == 2 else samples
        if self._audio is None:
            self._audio = _AudioBuffer(int(rate), stamp)
        elif int(rate) != self._audio.rate:
            return False
        if self._audio.add(stamp, mono):
            self.counters.audio_gaps += 1
        return True

    # ------------------------------------------------------------ ticks

    def _now(self) -> int:
        """Stream time: the newest stamp among the streams in use (audio: the end of its samples).

        With three or more streams it is the second newest, so one stream whose
        clock leaps ahead (a bad stamp) does not force every tick out stale.
        """
        times = [self._last[r] for r in self.used_roles if r in self._last and r != "audio"]
        if self._audio is not None:
            times.append(self._audio.start_ns + int(self._audio.total * 1e9 / self._audio.rate))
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
        self._origin = max(self._first[r] for r in self.grid_roles if r in self._first)
        self._next = self._origin
        return True

    def _ready(self, role: str, t: int) -> bool:
        if role == "audio":
            return self._audio is not None and self._audio.ready(t)
        last = self._last.get(role)
        return last is not None and last >= t

    def _advance(self, arrival: int, final: bool = False) -> list[TickScore]:
        if self._next is None and not self._start():
            return []
        out: list[TickScore] = []
        now = self._now()
        if not final and now + self.jump_ns < self._next:  # the clock went back: re-anchor on the grid's phase
            steps = -(-(self._next - now) // TICK_NS)
            self._next -= steps * TICK_NS
            self.counters.reanchors += 1
        limit = self._end if final else now - self.max_wait_ns
        while True:
            t = self._next
            if final and t > self._end:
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
            out.append(self._emit(t, () if final else lagging, arrival))
            self._next = t + TICK_NS
        self._prune()
        return out

    def _prune(self) -> None:
        lower = self._next if self._next is not None else max(self._first.values(), default=0)
        for samples in self._samples.values():
            samples.prune(lower)
        if self._audio is not None:
            self._audio.prune(lower)

    def _emit(self, t: int, lagging: Sequence[str], arrival: int) -> TickScore:
        stale: dict[str, bool] = {}
        features: dict[str, np.ndarray] = {}
        for modality in self.modalities:
            role = MODALITY_ROLES[modality]
            if role == "audio":
                value, is_stale = self._mic(t)
            else:
                value, is_stale = self._value(modality, role, t)
            stale[modality] = bool(is_stale or role in lagging)
            features[modality] = value
        score = float(self.detector.score_samples(features)[0])
        if lagging:
            self.counters.forced_ticks += 1
        if any(stale.values()):
            self.counters.stale_ticks += 1
        latency = time.perf_counter_ns() - arrival
        return TickScore(
            stamp_ns=int(t), score=score, alarm=bool(score > self.threshold), stale=stale, latency_ns=int(latency),
            forced=bool(lagging), features=features if self.keep_features else None,
        )

    def _value(self, modality: str, role: str, t: int) -> tuple[np.ndarray, bool]:
        sample = self._samples[role].at(t)
        stale = sample is None or t - sample[0] >= self.tolerance_ns
        if modality in ("hand_rgb", "head_rgb"):
            image = sample[1] if sample is not None else np.zeros((3, 32, 32), np.uint8)
            return image[None], stale
        if modality == "head_depth":
            depth = sample[1] if sample is not None else np.zeros((1, 32, 32), np.float32)
            return scale_depth(depth[None]), stale
        if sample is None:  # ft before the first reading
            width = 6 if self.ft_mode == "wrench" else 1
            return np.zeros((1, width), np.float32), True
        values = sample[1]
        if self.ft_mode == "wrench":
            return values.astype(np.float32)[None], stale
        weight = np.linalg.norm(values[:3] - self._force0) * 1000.0 / 9.81
        return np.array([[weight]], np.float32), stale

    def _mic(self, t: int) -> tuple[np.ndarray, bool]:
        if self._audio is None:
            return np.zeros((1, mfcc_mod.N_MFCC), np.float32), True
        window, stale = self._audio.window(t)
        return mfcc_mod.mfcc_windows(window[None], self._audio.rate), stale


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
