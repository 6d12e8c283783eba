"""What a modality is: one spec holds every fact and every per-modality step.

A :class:`Modality` names the recording role it reads, the per-row shape and
dtype of what it caches, how it becomes a model input (fixed scaling or the
model's min-max), the integration branch that compresses it, where the viewer
shows it and how it is named. Its steps are the *same functions* offline (a
whole recording on the 10 Hz grid) and online (message by message): `encode`
turns one message's payload into a cached sample, `inputs` turns cached rows
into model inputs. Nothing outside the table tests a modality's name.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

from slipviz.features.sync import latest_at
from slipviz.recordings.types import Recording

#: Kinds of integration branch (model/integration.py builds them from these).
BRANCH_KINDS: tuple[str, ...] = ("conv2d", "tile", "conv1d")


@dataclass(frozen=True)
class Branch:
    """How the integration network compresses one modality onto the 8x8 grid."""

    name: str
    kind: str  # one of BRANCH_KINDS
    in_channels: int  # conv2d: image channels; tile / conv1d: values per row
    channels: int  # channels this modality contributes to the 8x8 grid


@dataclass(frozen=True)
class OnlineContext:
    """What an online stream may need beyond its messages."""

    ft_mode: str = "weight"
    feature_shapes: Mapping[str, tuple[int, ...]] | None = None  # fitted per-row shapes (e.g. MFCC width)
    profile: Any = None  # the recording's TopicProfile (joint names)


class Modality:
    """One sensor modality; subclasses set the class attributes and the steps."""

    name: str  # feature name in datasets, models and the CLI
    role: str  # recording role (topic profile) it is read from
    display: str  # what a person calls it: "hand camera"
    unit: str  # unit of the raw values shown
    entity: str  # viewer entity path of its raw stream
    sensor_set: str | None = None  # its single-sensor set in the ablation grid (None: never alone)
    paper: bool = False  # one of the paper's four sensors
    opt_in: bool = False  # only in datasets that ask for it by name
    defines_grid: bool = True  # its stream's first and last stamps bound the 10 Hz grid
    #: its first row is whole this long after its stream's first stamp (the microphone: one MFCC window); the grid
    #: starts no earlier, so no tick gets a zero-filled first row that would stretch the min-max scaling
    grid_lead_ns: int = 0
    scaling: str = "minmax"  # "fixed" (to [0, 1] here) or "minmax" (fitted by the model on training rows)
    ft_modes: tuple[str, ...] = ("weight",)  # forms it can take (only F/T has two)
    flexible_width: range | None = None  # accepted per-row widths when not fixed (MFCC variants)
    #: what the learned scorer's causal windows (features/windows.py) take of it per tick: "values" (its model
    #: input row, flattened), "branch" (the channel means of its integration branch: a camera frame's 3072 pixels
    #: are too many to window), or None (never a learned input: say why where it is set)
    window: str | None = "values"

    # -- shapes -------------------------------------------------------------
    def row_shape(self, ft_mode: str = "weight") -> tuple[int, ...]:
        """Per-row shape of the model input (without the batch axis)."""
        raise NotImplementedError

    def branch(self, ft_mode: str = "weight", row_shape: tuple[int, ...] | None = None) -> Branch:
        raise NotImplementedError

    # -- offline ------------------------------------------------------------
    def present(self, recording: Recording) -> bool:
        return recording.has(self.role)

    def grid_stamps(self, recording: Recording) -> list[np.ndarray]:
        """Stamps that bound the grid (only asked of `defines_grid` modalities), the start moved by `grid_lead_ns`."""
        return lead_stamps([recording.stamps(self.role)], self.grid_lead_ns)

    def extract(self, recording: Recording, ticks_ns: np.ndarray, tolerance_ns: int) -> tuple[dict[str, np.ndarray], np.ndarray] | None:
        """Cached arrays on the grid (key -> (n, ...)) and the stale flags (n,), or None when absent."""
        raise NotImplementedError

    def available(self, arrays: Mapping[str, np.ndarray], ft_mode: str = "weight") -> bool:
        """Whether cached arrays hold this modality (in this form)."""
        return self.name in arrays

    def inputs(self, arrays: Mapping[str, np.ndarray], rows: Any, ft_mode: str = "weight") -> np.ndarray:
        """float32 model inputs of the cached `rows` (fixed scaling applied here)."""
        return arrays[self.name][rows].astype(np.float32)

    # -- online -------------------------------------------------------------
    def online_stream(self, context: OnlineContext, tolerance_ns: int) -> "OnlineStream":
        raise NotImplementedError

    def empty_row(self, context: OnlineContext) -> np.ndarray:
        """A 1-row model input of zeros (warm-up, and ticks before the first message)."""
        shape = tuple((context.feature_shapes or {}).get(self.name, self.row_shape(context.ft_mode)))
        return np.zeros((1, *shape), np.float32)

    def __repr__(self) -> str:
        return f"<modality {self.name} from {self.role}>"


# ---------------------------------------------------------------- shared steps


def sample_on_grid(values: np.ndarray, stamps_ns: np.ndarray, ticks_ns: np.ndarray, tolerance_ns: int):
    """Latest value <= each tick (zeros before the first), and stale flags: the offline rule of every series."""
    index, stale = latest_at(stamps_ns, ticks_ns, tolerance_ns)
    have = (index >= 0).reshape(-1, *([1] * (values.ndim - 1)))
    return np.where(have, values[np.maximum(index, 0)], 0.0), stale


def sample_payloads(name: str, recording: Recording, role: str, encode, ticks_ns: np.ndarray, tolerance_ns: int):
    """A generically read role (recording.payloads) on the grid: each payload through the modality's per-message
    `encode` (None drops it), then the latest row <= each tick; ({name: rows}, stale) or None when nothing is usable."""
    stamps, payloads = recording.payloads(role)
    rows = [encode(p) for p in payloads]
    keep = np.array([r is not None for r in rows], bool)
    if not keep.any():
        return None
    values = np.stack([r for r in rows if r is not None])
    on_grid, stale = sample_on_grid(values, np.asarray(stamps)[keep], ticks_ns, tolerance_ns)
    return {name: on_grid.astype(np.float32)}, stale


class OnlineStream:
    """State of one modality in the online detector: what a pending tick may still need."""

    def accept(self, stamp_ns: int, data: Any) -> bool:
        """Validate and keep one message's payload; False drops it."""
        raise NotImplementedError

    def reaches_ns(self) -> int | None:
        """Newest stream time this stream's data covers (None before any)."""
        raise NotImplementedError

    def ready(self, t_ns: int) -> bool:
        """True once everything tick t can take has arrived."""
        reach = self.reaches_ns()
        return reach is not None and reach >= t_ns

    def row(self, t_ns: int) -> tuple[np.ndarray, bool]:
        """The 1-row model input at tick t and whether it is stale."""
        raise NotImplementedError

    def peek(self, t_ns: int) -> tuple[np.ndarray, bool]:
        """`row(t)` as it would be now, leaving the state as it is (a tick scored ahead, before it is complete)."""
        return self.row(t_ns)

    def prune(self, lower_ns: int) -> None:
        """Forget what no tick >= lower can take."""

    def prepare(self, t_ns: int) -> None:
        """Compute ahead, while nothing waits, what `row(t)` will return (ticks t not emitted yet)."""

    def reset(self) -> None:
        """The stream's clock went back and was adopted: start afresh."""


class SampleStream(OnlineStream):
    """Samples at stamps, latest <= t taken (every modality but audio).

    `encode(data)` is the modality's per-message step (None rejects the
    message); `to_row(sample)` turns the kept sample into a 1-row input.
    """

    def __init__(self, modality: Modality, context: OnlineContext, tolerance_ns: int, encode, to_row):
        self.modality = modality
        self.context = context
        self.tolerance_ns = tolerance_ns
        self.encode = encode
        self.to_row = to_row
        self.items: deque[tuple[int, Any]] = deque()
        self.period_ns: int | None = None  # between the last two samples kept: when the next one is due

    def accept(self, stamp_ns: int, data: Any) -> bool:
        try:
            sample = self.encode(data)
        except (ValueError, TypeError):
            return False
        if sample is None:
            return False
        if self.items:
            self.period_ns = stamp_ns - self.items[-1][0]
        self.items.append((stamp_ns, sample))
        return True

    def reaches_ns(self) -> int | None:
        return self.items[-1][0] if self.items else None

    def at(self, t_ns: int) -> tuple[int, Any] | None:
        found = None
        for item in self.items:
            if item[0] > t_ns:
                break
            found = item
        return found

    def row(self, t_ns: int) -> tuple[np.ndarray, bool]:
        sample = self.at(t_ns)
        if sample is None:
            return self.modality.empty_row(self.context), True
        return self.to_row(sample[1]), t_ns - sample[0] >= self.tolerance_ns

    def prune(self, lower_ns: int) -> None:
        """Keep the latest sample <= lower and all after it."""
        items = self.items
        while len(items) >= 2 and items[1][0] <= lower_ns:
            items.popleft()

    def reset(self) -> None:
        self.items.clear()
        self.period_ns = None


def lead_stamps(stamp_arrays: list[np.ndarray], lead_ns: int) -> list[np.ndarray]:
    """`stamp_arrays` plus, with a lead, the first stamp + lead_ns: the grid (first / last stamps) starts no earlier."""
    if not lead_ns:
        return stamp_arrays
    firsts = [int(s[0]) for s in stamp_arrays if len(s)]
    return stamp_arrays + ([np.array([min(firsts) + int(lead_ns)], np.int64)] if firsts else [])
