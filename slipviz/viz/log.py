"""Log one trial into a Rerun recording stream: sensors, MFCC, labels, detector scores, events.

Every stream keeps its own stamps and is logged on two timelines: `ros_time`
(the ROS stamp as a timestamp) and `drop_time` (seconds relative to the drop,
so several trials line up when compared). Scalar streams go in one
`send_columns` call each; images in small column batches (one giant batch is
slower, one call per frame is slower still). A stream the recording cannot
deliver is skipped with a warning and an /events line; the rest is logged.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field, replace
from typing import Iterable, Mapping, Sequence

import numpy as np
import rerun as rr

from slipviz.errors import SlipvizError, warn
from slipviz.features.sync import ABNORMAL_WINDOW_NS, DEFAULT_TOLERANCE_NS, TICK_NS
from slipviz.recordings.messages import ViewState, kind_of, view
from slipviz.recordings.profile import IMAGE_ROLES, ROLES
from slipviz.recordings.types import Recording, TrialLabel, effective_drop
from slipviz.viz import entities as E

MFCC_HISTORY_TICKS = 30  # the scrolling MFCC image shows the last 3 s

#: label lane states and their colours (RGBA)
STATE_COLORS: dict[str, int] = {
    "holding": 0x4CAF50FF,
    "slip window": 0xEF5350FF,
    "after": 0x9E9E9EFF,
    "excluded": 0x795548FF,
    "no drop known": 0x607D8BFF,
}
FORCE_COLORS = np.array([0xE53935FF, 0x43A047FF, 0x1E88E5FF], np.uint32)  # uint32: a list of 3 ints reads as one RGB
MODEL_COLORS = [0x8E24AAFF, 0xFB8C00FF, 0x00897BFF, 0x3949ABFF, 0xC0CA33FF, 0x6D4C41FF]
MODEL_COLOR_NAMES = ("purple", "orange", "teal", "indigo", "lime", "brown")
#: --compare: one colour per trial, the same in every panel (Tableau 10)
TRIAL_COLORS = [0x1F77B4FF, 0xFF7F0EFF, 0x2CA02CFF, 0xD62728FF, 0x9467BDFF, 0x8C564BFF, 0xE377C2FF, 0x7F7F7FFF,
                0xBCBD22FF, 0x17BECFFF]
TRIAL_COLOR_NAMES = ("blue", "orange", "green", "red", "purple", "brown", "pink", "grey", "olive", "cyan")
ALARM_COLOR = 0xD50000FF
THRESHOLD_COLOR = 0x616161FF  # grey: red is the alarm's
#: a fused model's member lanes: light tints, thin, under the fused score they add up to
MEMBER_COLORS = [0x64B5F6FF, 0x81C784FF, 0xFFB74DFF, 0xBA68C8FF, 0x4DB6ACFF, 0xA1887FFF]
MEMBER_COLOR_NAMES = ("blue", "green", "orange", "lilac", "teal", "tan")
#: the authors' F/T scalar is the change of load on the wrist, |F - F0|: it rises when the object falls
LOAD_CHANGE = "load change |F-F0| [g]"


@dataclass(frozen=True)
class ScoreTrack:
    """One model's scores over a trial's 10 Hz ticks."""

    name: str
    stamps_ns: np.ndarray  # int64 (n,)
    nap: np.ndarray  # float (n,)
    threshold: float  # the level alarms are raised over: the model's alarm policy's (`alarm_level_`)
    alarms: np.ndarray | None = None  # the model's alarm policy's pulses; None: every tick over the threshold
    #: a fused model's members: name -> calibrated surprise per tick (the fused score is a rule over them)
    members: Mapping[str, np.ndarray] = field(default_factory=dict)
    #: what the model's training did with this trial (evaluation.split.trial_role): "train", "validation",
    #: "test", or None (not in its split)
    role: str | None = None
    #: what the score is (the model's `score_name`: "NAP", "learned score", "hybrid score", ...)
    score_name: str = "NAP"
    #: the alarm rule whose level `threshold` is ("2 of 3 over 146.2, refractory 3.0 s"); "" = each tick over it
    rule: str = ""
    #: a fused model: the member that made each tick's score (which channel an alarm fired through)
    fired_by: Sequence[str] | None = None

    @property
    def fitted_on(self) -> bool:
        """The model was fitted on this trial's normal rows: its NAP here is in-sample, lower than on any new trial."""
        return self.role == "train"

    @property
    def legend(self) -> str:
        return f"{self.name} {self.score_name}" + (" (trained on this trial: in-sample)" if self.fitted_on else "")

    @property
    def alarm(self) -> np.ndarray:
        return self.nap > self.threshold if self.alarms is None else np.asarray(self.alarms, bool)


@dataclass
class LogSummary:
    """What was logged: entity -> rows, and what was skipped (one line each)."""

    trial_id: str
    drop_ns: int | None
    rows: dict[str, int] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0


@dataclass(frozen=True)
class TrialClock:
    """Turns ROS stamps into the two timelines' columns."""

    reference_ns: int  # the stamp at drop_time 0 (the drop - E.DROP_TIME_OFFSET_S in new reviews)

    @classmethod
    def at_drop(cls, drop_ns: int) -> "TrialClock":
        """The clock of a trial logged now: the drop (or the start, when none is known) at E.DROP_TIME_OFFSET_S."""
        return cls(int(drop_ns) - E.DROP_TIME_OFFSET_NS)

    def columns(self, stamps_ns: np.ndarray) -> list[rr.TimeColumn]:
        stamps_ns = np.asarray(stamps_ns, np.int64)
        return [
            # datetime64[ns]: an int64 array here would silently become nulls (REFERENCE 5)
            rr.TimeColumn(E.ROS_TIME, timestamp=stamps_ns.astype("datetime64[ns]")),
            rr.TimeColumn(E.DROP_TIME, duration=(stamps_ns - self.reference_ns) / 1e9),
        ]

    def set(self, rec: rr.RecordingStream, stamp_ns: int) -> None:
        rec.set_time(E.ROS_TIME, timestamp=np.datetime64(int(stamp_ns), "ns"))
        rec.set_time(E.DROP_TIME, duration=(int(stamp_ns) - self.reference_ns) / 1e9)


def send_drop_time_offset(rec: rr.RecordingStream) -> None:
    """Say in the recording where its drop_time puts the drop (`slipviz open --at` reads it back)."""
    rec.send_property(E.DROP_TIME_PROPERTY, rr.AnyValues(drop_time_offset_s=E.DROP_TIME_OFFSET_S))


def log_recording(
    rec: rr.RecordingStream,
    recording: Recording,
    *,
    scores: Sequence[ScoreTrack] | None = None,
    label: TrialLabel | None = None,
    images: bool = True,
    audio: bool = True,
    mfcc: bool = True,
    image_batch: int = 30,
    image_scale: float = 1.0,
) -> LogSummary:
    """Log one trial into `rec` (already connected to its sink) and return what was logged."""
    started = time.perf_counter()
    meta = recording.meta
    drop_ns, drop_source = effective_drop(recording.meta, label)
    clock = TrialClock.at_drop(drop_ns if drop_ns is not None else meta.start_ns)
    summary = LogSummary(meta.trial_id, drop_ns)
    events: list[tuple[int, str, str]] = []  # (stamp, level, text)

    rec.send_recording_name(_recording_name(recording))
    rec.log(E.TRIAL, rr.TextDocument(trial_card(recording, drop_ns, drop_source, label, scores or ()),
                                     media_type=rr.MediaType.MARKDOWN), static=True)
    rec.send_recording_start_time_nanos(int(meta.start_ns))
    send_drop_time_offset(rec)
    _log_styles(rec, scores or ())

    def attempt(what: str, fn, *args) -> None:
        try:
            fn(*args)
        except (SlipvizError, KeyError, ValueError) as exc:
            text = warn(meta.source, f"{what} not logged ({exc})", "the other streams are shown")
            summary.skipped.append(text)
            events.append((meta.start_ns, "WARN", f"{what} not logged: {exc}"))

    if images:
        for role in IMAGE_ROLES:
            if recording.has(role):
                attempt(role, _log_images, rec, recording, role, clock, summary, image_batch, image_scale)
    if recording.has("wrench"):
        attempt("wrench", _log_wrench, rec, recording, clock, summary)
    elif hasattr(recording, "weight"):
        attempt("weight", _log_weight_only, rec, recording, clock, summary)
    attempt("gripper", _log_gripper, rec, recording, clock, summary)
    for role in ROLES:  # kinds the message table says are plotted through their `view` alone (IMU, laser scan, ...)
        if kind_of(role).generic_view and recording.has(role) and hasattr(recording, "payloads"):
            attempt(role, _log_viewed, rec, recording, role, clock, summary)
    if recording.has("audio") and (audio or mfcc):
        attempt("audio", _log_audio, rec, recording, clock, summary, audio, mfcc)
    _log_labels(rec, recording, clock, summary, drop_ns, drop_source, label, events)
    for i, track in enumerate(scores or ()):
        attempt(f"scores of {track.name}", _log_scores, rec, track, clock, summary, drop_ns, events)
    for text in recording.warnings:
        events.append((meta.start_ns, "WARN", text))
    _log_events(rec, clock, summary, events)
    summary.seconds = time.perf_counter() - started
    return summary


# ---------------------------------------------------------------- pieces


def trial_card(recording: Recording, drop_ns: int | None, drop_source: str, label: TrialLabel | None,
               scores: Sequence[ScoreTrack]) -> str:
    """Markdown title of a trial: each model's verdict first (short, so a narrow panel at 1366x768 still shows it
    whatever the trial id's length), then what the trial is, where the drop is, and the verdicts in full."""
    from slipviz.evaluation.metrics import false_alarms_per_min

    meta = recording.meta
    what = " · ".join(f"{k} {v}" for k, v in (("object", meta.object), ("pattern", meta.pattern), ("condition", meta.condition)) if v)
    head = f"**{meta.trial_id}**" + (f" — {what}" if what else "")
    facts = ["no drop known" if drop_ns is None else f"drop at {(drop_ns - meta.start_ns) / 1e9:.2f} s ({drop_source})"]
    verdicts = []
    if label is not None and label.excluded:
        facts.insert(0, f"EXCLUDED: {label.reason or 'by a label'}")
        verdicts.append("EXCLUDED")
    for track in scores:
        alarm = np.asarray(track.alarm, bool)
        stamps = np.asarray(track.stamps_ns, np.int64)
        normal = np.ones(len(stamps), bool) if drop_ns is None else stamps < drop_ns
        verdict, short = "", "no drop"
        if drop_ns is not None:
            hits = np.flatnonzero(alarm & (stamps >= drop_ns) & (stamps <= drop_ns + ABNORMAL_WINDOW_NS))
            short = f"detected +{(stamps[hits[0]] - drop_ns) / 1e6:.0f} ms" if len(hits) else "MISSED"
            verdict = f"detected {(stamps[hits[0]] - drop_ns) / 1e6:.0f} ms after the drop, " if len(hits) else "MISSED, "
        onsets = alarm & ~np.concatenate([[False], alarm[:-1]])
        fa = int((onsets & normal).sum())
        rate = false_alarms_per_min(fa, float(normal.sum()) * TICK_NS / 1e9)
        role = {"train": " (TRAINED ON THIS TRIAL: in-sample scores, lower than on a new trial)",
                "validation": " (validation trial: it tuned the threshold)", "test": " (test trial)"}.get(track.role, "")
        facts.append(f"{track.name}{role}: {verdict}{fa} false alarm(s) before ({rate:.1f}/min)")
        short += f", {fa} false alarm{'s' * (fa != 1)}" if fa else ""
        short += " · TRAINED ON THIS TRIAL" if track.role == "train" else ""
        verdicts.append(f"{track.name}: {short}" if len(scores) > 1 else short)
    first = f"**{' | '.join(verdicts)}**\n\n" if verdicts else ""  # | between models: · is inside a verdict
    return first + head + "\n\n" + " · ".join(facts)


def _recording_name(recording: Recording) -> str:
    meta = recording.meta
    parts = [meta.trial_id] + [p for p in (meta.object, meta.pattern, meta.condition) if p]
    return " · ".join(parts)


def _log_styles(rec: rr.RecordingStream, scores: Sequence[ScoreTrack]) -> None:
    """Series names and colours, static once (they do not change over time)."""
    rec.log(E.FORCE, rr.SeriesLines(names=["fx [N]", "fy [N]", "fz [N]"], colors=FORCE_COLORS), static=True)
    rec.log(E.TORQUE, rr.SeriesLines(names=["tx [N m]", "ty [N m]", "tz [N m]"], colors=FORCE_COLORS), static=True)
    rec.log(E.WEIGHT, rr.SeriesLines(names=[LOAD_CHANGE], colors=[0x6D4C41FF]), static=True)
    rec.log(E.GRIPPER_POSITION, rr.SeriesLines(names=["hand_motor_joint [rad]"], colors=[0x1E88E5FF]), static=True)
    rec.log(E.GRIPPER_EFFORT, rr.SeriesLines(names=["effort"], colors=[0x90A4AEFF]), static=True)
    rec.log(E.GRIPPER_COMMAND, rr.SeriesPoints(names=["command [rad]"], colors=[0xFB8C00FF], markers=["diamond"], marker_sizes=[5.0]), static=True)
    rec.log(E.MIC_LEVEL, rr.SeriesLines(names=["level [dBFS]"], colors=[0x00897BFF]), static=True)
    rec.log(E.LABEL_STATE, rr.StateConfiguration(values=list(STATE_COLORS), colors=list(STATE_COLORS.values())), static=True)
    for i, track in enumerate(scores):
        color = MODEL_COLORS[i % len(MODEL_COLORS)]
        rec.log(E.detector_entity(track.name, "nap"), rr.SeriesLines(names=[track.legend], colors=[color]), static=True)
        level = f"{track.name} alarm level: {track.rule}" if track.rule else f"{track.name} threshold"
        rec.log(E.detector_entity(track.name, "threshold"),
                rr.SeriesLines(names=[level], colors=[THRESHOLD_COLOR], widths=[2.0]), static=True)
        rec.log(E.detector_entity(track.name, "alarm"),
                rr.SeriesPoints(names=[f"{track.name} alarm"], colors=[ALARM_COLOR], markers=["cross"], marker_sizes=[6.0]), static=True)
        _log_member_styles(rec, track.name, track.members)


def _log_member_styles(rec: rr.RecordingStream, model: str, members: Iterable[str]) -> None:
    """A fused model's member lanes: light, thin, one colour each (static)."""
    for j, member in enumerate(members):
        rec.log(E.detector_member_entity(model, member),
                rr.SeriesLines(names=[f"{model} {member} surprise"], colors=[MEMBER_COLORS[j % len(MEMBER_COLORS)]],
                               widths=[1.0]), static=True)


def logs_compressed(stamp_ns: int, clock: TrialClock) -> bool:
    """Whether a frame can go to Rerun compressed: at a non-negative drop_time.

    Rerun 0.41 shows no compressed image (EncodedImage, EncodedDepthImage,
    VideoStream) at negative times of a duration timeline; TrialClock.at_drop
    keeps drop_time positive from 1000 s before the drop, and only frames older
    than that are logged as decoded pixels (tests/test_viewer_headless.py checks
    every camera panel).
    """
    return stamp_ns >= clock.reference_ns


#: JPEG quality of frames the bag did not hold as JPEG (raw, PNG or scaled): what image_transport uses by default
JPEG_QUALITY = 90


def _scaled(image: np.ndarray, scale: float) -> np.ndarray:
    import cv2

    if scale == 1.0:
        return image
    h, w = image.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)


def compressed_frame(image: np.ndarray, jpeg: bytes | None, scale: float = 1.0,
                     png_depth: bytes | None = None) -> tuple[bytes, str, bool]:
    """One camera frame as Rerun takes it compressed: (bytes, media type, is depth).

    A bag's JPEG, or its 16UC1 depth PNG, passes through untouched (by far the
    cheapest); other colour frames become JPEG; other depth (float metres) a
    16-bit PNG in millimetres, 0 where there is no return (Rerun's "no depth").
    """
    import cv2

    if image.ndim == 2 and png_depth is not None and scale == 1.0:
        return png_depth, "image/png", True
    if image.ndim == 2:
        mm = np.nan_to_num(_scaled(np.asarray(image, np.float32), scale) * 1000.0, nan=0.0, posinf=0.0, neginf=0.0)
        _, png = cv2.imencode(".png", np.clip(np.rint(mm), 0, 65535).astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1])
        return png.tobytes(), "image/png", True
    if jpeg is not None and scale == 1.0:
        return jpeg, "image/jpeg", False
    bgr = np.ascontiguousarray(_scaled(image, scale)[:, :, 2::-1])
    _, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    return encoded.tobytes(), "image/jpeg", False


#: depth is drawn over one fixed range with one colour map, so a colour is one distance in every frame and trial
#: (the head camera's working range; nearer and farther pixels take the end colours) and the scale can say it
DEPTH_RANGE_M = (0.4, 3.5)
DEPTH_COLORMAP = "Viridis"  # the ramp `_colormap` draws the colour bars with


def _depth_style(meter: float, n: int | None = None) -> dict:
    """The colour map and range of depth frames in their own units (`meter` per metre): for one, or n columns."""
    lo, hi = DEPTH_RANGE_M
    style = {"colormap": DEPTH_COLORMAP, "depth_range": [lo * meter, hi * meter]}
    return style if n is None else {k: [v] * n for k, v in style.items()}


def log_depth_scale(rec, entity: str, shape: tuple[int, ...]) -> None:
    """The depth colour bar under a depth image of `shape` (its pixels), in its 2D view."""
    h, w = shape[:2]
    _log_colour_bar(rec, f"{entity}/scale", (1.05 * w, 0.9 * h), (1.05 * w, 0.1 * h))  # right of it, near at the bottom


def compressed_archetype(image: np.ndarray, jpeg: bytes | None, scale: float = 1.0, png_depth: bytes | None = None):
    """compressed_frame as one archetype to log (the live viewer logs frame by frame)."""
    blob, media_type, depth = compressed_frame(image, jpeg, scale, png_depth)
    if depth:
        return rr.EncodedDepthImage(blob=blob, media_type=media_type, meter=1000.0, **_depth_style(1000.0))
    return rr.EncodedImage(contents=blob, media_type=media_type)


def frame_pixels(frame) -> np.ndarray:
    """A frame's pixels, decoded from its kept bytes when it was read without them (images(pixels=False))."""
    import cv2

    if frame.has_pixels:
        return frame.image
    if frame.png_depth is not None:
        mm = cv2.imdecode(np.frombuffer(frame.png_depth, np.uint8), cv2.IMREAD_UNCHANGED)
        return np.where(mm > 0, mm / 1000.0, np.nan).astype(np.float32)
    return np.ascontiguousarray(cv2.imdecode(np.frombuffer(frame.jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, 2::-1])


def decoded_archetype(image: np.ndarray, scale: float = 1.0):
    """A frame as pixels: only for frames at a negative drop_time (see logs_compressed)."""
    image = _scaled(image, scale)
    if image.ndim == 2:
        return rr.DepthImage(np.nan_to_num(np.asarray(image, np.float32), nan=0.0, posinf=0.0, neginf=0.0), meter=1.0,
                             **_depth_style(1.0))
    return rr.Image(image, color_model="RGB")


def _image_columns(frames: list, clock: TrialClock, scale: float) -> list[tuple[list[int], object]]:
    """Column batches of one camera's frames: compressed from drop_time 0 on, decoded pixels before it."""
    out = []
    coded = [(f.stamp_ns, compressed_frame(f.image, f.jpeg, scale, f.png_depth)) for f in frames
             if logs_compressed(f.stamp_ns, clock)]
    raw = [replace(f, image=frame_pixels(f)) for f in frames if not logs_compressed(f.stamp_ns, clock)]
    for depth in (False, True):
        kind = [(stamp, blob, media) for stamp, (blob, media, is_depth) in coded if is_depth == depth]
        if not kind:
            continue
        stamps, blobs, media = (list(v) for v in zip(*kind))
        columns = (rr.EncodedDepthImage.columns(blob=blobs, media_type=media, meter=[1000.0] * len(blobs),
                                                **_depth_style(1000.0, len(blobs))) if depth
                   else rr.EncodedImage.columns(blob=blobs, media_type=media))
        out.append((stamps, columns))
    depth = [_scaled(f.image, scale) for f in raw if f.image.ndim == 2]
    colour = [f for f in raw if f.image.ndim == 3]
    if depth:
        # float metres, meter=1; NaN (no return) becomes 0, Rerun's "no depth"
        buffers = [np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32, copy=False) for d in depth]
        formats = [rr.components.ImageFormat(width=b.shape[1], height=b.shape[0], color_model="L", channel_datatype="F32") for b in buffers]
        out.append(([f.stamp_ns for f in raw if f.image.ndim == 2],
                    rr.DepthImage.columns(buffer=[b.reshape(-1).view(np.uint8) for b in buffers], format=formats,
                                          meter=[1.0] * len(depth), **_depth_style(1.0, len(depth)))))
    if colour:
        images = [np.ascontiguousarray(_scaled(f.image, scale)) for f in colour]
        formats = [rr.components.ImageFormat(width=i.shape[1], height=i.shape[0], color_model="RGB", channel_datatype="U8") for i in images]
        out.append(([f.stamp_ns for f in colour], rr.Image.columns(buffer=[i.reshape(-1) for i in images], format=formats)))
    return out


def _log_images(rec, recording: Recording, role: str, clock: TrialClock, summary: LogSummary, batch: int,
                scale: float = 1.0) -> None:
    entity = E.IMAGE_ENTITIES[role]
    pending: list = []
    count = 0
    last_decoded = None  # the last frame logged decoded (before drop_time 0: a trial over 1000 s before its drop)
    cleared = False  # the decoded pixels cleared where the compressed frames take over

    def flush() -> None:
        nonlocal cleared, last_decoded
        before = [f for f in pending if not logs_compressed(f.stamp_ns, clock)]
        last_decoded = before[-1] if before else last_decoded
        first_coded = next((f for f in pending if logs_compressed(f.stamp_ns, clock)), None)
        if first_coded is not None and last_decoded is not None and not cleared:
            # at drop_time 0 the decoded pixels are cleared, else they stay drawn under the compressed frames
            clock.set(rec, clock.reference_ns)
            rec.log(entity, rr.Image.cleared())
            rec.log(entity, rr.DepthImage.cleared())
            if first_coded.stamp_ns > clock.reference_ns:
                # a camera gap over drop_time 0: Rerun 0.41 draws the decoded frame before it at a fraction of
                # the panel until the next frame (measured), so that frame is logged compressed at 0
                rec.log(entity, compressed_archetype(last_decoded.image, last_decoded.jpeg, scale, last_decoded.png_depth))
            rec.reset_time()
            cleared = True
        for stamps, columns in _image_columns(pending, clock, scale):
            rec.send_columns(entity, indexes=clock.columns(np.asarray(stamps, np.int64)), columns=columns)
        pending.clear()

    stamps: list[int] = []
    shape = None
    # pixels only where they are scaled: the bag's JPEG / depth PNG bytes go to Rerun undecoded
    for frame in recording.images(role, pixels=scale != 1.0):
        if count == 0:  # the image's size for its stale marker and a depth camera's colour bar (one decode)
            shape = _scaled(frame_pixels(frame), scale).shape
            if role in E.DEPTH_ROLES:
                log_depth_scale(rec, entity, shape)
        pending.append(frame)
        stamps.append(frame.stamp_ns)
        count += 1
        if len(pending) >= batch:
            flush()
    flush()
    if shape is not None:
        _log_frame_age(rec, entity, np.asarray(stamps, np.int64), shape, clock, recording.meta.end_ns)
    summary.rows[entity] = count


#: a camera's newest frame older than this at a tick is stale: the detector's own rule (features.sync)
STALE_AFTER_NS = DEFAULT_TOLERANCE_NS
STALE_COLOR = 0xD50000FF
STALE_TEXT_COLOR = 0xFFFFFFFF  # a label takes its point's colour: white reads on the label's dark backdrop


def stale_marks(stamps_ns: np.ndarray, end_ns: int, after_ns: int = STALE_AFTER_NS,
                tick_ns: int = TICK_NS) -> list[tuple[int, float | None]]:
    """(time, frame age in s) wherever a camera's newest frame is stale, every tick from when it turns stale
    until the next frame, which gets (its time, None): the mark is cleared there."""
    marks: list[tuple[int, float | None]] = []
    stamps = np.sort(np.asarray(stamps_ns, np.int64))
    for last, following in zip(stamps, [*stamps[1:], None]):
        until = end_ns if following is None else int(following)
        t = int(last) + after_ns
        if t >= until:
            continue
        while t < until:
            marks.append((t, (t - int(last)) / 1e9))
            t += tick_ns
        if following is not None:
            marks.append((int(following), None))
    return marks


def _log_frame_age(rec, entity: str, stamps_ns: np.ndarray, shape: tuple[int, ...], clock: TrialClock,
                   end_ns: int) -> None:
    """A saved trial's stale marks on one camera (see log_stale_mark), at the times stale_marks gives."""
    for t, age in stale_marks(stamps_ns, end_ns):
        clock.set(rec, t)
        log_stale_mark(rec, entity, shape, age)
    rec.reset_time()


def log_stale_mark(rec, entity: str, shape: tuple[int, ...], age_s: float | None) -> None:
    """A red frame round a camera's image saying "stale: frame 0.4 s old" while its newest frame is older than the
    detector's tolerance (a gap in the camera looked like a live picture); `age_s` None clears it (a new frame)."""
    marker = f"{entity}/stale"
    if age_s is None:
        rec.log(marker, rr.Clear(recursive=True))
        return
    h, w = shape[:2]
    rec.log(marker, rr.Boxes2D(array=[[0, 0, w, h]], array_format=rr.Box2DFormat.XYWH, colors=[STALE_COLOR],
                               radii=[max(1.0, w / 80)]))
    # a box's label sits outside the image, where the 2D view clips it: the text rides on a point inside
    rec.log(f"{marker}/age", rr.Points2D([[w / 2, h * 0.1]], radii=[0.1], colors=[STALE_TEXT_COLOR],
                                         labels=[f"stale: frame {age_s:.1f} s old"], show_labels=True))


def _log_viewed(rec, recording, role: str, clock: TrialClock, summary: LogSummary) -> None:
    """A role's messages as the message table's `view` plots them, one column per entity."""
    stamps, payloads = recording.payloads(role)
    state, profile = ViewState(), getattr(recording, "profile", None)
    columns: dict[str, list] = {}
    for stamp, payload in zip(stamps, payloads):
        for entity, values in view(role, payload, state, profile):
            columns.setdefault(entity, []).append((int(stamp), np.asarray(values, np.float64)))
    for entity, rows in columns.items():
        _send_scalars(rec, entity, np.array([t for t, _ in rows], np.int64), np.stack([v for _, v in rows]), clock, summary)


def _send_scalars(rec, entity: str, stamps: np.ndarray, values: np.ndarray, clock: TrialClock, summary: LogSummary) -> None:
    if len(stamps) == 0:
        return
    rec.send_columns(entity, indexes=clock.columns(stamps), columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))
    summary.rows[entity] = len(stamps)


def _log_wrench(rec, recording: Recording, clock: TrialClock, summary: LogSummary) -> None:
    wrench = recording.wrench()
    _send_scalars(rec, E.FORCE, wrench.stamps_ns, wrench.values[:, :3], clock, summary)
    _send_scalars(rec, E.TORQUE, wrench.stamps_ns, wrench.values[:, 3:], clock, summary)
    _send_scalars(rec, E.WEIGHT, wrench.stamps_ns, wrench.weight_grams(), clock, summary)


def _log_weight_only(rec, recording: Recording, clock: TrialClock, summary: LogSummary) -> None:
    weight = recording.weight()  # authors' folders: a weight log, no wrench
    _send_scalars(rec, E.WEIGHT, weight.stamps_ns, weight.values, clock, summary)


def _log_gripper(rec, recording: Recording, clock: TrialClock, summary: LogSummary) -> None:
    joints = recording.joints()
    joint = getattr(getattr(recording, "profile", None), "gripper_joint", "hand_motor_joint")
    if joint in joints.names:
        position, effort = joints.joint(joint)
        for entity, values in ((E.GRIPPER_POSITION, position), (E.GRIPPER_EFFORT, effort)):
            keep = np.isfinite(values)
            _send_scalars(rec, entity, joints.stamps_ns[keep], values[keep], clock, summary)
    commands = recording.gripper_commands()
    _send_scalars(rec, E.GRIPPER_COMMAND, commands.stamps_ns, commands.values, clock, summary)


def _colormap(x: np.ndarray) -> np.ndarray:
    """Values in [0, 1] -> RGB uint8 along a viridis-like ramp (no matplotlib import at log time)."""
    anchors = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float32)
    pos = np.clip(x, 0.0, 1.0) * (len(anchors) - 1)
    lo = np.minimum(pos.astype(np.int64), len(anchors) - 2)
    frac = (pos - lo)[..., None]
    return (anchors[lo] * (1 - frac) + anchors[lo + 1] * frac).astype(np.uint8)


def mfcc_history_images(coefficients: np.ndarray, history: int = MFCC_HISTORY_TICKS) -> np.ndarray:
    """(n, 13) MFCCs -> (n, 13, history, 3) RGB images, newest column on the right, c0 at the bottom.

    Each coefficient is scaled by its own range over the trial (display only:
    c0 would otherwise swamp the rest).
    """
    n, k = coefficients.shape
    lo = coefficients.min(axis=0)
    span = np.maximum(coefficients.max(axis=0) - lo, 1e-6)
    scaled = (coefficients - lo) / span  # (n, k)
    # NaN before the first tick: drawn black, so the image fills from the right as time runs
    padded = np.concatenate([np.full((history - 1, k), np.nan, np.float32), scaled.astype(np.float32)])
    idx = np.arange(n)[:, None] + np.arange(history)[None, :]  # window i covers padded[i : i + history]
    images = padded[idx].transpose(0, 2, 1)[:, ::-1, :]  # (n, k, history), c0 at the bottom row
    rgb = _colormap(np.nan_to_num(images, nan=0.0))
    rgb[np.isnan(images)] = 0
    return np.ascontiguousarray(rgb)


def _log_audio(rec, recording: Recording, clock: TrialClock, summary: LogSummary, playback: bool, mfcc: bool) -> None:
    clip = recording.audio()
    if len(clip.samples) == 0:
        return
    if playback:
        import soundfile as sf

        buffer = io.BytesIO()
        sf.write(buffer, clip.samples, clip.rate, format="WAV", subtype="PCM_16")
        clock.set(rec, clip.start_ns)  # playback starts where the audio starts
        rec.log(E.AUDIO, rr.AssetAudio(contents=buffer.getvalue(), media_type="audio/wav"))
        summary.rows[E.AUDIO] = 1
    if mfcc:
        from slipviz.features import mfcc as mfcc_mod
        from slipviz.features.sync import grid

        end_ns = clip.start_ns + int(clip.duration_s * 1e9)
        ticks = grid(clip.start_ns + TICK_NS, end_ns)
        if len(ticks) == 0:
            return
        windows, _ = mfcc_mod.tick_windows(clip.mono(), clip.rate, clip.start_ns, ticks)
        coefficients = mfcc_mod.mfcc_windows(windows, clip.rate)
        level = 10 * np.log10(np.maximum(np.mean(windows.astype(np.float64) ** 2, axis=1), 1e-10))
        _send_scalars(rec, E.MIC_LEVEL, ticks, level, clock, summary)
        images = mfcc_history_images(coefficients)
        h, w = images.shape[1:3]
        fmt = rr.components.ImageFormat(width=w, height=h, color_model="RGB", channel_datatype="U8")
        rec.send_columns(E.MFCC, indexes=clock.columns(ticks),
                         columns=rr.Image.columns(buffer=list(images.reshape(len(images), -1)), format=[fmt] * len(images)))
        summary.rows[E.MFCC] = len(ticks)
        _log_mfcc_axes(rec, h, w)


def _log_mfcc_axes(rec, coefficients: int, history: int) -> None:
    """Axis labels drawn beside the MFCC image (a 2D view has no axes of its own): rows, time, colour scale."""
    seconds = history * TICK_NS / 1e9
    rec.log(E.MFCC_AXES, rr.Points2D(
        # in image pixels; a label is ~1.5 of them tall at a usual panel size, hence the spacing
        positions=[[-2.0, coefficients - 0.5], [-2.0, 0.5], [1.0, coefficients + 1.8], [history - 1.0, coefficients + 1.8]],
        labels=["c0", f"c{coefficients - 1}", f"-{seconds:g} s", "now"],
        radii=[0.02], colors=[0xDDDDDDFF], show_labels=True,
    ), static=True)
    # the colour scale: the ramp the image is drawn with, each coefficient's trial minimum on the left
    _log_colour_bar(rec, E.MFCC_SCALE, (0.25 * history, coefficients + 4.0), (0.75 * history, coefficients + 4.0))


#: swatches in a colour bar
COLOUR_BAR_STEPS = 12


def _log_colour_bar(rec, entity: str, start: tuple[float, float], end: tuple[float, float]) -> None:
    """A colour scale drawn in an image's 2D view (it has none of its own): the `_colormap` ramp as swatches from
    `start` (its low end) to `end`, in image pixels. Its numbers are in the view's title: a 2D view clips a label
    hanging outside the image."""
    ramp = np.linspace(0.0, 1.0, COLOUR_BAR_STEPS)[:, None]
    positions = np.asarray(start, float) + ramp * (np.asarray(end, float) - np.asarray(start, float))
    radius = 0.5 * float(np.hypot(*(positions[1] - positions[0])))
    rgba = np.concatenate([_colormap(ramp[:, 0]), np.full((len(ramp), 1), 255, np.uint8)], axis=1)
    rec.log(entity, rr.Points2D(positions=positions, radii=[radius], colors=rgba), static=True)


def _log_labels(rec, recording: Recording, clock: TrialClock, summary: LogSummary, drop_ns: int | None,
                drop_source: str, label: TrialLabel | None, events: list) -> None:
    meta = recording.meta
    if label is not None and label.excluded:
        states = [(meta.start_ns, "excluded")]
        events.append((meta.start_ns, "WARN", f"trial excluded: {label.reason or 'no reason given'}"))
    elif drop_ns is None:
        states = [(meta.start_ns, "no drop known")]
        events.append((meta.start_ns, "WARN", "no drop time known: drop_time counts from the start of the recording"))
    else:
        states = [(min(meta.start_ns, drop_ns), "holding"), (drop_ns, "slip window"), (drop_ns + ABNORMAL_WINDOW_NS, "after")]
    stamps = np.array([s for s, _ in states], np.int64)
    rec.send_columns(E.LABEL_STATE, indexes=clock.columns(stamps), columns=rr.StateChange.columns(state=[s for _, s in states]))
    summary.rows[E.LABEL_STATE] = len(states)
    if drop_ns is not None:
        # the drop as its own lane: a short mark that names its source, then a gap
        clock.set(rec, drop_ns)
        rec.log(E.LABEL_DROP, rr.StateChange(state=f"drop ({drop_source})"))
        clock.set(rec, drop_ns + TICK_NS)
        rec.log(E.LABEL_DROP, rr.StateChange.cleared())
        summary.rows[E.LABEL_DROP] = 1
        events.append((drop_ns, "INFO", f"drop at {(drop_ns - meta.start_ns) / 1e9:.3f} s from the start (source: {drop_source})"))
    if meta.gripper_open_ns is not None:
        events.append((meta.gripper_open_ns, "INFO", "gripper opened"))


def _log_scores(rec, track: ScoreTrack, clock: TrialClock, summary: LogSummary, drop_ns: int | None, events: list) -> None:
    stamps = np.asarray(track.stamps_ns, np.int64)
    nap = np.asarray(track.nap, np.float64)
    _send_scalars(rec, E.detector_entity(track.name, "nap"), stamps, nap, clock, summary)
    _send_scalars(rec, E.detector_entity(track.name, "threshold"), stamps, np.full(len(stamps), float(track.threshold)), clock, summary)
    for member, surprise in track.members.items():
        _send_scalars(rec, E.detector_member_entity(track.name, member), stamps, np.asarray(surprise, np.float64), clock, summary)
    if track.fitted_on and len(stamps):
        events.append((int(stamps[0]), "WARN", f"{track.name} was trained on this trial: its NAP here is in-sample, "
                                               "lower than on any new trial"))
    alarm = np.asarray(track.alarm, bool)  # the model's alarm policy, as the card and the online replay show it
    if alarm.any():
        _send_scalars(rec, E.detector_entity(track.name, "alarm"), stamps[alarm], nap[alarm], clock, summary)
    if drop_ns is None:
        if alarm.any():
            events.append((int(stamps[alarm][0]), "WARN", f"{track.name}: alarm (no drop known)"))
        return
    before = alarm & (stamps < drop_ns)
    after = alarm & (stamps >= drop_ns)
    if before.any():
        events.append((int(stamps[before][0]), "WARN",
                       f"{track.name}: false alarm {(drop_ns - stamps[before][0]) / 1e9:.2f} s before the drop ({int(before.sum())} alarm ticks before it)"))
    if after.any():
        i = int(np.flatnonzero(after)[0])
        t = int(stamps[i])
        through = f" (fired by {track.fired_by[i]})" if track.fired_by is not None else ""
        events.append((t, "INFO", f"{track.name}: alarm {(t - drop_ns) / 1e9 * 1000:.0f} ms after the drop{through}"))
    else:
        events.append((drop_ns, "WARN", f"{track.name}: missed: no alarm after the drop"))


def _log_events(rec, clock: TrialClock, summary: LogSummary, events: Iterable[tuple[int, str, str]]) -> None:
    ordered = sorted(events, key=lambda e: e[0])
    if not ordered:
        return
    stamps = np.array([e[0] for e in ordered], np.int64)
    rec.send_columns(E.EVENTS, indexes=clock.columns(stamps),
                     columns=rr.TextLog.columns(text=[e[2] for e in ordered], level=[e[1] for e in ordered]))
    summary.rows[E.EVENTS] = len(ordered)
