"""The paper's four sensors, and the head RGB camera it recorded but did not use.

Integration sizes follow the authors' network (REFERENCE.md section 2): hand
RGB 16 x 8 x 8 = 1024, depth 8 x 8 x 8 = 512, the weight scalar tiled to 8 x 8
= 64 (the 6-axis wrench: 384), 13 MFCCs through a 1-D conv to 2 x 8 x 8 = 128.
"""

from __future__ import annotations

from typing import Any, Mapping

import cv2
import numpy as np

from slipviz.features import mfcc as mfcc_mod
from slipviz.features.modalities.spec import Branch, Modality, OnlineContext, OnlineStream, SampleStream, sample_on_grid
from slipviz.features.sync import TICK_NS, latest_at
from slipviz.errors import RecordingError
from slipviz.recordings.types import Recording, ScalarSeries, weight_grams

IMAGE_SIZE = 32
#: depth beyond this is clipped: the Xtion sees about 0.8-3.5 m
DEPTH_RANGE_M = 4.0


def resize_rgb(image: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """RGB uint8 (h, w, 3) -> channel-first uint8 (3, size, size)."""
    small = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small.transpose(2, 0, 1))


def resize_depth(depth_m: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Depth metres (h, w), NaN = no return -> (1, size, size) float32 metres, 0 where unknown."""
    clean = np.nan_to_num(depth_m.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return cv2.resize(clean, (size, size), interpolation=cv2.INTER_AREA)[None]


def scale_depth(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(depth_m / DEPTH_RANGE_M, 0.0, 1.0).astype(np.float32)


# ---------------------------------------------------------------- cameras


class Camera(Modality):
    """A colour or depth camera: frames resized to 32 x 32 on arrival, fixed scaling to [0, 1]."""

    scaling = "fixed"
    depth = False
    window = "branch"

    def row_shape(self, ft_mode: str = "weight") -> tuple[int, ...]:
        return (1 if self.depth else 3, IMAGE_SIZE, IMAGE_SIZE)

    def branch(self, ft_mode: str = "weight", row_shape=None) -> Branch:
        return Branch(self.name, "conv2d", 1 if self.depth else 3, 8 if self.depth else 16)

    def encode(self, image: Any) -> np.ndarray | None:
        """One frame -> its cached 32 x 32 sample (the offline and the online step)."""
        image = np.asarray(image)
        if self.depth:
            if image.ndim != 2 or image.size == 0:
                return None
            return resize_depth(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.size == 0:
            return None
        if image.dtype != np.uint8:
            image = np.clip(np.nan_to_num(image, nan=0.0), 0, 255).astype(np.uint8)
        return resize_rgb(image)

    def extract(self, recording: Recording, ticks_ns: np.ndarray, tolerance_ns: int):
        stamps = recording.stamps(self.role)
        index, stale = latest_at(stamps, ticks_ns, tolerance_ns)
        wanted = sorted({int(i) for i in index if i >= 0})
        positions = {stamp: i for i, stamp in enumerate(stamps.tolist())}
        decoded: dict[int, np.ndarray] = {}
        for frame in recording.images(self.role, wanted):
            i = positions.get(int(frame.stamp_ns))
            if i is not None:
                decoded[i] = resize_depth(frame.image) if self.depth else resize_rgb(frame.image)
        out = np.zeros((len(ticks_ns), *self.row_shape()), np.float32 if self.depth else np.uint8)
        last = None
        for k, i in enumerate(index):
            frame = decoded.get(int(i)) if i >= 0 else None
            if frame is None:  # undecodable frame: reuse the last good one, flag it
                stale[k] = True
                frame = last
            if frame is not None:
                out[k] = frame
                last = frame
        return {self.name: out}, stale

    def inputs(self, arrays: Mapping[str, np.ndarray], rows: Any, ft_mode: str = "weight") -> np.ndarray:
        if self.depth:
            return scale_depth(arrays[self.name][rows])
        return arrays[self.name][rows].astype(np.float32) / 255.0

    def online_stream(self, context: OnlineContext, tolerance_ns: int) -> OnlineStream:
        return SampleStream(self, context, tolerance_ns, self.encode, lambda sample: self.inputs({self.name: sample[None]}, slice(None)))


class HandCamera(Camera):
    name = "hand_rgb"
    role = "hand_rgb"
    display = "hand camera"
    unit = "RGB"
    entity = "/robot/hand/camera"
    sensor_set = "RGB"
    paper = True


class HeadDepth(Camera):
    name = "head_depth"
    role = "head_depth"
    display = "head depth"
    unit = "m"
    entity = "/robot/head/depth"
    sensor_set = "depth"
    paper = True
    depth = True


class HeadCamera(Camera):
    name = "head_rgb"
    role = "head_rgb"
    display = "head camera"
    unit = "RGB"
    entity = "/robot/head/rgb"


# ---------------------------------------------------------------- force-torque


class ForceTorque(Modality):
    """The wrist F/T sensor: the authors' weight scalar (grams) or the full 6-axis wrench; min-max scaled."""

    name = "ft"
    role = "wrench"
    display = "wrist force-torque"
    unit = "g"
    entity = "/robot/wrist/ft"
    sensor_set = "force-torque"
    paper = True
    ft_modes = ("weight", "wrench")

    def row_shape(self, ft_mode: str = "weight") -> tuple[int, ...]:
        return (1,) if ft_mode == "weight" else (6,)

    def branch(self, ft_mode: str = "weight", row_shape=None) -> Branch:
        width = self.row_shape(ft_mode)[0]
        return Branch(self.name, "tile", width, width)

    def weight(self, recording: Recording) -> ScalarSeries | None:
        """The weight scalar, from the wrench or (authors' folders) read directly; None when absent."""
        if not recording.has(self.role) and not hasattr(recording, "weight"):
            return None
        try:
            series = recording.weight()
        except (KeyError, RecordingError):
            return None
        return series if len(series.stamps_ns) else None

    def present(self, recording: Recording) -> bool:
        return self.weight(recording) is not None

    def grid_stamps(self, recording: Recording) -> list[np.ndarray]:
        # authors' folders have a weight log and no wrench
        stamps = [recording.stamps(self.role)] if recording.has(self.role) else []
        weight = self.weight(recording)
        return stamps + ([weight.stamps_ns] if weight is not None else [])

    def extract(self, recording: Recording, ticks_ns: np.ndarray, tolerance_ns: int):
        weight = self.weight(recording)
        if weight is None:
            return None
        values, stale = sample_on_grid(weight.values, weight.stamps_ns, ticks_ns, tolerance_ns)
        arrays = {"weight": values[:, None].astype(np.float32)}
        if recording.has(self.role):
            wrench = recording.wrench()
            values, _ = sample_on_grid(wrench.values, wrench.stamps_ns, ticks_ns, tolerance_ns)
            arrays["wrench"] = values.astype(np.float32)
        return arrays, stale

    def available(self, arrays: Mapping[str, np.ndarray], ft_mode: str = "weight") -> bool:
        return "weight" in arrays and (ft_mode != "wrench" or "wrench" in arrays)

    def inputs(self, arrays: Mapping[str, np.ndarray], rows: Any, ft_mode: str = "weight") -> np.ndarray:
        return arrays["wrench" if ft_mode == "wrench" else "weight"][rows].astype(np.float32)

    def online_stream(self, context: OnlineContext, tolerance_ns: int) -> OnlineStream:
        force0: list[np.ndarray] = []  # the first reading: the weight's reference (kept across clock resyncs)

        def encode(data: Any) -> np.ndarray | None:
            values = np.asarray(data, np.float64).reshape(-1)
            if values.shape != (6,) or not np.isfinite(values).all():
                return None
            if not force0:
                force0.append(values[:3].copy())
            return values

        def to_row(values: np.ndarray) -> np.ndarray:
            if context.ft_mode == "wrench":
                return values.astype(np.float32)[None]
            return np.array([[weight_grams(values[:3], force0[0])]], np.float32)

        return SampleStream(self, context, tolerance_ns, encode, to_row)


# ---------------------------------------------------------------- microphone


class Microphone(Modality):
    """13 MFCCs of the audio window [t - 0.1 s, t) (features/mfcc.py); min-max scaled."""

    name = "mic"
    role = "audio"
    display = "microphone"
    unit = "MFCC"
    entity = "/robot/mic"
    sensor_set = "microphone"
    paper = True
    flexible_width = range(9, 27)  # MFCC widths whose 1-D branch ends in exactly one step (16 values)
    grid_lead_ns = int(round(mfcc_mod.WINDOW_S * 1e9))  # a tick's window [t - 0.1 s, t) lies inside the audio

    def row_shape(self, ft_mode: str = "weight") -> tuple[int, ...]:
        return (mfcc_mod.N_MFCC,)

    def branch(self, ft_mode: str = "weight", row_shape=None) -> Branch:
        width = (row_shape or self.row_shape())[0]
        return Branch(self.name, "conv1d", width, 2)

    def extract(self, recording: Recording, ticks_ns: np.ndarray, tolerance_ns: int):
        clip = recording.audio()
        windows, stale = mfcc_mod.tick_windows(clip.mono(), clip.rate, clip.start_ns, ticks_ns)
        return {self.name: mfcc_mod.mfcc_windows(windows, clip.rate)}, stale

    def online_stream(self, context: OnlineContext, tolerance_ns: int) -> OnlineStream:
        return AudioStream(self, context)


#: how many ticks ahead AudioStream.prepare computes MFCCs (audio chunks span a tick or two)
MAX_AHEAD = 4
#: an audio chunk starting this much later than the previous one ended is a gap
AUDIO_GAP_S = 0.05
#: a gap longer than this is a broken stamp: the chunk is refused instead of zero-filling up to it
MAX_AUDIO_GAP_S = 60.0


class AudioStream(OnlineStream):
    """Rolling mono buffer; positions count samples from the first chunk's stamp (offline: clip.start_ns).

    A chunk stamped more than AUDIO_GAP_S after the end of the previous one is
    placed at its stamp: the gap is zero-filled and the windows over it stale;
    NaN samples are zeroed and stale too. `gaps` counts the gaps.

    `prepare(t)` computes the MFCC of a tick whose window has fully arrived
    (what `row(t)` returns from then on cannot change: later samples, gaps and
    NaN runs all lie at or after the end of the buffer, and pruning keeps every
    window of a tick not emitted yet), so a tick completed by another stream's
    message does not wait for it.
    """

    def __init__(self, modality: Modality, context: OnlineContext):
        self.modality = modality
        self.context = context
        self.gaps = 0
        self.reset()

    def reset(self) -> None:
        self.rate: int | None = None
        self.start_ns = 0
        self.total = 0  # samples received (gaps zero-filled), i.e. the next absolute position
        self.base = 0  # absolute position of buf[0]
        self.buf = np.zeros(0, np.float32)
        self.bad: list[tuple[int, int]] = []  # absolute [begin, end) zero-filled: gaps, NaN
        self.length = 0
        self.ahead: dict[int, tuple[np.ndarray, bool]] = {}  # tick -> row(tick), computed by prepare

    def accept(self, stamp_ns: int, data: Any) -> bool:
        if hasattr(data, "samples") and hasattr(data, "rate"):
            samples, rate = data.samples, data.rate
        else:
            samples, rate = data
        samples = np.asarray(samples, np.float32)
        if samples.ndim not in (1, 2) or len(samples) == 0 or int(rate) <= 0:
            return False
        mono = samples.mean(axis=1) if samples.ndim == 2 else samples
        if self.rate is None:
            self.rate, self.start_ns = int(rate), int(stamp_ns)
            self.length = mfcc_mod.window_length(self.rate)
        elif int(rate) != self.rate:
            return False
        expected = int(round((stamp_ns - self.start_ns) * self.rate / 1e9))
        if expected - self.total > MAX_AUDIO_GAP_S * self.rate:  # a broken stamp, not a pause: never zero-fill hours
            return False
        if expected - self.total > AUDIO_GAP_S * self.rate:
            self._append(np.zeros(expected - self.total, np.float32), bad=True)
            self.gaps += 1
        finite = np.isfinite(mono)
        if not finite.all():
            self._append(np.where(finite, mono, 0.0).astype(np.float32), bad=True)
        else:
            self._append(mono, bad=False)
        return True

    def _append(self, mono: np.ndarray, bad: bool) -> None:
        if bad and len(mono):
            self.bad.append((self.total, self.total + len(mono)))
        self.buf = np.concatenate([self.buf, mono.astype(np.float32, copy=False)])
        self.total += len(mono)

    def _end_position(self, t_ns: int) -> int:
        # the same float expression as mfcc.tick_windows, so the windows are the offline ones
        return int(np.floor((np.int64(t_ns) - np.int64(self.start_ns)) * self.rate / 1e9))

    def reaches_ns(self) -> int | None:
        if self.rate is None:
            return None
        return self.start_ns + int(self.total * 1e9 / self.rate)

    def ready(self, t_ns: int) -> bool:
        return self.rate is not None and self.total >= self._end_position(t_ns)

    def prepare(self, t_ns: int) -> None:
        """The MFCC of every tick from t on whose window has arrived (a few at most: audio comes in short chunks)."""
        for k in range(MAX_AHEAD):
            t = t_ns + k * TICK_NS
            if not self.ready(t):
                return
            if t not in self.ahead:
                self.ahead[t] = self._row(t)

    def row(self, t_ns: int) -> tuple[np.ndarray, bool]:
        ahead = self.ahead.pop(t_ns, None)
        return ahead if ahead is not None else self._row(t_ns)

    def peek(self, t_ns: int) -> tuple[np.ndarray, bool]:
        ahead = self.ahead.get(t_ns)
        return ahead if ahead is not None else self._row(t_ns)

    def _row(self, t_ns: int) -> tuple[np.ndarray, bool]:
        if self.rate is None:
            return self.modality.empty_row(self.context), True
        end = self._end_position(t_ns)
        begin = end - self.length
        window = np.zeros(self.length, np.float32)
        lo, hi = max(begin, self.base), min(end, self.total)
        if hi > lo:
            window[lo - begin : hi - begin] = self.buf[lo - self.base : hi - self.base]
        stale = begin < 0 or end > self.total or begin < self.base
        stale = stale or any(b < end and e > begin for b, e in self.bad)
        return mfcc_mod.mfcc_windows(window[None], self.rate), stale

    def prune(self, lower_ns: int) -> None:
        if self.rate is None:
            return
        for t in [t for t in self.ahead if t < lower_ns]:
            del self.ahead[t]
        keep_from = max(0, self._end_position(lower_ns) - self.length)
        if keep_from > self.base:
            cut = min(keep_from - self.base, len(self.buf))
            self.buf = self.buf[cut:]
            self.base += cut
        self.bad = [(b, e) for b, e in self.bad if e > self.base]


PAPER_SPECS: tuple[Modality, ...] = (HandCamera(), HeadDepth(), ForceTorque(), Microphone(), HeadCamera())
