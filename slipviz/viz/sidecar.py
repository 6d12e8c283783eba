"""Label lanes that replace earlier ones, and sidecar .rrd files that carry only them.

Rerun never deletes logged data: a new state logged on /labels/state adds a
change, it does not remove the old ones. To *replace* a lane, the new label
is written at every stamp the lane was ever written at (as well as at its own
change points), with the state the new label has at that stamp. Rows at the
same stamp resolve to the newest, so the lane then reads exactly like the new
label. The review loop remembers the stamps it wrote; a sidecar reads them
from the saved .rrd.

A sidecar is a small .rrd with the saved recording's application id and
recording id, holding only the new label lanes, drop mark, events and a new
threshold line (with the alarms it implies). `rerun big.rrd side.rrd` or
`rerun rrd merge big.rrd side.rrd -o merged.rrd` shows the merge; the big
file is never rewritten. Time columns use the saved file's own `drop_time`
reference, so the new lanes line up with the rest of the recording.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import pyarrow as pa
import rerun as rr

from slipviz.errors import SlipvizError
from slipviz.recordings.types import TrialLabel, stamp_at
from slipviz.viz import entities as E
from slipviz.viz.log import ABNORMAL_WINDOW_NS, STATE_COLORS, TICK_NS, TrialClock
from slipviz.viz.rrdfile import saved_stream

LANE_ENTITIES: tuple[str, str] = (E.LABEL_STATE, E.LABEL_DROP)


class SidecarError(SlipvizError):
    """A sidecar that cannot be written (unreadable saved file, nothing to add, model not in the file)."""


# ---------------------------------------------------------------- the lanes


@dataclass(frozen=True)
class LaneLabel:
    """What the label lanes of one trial show."""

    start_ns: int
    drop_ns: int | None
    source: str = "manual"
    excluded: bool = False
    reason: str = ""

    @classmethod
    def of(cls, start_ns: int, label: TrialLabel | None, detected_ns: int | None = None,
           detected_source: str = "none") -> "LaneLabel":
        """A stored label over the detected drop (the same precedence as `slipviz view`)."""
        if label is not None and label.drop_ns is not None:
            drop, source = int(label.drop_ns), label.source or "manual"
        elif label is not None and label.drop_s is not None:
            drop, source = stamp_at(start_ns, label.drop_s), label.source or "manual"
        else:
            drop, source = detected_ns, detected_source
        excluded = bool(label is not None and label.excluded)
        return cls(int(start_ns), drop, source, excluded, label.reason if excluded else "")


def lane_points(label: LaneLabel) -> dict[str, list[tuple[int, str | None]]]:
    """Change points of each lane, in time order; None clears the lane (the drop mark's end)."""
    if label.excluded:
        states: list[tuple[int, str | None]] = [(label.start_ns, "excluded")]
    elif label.drop_ns is None:
        states = [(label.start_ns, "no drop known")]
    else:
        d = label.drop_ns
        states = [(min(label.start_ns, d), "holding"), (d, "slip window"), (d + ABNORMAL_WINDOW_NS, "after")]
    drop: list[tuple[int, str | None]] = []
    if label.drop_ns is not None:
        drop = [(label.drop_ns, f"drop ({label.source})"), (label.drop_ns + TICK_NS, None)]
    return {E.LABEL_STATE: states, E.LABEL_DROP: drop}


def state_at(points: Sequence[tuple[int, str | None]], stamp_ns: int) -> str | None:
    """The lane's state at a stamp (None before its first change or after a clear)."""
    current = None
    for t, state in points:
        if t > stamp_ns:
            break
        current = state
    return current


def log_label_lanes(rec: rr.RecordingStream, clock: TrialClock, label: LaneLabel,
                    overwrite: Mapping[str, Iterable[int]] | None = None) -> dict[str, set[int]]:
    """Log the lanes of `label`, also at every stamp in `overwrite`; returns all stamps written per lane."""
    overwrite = overwrite or {}
    written: dict[str, set[int]] = {}
    rec.log(E.LABEL_STATE, rr.StateConfiguration(values=list(STATE_COLORS), colors=list(STATE_COLORS.values())), static=True)
    for entity, points in lane_points(label).items():
        stamps = sorted({t for t, _ in points} | {int(t) for t in overwrite.get(entity, ())})
        for t in stamps:
            state = state_at(points, t)
            clock.set(rec, t)
            rec.log(entity, rr.StateChange(state=state) if state is not None else rr.StateChange.cleared())
        written[entity] = set(stamps)
    return written


def label_event(label: LaneLabel, who: str = "") -> tuple[int, str, str]:
    """(stamp, level, text) of the /events line announcing a new label."""
    by = f" by {who}" if who else ""
    if label.excluded:
        return label.start_ns, "WARN", f"label{by}: trial excluded: {label.reason or 'no reason given'}"
    if label.drop_ns is None:
        return label.start_ns, "WARN", f"label{by}: no drop time"
    return label.drop_ns, "INFO", f"label{by}: drop at {(label.drop_ns - label.start_ns) / 1e9:.3f} s from the start ({label.source})"


def log_events(rec: rr.RecordingStream, clock: TrialClock, events: Iterable[tuple[int, str, str]]) -> None:
    for stamp, level, text in sorted(events, key=lambda e: e[0]):
        clock.set(rec, stamp)
        rec.log(E.EVENTS, rr.TextLog(text, level=level))


def log_threshold(rec: rr.RecordingStream, clock: TrialClock, model: str, stamps_ns: np.ndarray, nap: np.ndarray,
                  threshold: float) -> int:
    """A new threshold line over the saved NAP ticks, and the alarms it implies; returns the alarm count.

    Ticks no longer over the threshold get a NaN alarm point (a gap), which
    hides an alarm the saved file may hold there.
    """
    stamps_ns = np.asarray(stamps_ns, np.int64)
    nap = np.asarray(nap, np.float64)
    alarm = nap > threshold
    columns = clock.columns(stamps_ns)
    rec.send_columns(E.detector_entity(model, "threshold"), indexes=columns,
                     columns=rr.Scalars.columns(scalars=np.full(len(stamps_ns), float(threshold))))
    rec.send_columns(E.detector_entity(model, "alarm"), indexes=columns,
                     columns=rr.Scalars.columns(scalars=np.where(alarm, nap, np.nan)))
    return int(alarm.sum())


# ---------------------------------------------------------------- the saved file


@dataclass
class SavedTrial:
    """What a sidecar needs to know of a saved trial .rrd."""

    path: Path
    application_id: str
    recording_id: str
    reference_ns: int  # drop_time = ros_time - reference_ns in this file
    start_ns: int
    lane_stamps: dict[str, set[int]] = field(default_factory=dict)
    nap: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # model -> (stamps, values)

    def clock(self) -> TrialClock:
        return TrialClock(self.reference_ns)


def _tables(reader, entity_prefix: str) -> dict[str, list[pa.RecordBatch]]:
    by_entity: dict[str, list[pa.RecordBatch]] = {}
    for chunk in reader.stream().filter(content=f"{entity_prefix}/**", is_static=False).to_chunks():
        batch = chunk.to_record_batch()
        entity = batch.schema.metadata[b"rerun:entity_path"].decode()
        by_entity.setdefault(entity, []).append(batch)
    return by_entity


def _column_ns(batches: list[pa.RecordBatch], name: str) -> np.ndarray:
    parts = [b.column(name).cast(pa.int64()).to_numpy(zero_copy_only=False) for b in batches if name in b.schema.names]
    return np.concatenate(parts) if parts else np.zeros(0, np.int64)


def _scalars(batches: list[pa.RecordBatch]) -> np.ndarray:
    values = []
    for b in batches:
        column = b.column("Scalars:scalars").combine_chunks() if isinstance(b.column("Scalars:scalars"), pa.ChunkedArray) \
            else b.column("Scalars:scalars")
        values.append(np.asarray(column.flatten().to_numpy(zero_copy_only=False), np.float64))
    return np.concatenate(values) if values else np.zeros(0)


def read_saved(path: Path | str) -> SavedTrial:
    """Ids, time reference, lane stamps and NAP tracks of a trial saved by `slipviz view --save`."""
    from rerun.chunk import RrdReader

    path = Path(path)
    if not path.is_file():
        raise SidecarError(f"{path}: no such .rrd file; save the trial first with `slipviz view PATH --save {path}`")
    try:
        reader = RrdReader(path)
        stores = list(reader.recordings())
    except Exception as exc:  # the reader raises several types for damaged files
        raise SidecarError(f"{path}: not a readable .rrd file ({type(exc).__name__}); save the trial again") from None
    if len(stores) != 1:
        raise SidecarError(f"{path}: holds {len(stores)} recordings, a sidecar extends exactly one; pass one trial's .rrd")
    store = stores[0]
    labels = _tables(reader, E.LABELS)
    state = labels.get(E.LABEL_STATE, [])
    ros = _column_ns(state, E.ROS_TIME)
    rel = _column_ns(state, E.DROP_TIME)
    if len(ros) == 0 or len(rel) != len(ros):
        raise SidecarError(f"{path}: has no {E.LABEL_STATE} lane on {E.ROS_TIME} and {E.DROP_TIME}; "
                           "it was not saved by `slipviz view --save`")
    saved = SavedTrial(path, str(store.application_id), str(store.recording_id),
                       reference_ns=int(ros[0] - rel[0]), start_ns=int(ros.min()))
    for entity in LANE_ENTITIES:
        saved.lane_stamps[entity] = set(_column_ns(labels.get(entity, []), E.ROS_TIME).tolist())
    prefix = f"{E.DETECTOR}/"
    for entity, batches in _tables(reader, E.DETECTOR).items():
        if entity.startswith(prefix) and entity.endswith("/nap"):
            stamps, values = _column_ns(batches, E.ROS_TIME), _scalars(batches)
            order = np.argsort(stamps, kind="stable")
            saved.nap[entity[len(prefix):-len("/nap")]] = (stamps[order], values[order])
    return saved


@dataclass
class SidecarResult:
    path: Path
    recording_id: str
    lanes: dict[str, int] = field(default_factory=dict)  # entity -> rows written
    thresholds: dict[str, tuple[float, int]] = field(default_factory=dict)  # model -> (threshold, alarms)


def write_sidecar(
    saved_rrd: Path | str,
    out: Path | str,
    *,
    label: LaneLabel | None = None,
    thresholds: Mapping[str, float] | None = None,
    who: str = "",
) -> SidecarResult:
    """Write a sidecar .rrd (atomically) that merges into `saved_rrd` in the viewer; see the module doc."""
    from slipviz.atomic import check_output_file

    saved_rrd, out = Path(saved_rrd), Path(out)
    thresholds = dict(thresholds or {})
    # the output's own mistakes first: they hold whatever the label store says
    if out.resolve() == saved_rrd.resolve():
        raise SidecarError(f"{out}: is the saved recording itself; a sidecar goes into a new file (e.g. {saved_rrd.stem}.labels.rrd)")
    check_output_file(out, "sidecar", f"{saved_rrd.stem}.labels.rrd")
    if label is None and not thresholds:
        raise SidecarError(f"{out}: nothing to write; give a label (a trial in the label store) or a model's threshold")
    saved = read_saved(saved_rrd)
    for name, value in thresholds.items():
        if name not in saved.nap:
            known = ", ".join(sorted(saved.nap)) or "none"
            raise SidecarError(f"{saved_rrd}: has no NAP lane of model {name!r} (it has: {known}); "
                               "save the trial with that model (`slipviz view --model`) first")
        if not math.isfinite(value):
            raise SidecarError(f"model {name!r}: threshold {value} is not a finite number; set a threshold first")
    result = SidecarResult(out, saved.recording_id)
    clock = saved.clock()
    # no blueprint: the saved file's layout stays in charge
    with saved_stream(out, saved.recording_id, application_id=saved.application_id) as rec:
        events: list[tuple[int, str, str]] = []
        if label is not None:
            written = log_label_lanes(rec, clock, label, overwrite=saved.lane_stamps)
            result.lanes = {entity: len(stamps) for entity, stamps in written.items()}
            events.append(label_event(label, who))
        for name, value in thresholds.items():
            stamps, nap = saved.nap[name]
            alarms = log_threshold(rec, clock, name, stamps, nap, float(value))
            result.thresholds[name] = (float(value), alarms)
            events.append((int(stamps[0]) if len(stamps) else saved.start_ns, "INFO",
                           f"{name}: threshold now {value:.6g} ({alarms} ticks over it)"))
        log_events(rec, clock, events)
    return result


def trial_sidecar(
    trial: str | Path,
    saved_rrd: Path | str,
    out: Path | str,
    *,
    store: Path | str | None = None,
    models: Sequence[Path | str] = (),
) -> SidecarResult:
    """The stored label of `trial` (an id, or its recording) and the models' thresholds, as a sidecar of `saved_rrd`.

    Without a label in the store (or no store) only the thresholds are written.
    """
    from slipviz.viz.view import load_detectors

    saved = read_saved(saved_rrd)
    meta = None
    if Path(trial).exists():
        from slipviz.recordings.source import open_recording

        recording = open_recording(Path(trial))
        meta = recording.meta
        close = getattr(recording, "close", None)
        if close is not None:
            close()
        trial_id = meta.trial_id
    else:
        trial_id = str(trial)
    if trial_id != saved.recording_id:
        raise SidecarError(f"{saved_rrd}: is recording {saved.recording_id!r}, not trial {trial_id!r}; "
                           "give the .rrd saved from that trial")
    label = None
    who = ""
    if store is not None:
        from slipviz.labels.store import LabelStore

        record = LabelStore(store).get(trial_id)
        if record is not None and (record.has_drop or record.excluded):
            start = meta.start_ns if meta is not None else (record.start_ns if record.start_ns is not None else saved.start_ns)
            label = LaneLabel.of(start, record.to_label(start),
                                 meta.drop_ns if meta is not None else None, meta.drop_source if meta is not None else "none")
            who = record.who
        elif not models:
            raise SidecarError(f"{store}: trial {trial_id!r} has no drop time or exclusion; "
                               "label it (`slipviz label set` / `label review`) or give --model for a threshold")
    thresholds = {named.name: float(named.detector.threshold_) for named in load_detectors(models)}
    return write_sidecar(saved_rrd, out, label=label, thresholds=thresholds, who=who)
