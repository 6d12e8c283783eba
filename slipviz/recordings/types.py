"""Plain data types shared by every source of recordings.

A *recording* is one trial: a ROS 1 / ROS 2 bag, one of the authors' trial
folders, or a generated trial. Sources implement the :class:`Recording`
protocol; everything above this layer (features, viewer, labels) only sees it.

Conventions
- Times are int64 nanoseconds on the ROS clock (header stamp when it is set,
  the bag's receive time otherwise). Series are sorted by time, duplicates removed.
- Colour images are RGB uint8 (h, w, 3), whatever the encoding on the wire.
- Depth images are float32 metres (h, w), NaN where the sensor saw nothing.
- Wrench columns are fx, fy, fz [N], tx, ty, tz [N m].
- Audio samples are float32 in [-1, 1], shape (n, channels).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Protocol, Sequence, runtime_checkable

import numpy as np

#: Where a drop time came from, most trusted first.
DROP_SOURCES: tuple[str, ...] = ("manual", "gripper_command", "hand_motor_joint", "ft_weight", "authors_csv", "none")

#: The paper's eight objects and their weights in grams.
OBJECTS: dict[str, float] = {
    "cracker_box": 421.0,
    "cookies": 30.0,
    "furry_toy": 102.0,
    "book": 214.0,
    "metal_cup": 118.0,
    "plastic_plate": 38.0,
    "eraser": 10.0,
    "plastic_bottle": 423.0,
}
PATTERNS: tuple[str, ...] = ("forward", "backward", "sideways", "rotation")
CONDITIONS: tuple[str, ...] = ("standing", "moving", "disturbance")


@dataclass(frozen=True)
class StreamInfo:
    """One role's stream inside a recording."""

    role: str
    topic: str
    msgtype: str
    count: int
    stamps_ns: np.ndarray  # int64, sorted, unique

    @property
    def rate_hz(self) -> float:
        if len(self.stamps_ns) < 2:
            return 0.0
        span = (self.stamps_ns[-1] - self.stamps_ns[0]) / 1e9
        return (len(self.stamps_ns) - 1) / span if span > 0 else 0.0

    @property
    def max_gap_s(self) -> float:
        if len(self.stamps_ns) < 2:
            return 0.0
        return float(np.diff(self.stamps_ns).max() / 1e9)


@dataclass(frozen=True)
class ImageFrame:
    stamp_ns: int
    #: RGB uint8 (h, w, 3) or depth float32 metres (h, w); empty, (0, 0, 3) or (0, 0), when read with
    #: images(..., pixels=False) and the compressed bytes below are kept instead (nothing decoded)
    image: np.ndarray
    encoding: str  # as on the wire: rgb8, bgr8, mono8, 16UC1, 32FC1, jpeg, png, compressedDepth png
    jpeg: bytes | None = None  # the original JPEG bytes when the source held them (pass-through to Rerun)
    png_depth: bytes | None = None  # a 16UC1 compressedDepth frame's PNG (millimetres), when the source held it

    @property
    def has_pixels(self) -> bool:
        return self.image.size > 0


@dataclass(frozen=True)
class WrenchSeries:
    stamps_ns: np.ndarray  # int64 (n,)
    values: np.ndarray  # float64 (n, 6): fx fy fz tx ty tz
    frame_id: str = ""

    def weight_grams(self) -> np.ndarray:
        """The authors' weight scalar of every reading (see weight_grams)."""
        if len(self.values) == 0:
            return np.zeros(0)
        return weight_grams(self.values[:, :3], self.values[0, :3])


def grams_force(newtons):
    """Newtons -> grams-force, with standard gravity as the authors took it (x * 1000 / 9.81, in that order)."""
    return np.asarray(newtons) * 1000.0 / 9.81


def weight_grams(force: np.ndarray, force0: np.ndarray) -> np.ndarray:
    """The authors' F/T scalar in grams: |F - F0| * 1000 / 9.81, force only, F0 = the first reading.

    It is the *change* of load on the wrist, not the held weight: it rises when
    the object falls. The one copy of the formula (offline, online, viewer, generator).
    """
    delta = np.asarray(force) - force0
    # one reading: the plain vector norm (a BLAS dot), rounded as the online path always computed it
    return grams_force(np.linalg.norm(delta) if delta.ndim == 1 else np.linalg.norm(delta, axis=1))


@dataclass(frozen=True)
class ScalarSeries:
    """A single scalar over time (the authors' weight log)."""

    stamps_ns: np.ndarray
    values: np.ndarray


@dataclass(frozen=True)
class AudioClip:
    samples: np.ndarray  # float32 (n, channels) in [-1, 1]
    rate: int
    start_ns: int  # stamp of the first sample
    #: stamps of the chunks as received and their sample offsets: lets online code replay arrival order
    chunk_stamps_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    chunk_offsets: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    @property
    def duration_s(self) -> float:
        return len(self.samples) / self.rate if self.rate else 0.0

    def mono(self) -> np.ndarray:
        return self.samples.mean(axis=1) if self.samples.ndim == 2 else self.samples


@dataclass(frozen=True)
class JointSeries:
    stamps_ns: np.ndarray
    names: tuple[str, ...]
    position: np.ndarray  # (n, j), NaN where a message lacked the joint
    effort: np.ndarray  # (n, j)

    def joint(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(position, effort) of one joint; KeyError when absent."""
        j = self.names.index(name)
        return self.position[:, j], self.effort[:, j]


@dataclass(frozen=True)
class TrialMeta:
    """What is known about a trial, beside its sensor data."""

    trial_id: str  # stable across machines: derived from content, never from the path
    source: str  # path as given
    format: str  # ros1, ros2-mcap, ros2-sqlite3, authors-folder, authors-table
    start_ns: int
    end_ns: int
    object: str | None = None
    pattern: str | None = None
    condition: str | None = None
    drop_ns: int | None = None
    drop_source: str = "none"
    gripper_open_ns: int | None = None  # when the gripper was commanded / seen to open
    #: generator ground truth, when the recording is synthetic (true drop, failed flag, seed...)
    truth: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def drop_s(self) -> float | None:
        """Drop time in seconds from the start of the recording."""
        return None if self.drop_ns is None else seconds_since(self.start_ns, self.drop_ns)


@dataclass(frozen=True)
class TrialLabel:
    """An engineer's decision about one trial; it overrides what was detected.

    The label store (labels layer) persists these; datasets take them as a plain
    mapping trial_id -> TrialLabel, so layers below never import the store.
    """

    trial_id: str
    drop_ns: int | None = None  # None: keep the detected drop time
    excluded: bool = False
    reason: str = ""
    source: str = "manual"
    drop_s: float | None = None  # seconds from the recording's start, used when drop_ns is unknown


def stamp_at(start_ns: int, seconds: float) -> int:
    """The ROS stamp `seconds` after `start_ns` (rounded to the nanosecond): the one seconds -> stamp rule."""
    return int(start_ns) + int(round(seconds * 1e9))


def seconds_since(start_ns: int, stamp_ns: int) -> float:
    """Seconds from `start_ns` to `stamp_ns`: the one stamp -> seconds rule."""
    return (int(stamp_ns) - int(start_ns)) / 1e9


def effective_drop(meta: TrialMeta, label: TrialLabel | None) -> tuple[int | None, str]:
    """The drop stamp and where it came from: a label's drop (ns, or seconds from the start) overrides the detected one."""
    if label is not None and label.drop_ns is not None:
        return int(label.drop_ns), label.source or "manual"
    if label is not None and label.drop_s is not None:
        return stamp_at(meta.start_ns, label.drop_s), label.source or "manual"
    return meta.drop_ns, meta.drop_source


@runtime_checkable
class Recording(Protocol):
    """One trial, decoded lazily: nothing heavy is read until asked for."""

    path: Path
    meta: TrialMeta
    streams: dict[str, StreamInfo]  # role -> stream, only the roles present and usable
    warnings: list[str]  # one line each: skipped topics, dropped messages

    def has(self, role: str) -> bool: ...

    def stamps(self, role: str) -> np.ndarray: ...

    def images(self, role: str, indices: Sequence[int] | None = None, *, pixels: bool = True) -> Iterator[ImageFrame]:
        """Decoded frames of an image role, in time order; only `indices` when given.

        `pixels=False`: a frame the source holds as JPEG or 16UC1 PNG may come with its bytes only
        (ImageFrame.jpeg / png_depth, empty image): the viewer passes them through without decoding.
        """
        ...

    def wrench(self) -> WrenchSeries: ...

    def weight(self) -> ScalarSeries:
        """The authors' weight scalar in grams (from the wrench, or read directly)."""
        ...

    def audio(self) -> AudioClip: ...

    def joints(self) -> JointSeries: ...

    def gripper_commands(self) -> ScalarSeries:
        """Commanded hand_motor_joint positions [rad] over time (empty when absent)."""
        ...
