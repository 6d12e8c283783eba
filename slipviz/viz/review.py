"""The labelling loop: scrub the viewer's time cursor to the drop, press a key, the label is stored.

Keys: d = drop at the cursor, x = exclude (asks for a reason), n / p = next /
previous trial, u = undo the latest change of the store, q = quit.

Each trial is logged to the viewer like `slipviz view` does (same
application and recording id, its stored label applied), with the cursor
parked on the current drop. On `d` the loop reads the cursor through
rerun.experimental.ViewerClient (polling `get_state`: the cursor on
`ros_time` is the stamp itself, on `drop_time` it is converted with the
trial's logging reference), stores it through LabelStore as a "manual"
label, and re-logs the label lanes into the same recording at once, so the
viewer shows the new label (see slipviz.viz.sidecar for how a lane is
replaced rather than added to).

Without viewer control (no Vulkan, the viewer does not start, or asked
for) the loop says so in one line and asks for the drop time as seconds
from the start instead.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator, Mapping, Protocol, Sequence, TextIO

import rerun as rr

from slipviz.errors import SlipvizError
from slipviz.recordings.types import Recording, TrialMeta, stamp_at
from slipviz.viz import entities as E
from slipviz.viz.log import TrialClock, log_recording
from slipviz.viz.sidecar import LaneLabel, label_event, lane_points, log_events, log_label_lanes
from slipviz.viz.rrdfile import APPLICATION_ID, new_stream, release_streams
from slipviz.viz.view import load_detectors, score_tracks

KEY_HELP = "d drop at cursor · x exclude · n next · p previous · u undo · q quit"
#: without a viewer there is no cursor: d asks for the time
TYPED_KEY_HELP = "d then type the drop time · x exclude · n next · p previous · u undo · q quit"
WAIT_FOR_VIEWER_S = 15.0


class ReviewError(SlipvizError):
    """Review input that cannot be used (no recordings, bad viewer URL)."""


# ---------------------------------------------------------------- keys


class KeySource(Protocol):
    """Where the loop's commands come from: `key` for one command, `line` for free text; None = end of input."""

    def key(self, prompt: str) -> str | None: ...

    def line(self, prompt: str) -> str | None: ...


class ScriptedKeys:
    """Keys and answers from an iterable (tests, scripts); each item is one key or one line."""

    def __init__(self, items: Iterable[str]):
        self._items: Iterator[str] = iter(items)

    def key(self, prompt: str) -> str | None:
        return next(self._items, None)

    def line(self, prompt: str) -> str | None:
        return next(self._items, None)


class TerminalKeys:
    """A single keypress from a terminal (cbreak mode); whole lines from a pipe or file."""

    def __init__(self, stream: TextIO | None = None, echo: TextIO | None = None):
        self.stream = stream or sys.stdin
        self.echo = echo or sys.stderr

    def _is_tty(self) -> bool:
        try:
            return self.stream.isatty()
        except (AttributeError, ValueError):
            return False

    def key(self, prompt: str) -> str | None:
        self.echo.write(prompt)
        self.echo.flush()
        if not self._is_tty():
            return self._readline()
        import termios
        import tty

        fd = self.stream.fileno()
        saved = termios.tcgetattr(fd)
        try:
            # one key, no Enter; Ctrl-C still interrupts. TCSANOW: TCSAFLUSH (the default) drops keys typed early
            tty.setcbreak(fd, termios.TCSANOW)
            char = self.stream.read(1)
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)
        self.echo.write(char + "\n")
        return char or None

    def line(self, prompt: str) -> str | None:
        self.echo.write(prompt)
        self.echo.flush()
        return self._readline()

    def _readline(self) -> str | None:
        text = self.stream.readline()
        return None if text == "" else text.strip()


def as_key_source(keys: KeySource | Iterable[str] | None) -> KeySource:
    if keys is None:
        return TerminalKeys()
    if hasattr(keys, "key") and hasattr(keys, "line"):
        return keys  # type: ignore[return-value]
    return ScriptedKeys(keys)  # type: ignore[arg-type]


# ---------------------------------------------------------------- trials


@dataclass
class ReviewTrial:
    """A trial of the session: where it lives, what the viewer holds of it."""

    path: Path
    meta: TrialMeta | None = None
    reference_ns: int | None = None  # drop_time = ros_time - reference_ns, as logged
    lane_stamps: dict[str, set[int]] = field(default_factory=dict)  # every stamp a lane was written at
    shown: bool = False

    @property
    def trial_id(self) -> str:
        return self.meta.trial_id if self.meta is not None else self.path.name


# ---------------------------------------------------------------- viewer control


class Cursor(Protocol):
    """Shows trials and tells the drop stamp the engineer points at."""

    description: str

    def show(self, trial: ReviewTrial, recording: Recording | None, lanes: LaneLabel | None) -> None: ...

    def drop_stamp(self, trial: ReviewTrial, keys: KeySource) -> int | None: ...

    def update_lanes(self, trial: ReviewTrial, lanes: LaneLabel, who: str) -> None: ...

    def close(self) -> None: ...


class ViewerCursor:
    """A real Rerun viewer driven through ViewerClient; each trial is streamed into it once."""

    def __init__(self, client, *, owned: bool = False, detectors=(), images: bool = True, audio: bool = True):
        self.client = client
        self.owned = owned  # spawned here: quit it on close
        self.detectors = list(detectors)
        self.images, self.audio = images, audio
        self._streams: dict[str, rr.RecordingStream] = {}
        self._blueprint_sent = False
        self.description = f"viewer at {client.url}"

    @classmethod
    def spawn(cls, *, headless: bool = False, port: int = 9876, **kwargs) -> "ViewerCursor":
        from slipviz.viz.viewer import ViewerUnavailable, headless_env, viewer_temp_dir, vulkan_available

        ok, why = vulkan_available()
        if not ok:
            raise ViewerUnavailable(why)
        if not headless and sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("WAYLAND_SOCKET")):
            # the viewer would fail only after a 5 s wait for its port
            raise ViewerUnavailable("no display (DISPLAY / WAYLAND_DISPLAY unset); use --connect URL for a viewer elsewhere")
        headless_env()
        from rerun.experimental import ViewerClient

        try:
            with viewer_temp_dir(headless):
                client = ViewerClient.spawn(headless=headless, port=port, hide_welcome_screen=True)
        except Exception as exc:  # no display, port taken, binary missing: all mean "no viewer control"
            raise ViewerUnavailable(f"the viewer did not start ({type(exc).__name__}: {exc})") from None
        return cls(client, owned=True, **kwargs)

    @classmethod
    def connect(cls, url: str, **kwargs) -> "ViewerCursor":
        from slipviz.viz.viewer import ViewerUnavailable
        from rerun.experimental import ViewerClient

        try:
            client = ViewerClient.connect(url)
            client.get_state()
        except Exception as exc:
            raise ViewerUnavailable(f"no viewer answers at {url} ({type(exc).__name__})") from None
        return cls(client, **kwargs)

    # -- the recording of a trial in the viewer
    def _store_id(self, trial: ReviewTrial) -> str:
        return f"Recording:{APPLICATION_ID}:{trial.trial_id}"

    def _recording_state(self, trial: ReviewTrial):
        for recording in self.client.get_state().recordings:
            if recording.store_id == self._store_id(trial):
                return recording
        return None

    def _wait_until_loaded(self, trial: ReviewTrial) -> None:
        deadline = time.monotonic() + WAIT_FOR_VIEWER_S
        while time.monotonic() < deadline:
            state = self._recording_state(trial)
            if state is not None and any(t.name == E.ROS_TIME and t.end is not None for t in state.timelines):
                return
            time.sleep(0.1)
        raise ReviewError(f"{trial.path}: the viewer did not receive trial {trial.trial_id} within {WAIT_FOR_VIEWER_S:.0f} s; "
                          "check that the viewer is still running")

    def _stream(self, trial: ReviewTrial) -> rr.RecordingStream:
        rec = self._streams.get(trial.trial_id)
        if rec is None:
            from slipviz.viz.blueprint import review_blueprint

            rec = new_stream(trial.trial_id)
            # the viewer keeps the application's blueprint: send it with the first trial only
            blueprint = None if self._blueprint_sent else review_blueprint(timeline=E.ROS_TIME, audio=self.audio)
            rec.connect_grpc(self.client.url, default_blueprint=blueprint)
            self._blueprint_sent = True
            self._streams[trial.trial_id] = rec
        return rec

    def show(self, trial: ReviewTrial, recording: Recording | None, lanes: LaneLabel | None) -> None:
        if not trial.shown and recording is not None:
            rec = self._stream(trial)
            tracks = score_tracks(recording, self.detectors, None)
            log_recording(rec, recording, scores=tracks, label=_trial_label(lanes, trial.trial_id),
                          images=self.images, audio=self.audio)
            self._flush(rec)
            self._wait_until_loaded(trial)
        state = self._recording_state(trial)
        if state is None:
            return
        if trial.shown and state.location:
            try:
                self.client.set_location(state.location)
            except Exception:  # an old viewer without locations: setting the time below still selects it
                pass
        if not trial.shown:
            # park the cursor on the current drop (or the start): a cursor is always there to move
            park = lanes.drop_ns if lanes is not None and lanes.drop_ns is not None else trial.meta.start_ns
            self.client.set_time(E.ROS_TIME, timestamp=_datetime64(park), play_state="paused", recording=state.store_id)
        trial.shown = True

    def drop_stamp(self, trial: ReviewTrial, keys: KeySource) -> int | None:
        state = self._recording_state(trial)
        if state is None or state.current_time is None:
            raise ReviewError(f"trial {trial.trial_id}: the viewer has no time cursor on it; click the time panel first")
        if state.current_timeline == E.ROS_TIME:
            return int(state.current_time)
        if state.current_timeline == E.DROP_TIME and trial.reference_ns is not None:
            return int(trial.reference_ns + state.current_time)
        raise ReviewError(f"trial {trial.trial_id}: the cursor is on timeline {state.current_timeline!r}; "
                          f"pick {E.ROS_TIME} or {E.DROP_TIME} in the time panel")

    def update_lanes(self, trial: ReviewTrial, lanes: LaneLabel, who: str) -> None:
        rec = self._stream(trial)
        clock = TrialClock(trial.reference_ns)
        written = log_label_lanes(rec, clock, lanes, overwrite=trial.lane_stamps)
        for entity, stamps in written.items():
            trial.lane_stamps.setdefault(entity, set()).update(stamps)
        log_events(rec, clock, [label_event(lanes, who)])
        self._flush(rec)

    def _flush(self, rec: rr.RecordingStream) -> None:
        """Into the viewer within seconds, or one line saying it is gone (rerun's flush raises or waits otherwise)."""
        from slipviz.viz.output import VIEWER_TIMEOUT_S, bounded

        bounded(lambda: rec.flush(timeout_sec=VIEWER_TIMEOUT_S), VIEWER_TIMEOUT_S + 1.0, self.description)

    def close(self) -> None:
        from slipviz.viz.output import FINISH_TIMEOUT_S, OutputError, bounded

        for rec in self._streams.values():
            try:  # the store is saved already: a viewer that went away is no reason to wait or fail here
                bounded(lambda: (rec.flush(timeout_sec=FINISH_TIMEOUT_S), rec.disconnect()), FINISH_TIMEOUT_S,
                        self.description)
            except OutputError:
                break
        self._streams.clear()
        release_streams()
        if self.owned:
            try:
                self.client.quit()
            except Exception:  # already gone
                pass


class PromptCursor:
    """No viewer: the drop time is typed in, in seconds from the start."""

    description = "no viewer"

    def show(self, trial: ReviewTrial, recording: Recording | None, lanes: LaneLabel | None) -> None:
        trial.shown = True

    def drop_stamp(self, trial: ReviewTrial, keys: KeySource) -> int | None:
        text = keys.line("drop time in seconds from the start: ")
        if text is None or not text.strip():
            return None
        try:
            seconds = float(text)
        except ValueError:
            raise ReviewError(f"trial {trial.trial_id}: {text!r} is not a number; type seconds from the start, e.g. 5.23") from None
        if not math.isfinite(seconds):
            raise ReviewError(f"trial {trial.trial_id}: {text!r} is not a time; type seconds from the start, e.g. 5.23")
        return stamp_at(trial.meta.start_ns, seconds)

    def update_lanes(self, trial: ReviewTrial, lanes: LaneLabel, who: str) -> None:
        pass

    def close(self) -> None:
        pass


def _datetime64(stamp_ns: int):
    import numpy as np

    return np.datetime64(int(stamp_ns), "ns")


def _trial_label(lanes: LaneLabel | None, trial_id: str):
    from slipviz.recordings.types import TrialLabel

    if lanes is None:
        return None
    return TrialLabel(trial_id, drop_ns=lanes.drop_ns, excluded=lanes.excluded, reason=lanes.reason, source=lanes.source)


# ---------------------------------------------------------------- the loop


@dataclass
class ReviewAction:
    key: str
    trial_id: str
    text: str  # what happened, one line


@dataclass
class ReviewResult:
    actions: list[ReviewAction] = field(default_factory=list)
    viewer: str = ""  # how the cursor was read

    @property
    def changes(self) -> int:
        return sum(1 for a in self.actions if a.key in "dxu" and not a.text.startswith("not "))


def open_cursor(viewer, *, detectors=(), images: bool = True, audio: bool = True,
                say: Callable[[str], None] = print) -> Cursor:
    """"spawn", "headless", a rerun+http URL, a ViewerClient, a Cursor, or None / "none" for typed times."""
    from slipviz.viz.viewer import ViewerUnavailable

    if viewer is None or viewer == "none":
        return PromptCursor()
    if hasattr(viewer, "drop_stamp"):
        return viewer
    options = dict(detectors=detectors, images=images, audio=audio)
    try:
        if viewer in ("spawn", "headless"):
            return ViewerCursor.spawn(headless=viewer == "headless", **options)
        if isinstance(viewer, str):
            if not viewer.startswith(("rerun://", "rerun+http://", "rerun+https://")):
                raise ReviewError(f"viewer URL {viewer!r} is not a rerun+http://HOST:PORT/proxy URL; "
                                  "give the URL the viewer prints, e.g. rerun+http://127.0.0.1:9876/proxy")
            return ViewerCursor.connect(viewer, **options)
        return ViewerCursor(viewer, **options)  # a ViewerClient
    except ViewerUnavailable as exc:
        say(f"no viewer control ({exc}); press d and type each drop time in seconds from the start instead")
        return PromptCursor()


def review(
    paths: Sequence[Path | str],
    store,
    *,
    key_source: KeySource | Iterable[str] | None = None,
    viewer=None,
    models: Sequence[Path | str] = (),
    images: bool = True,
    audio: bool = True,
    say: Callable[[str], None] = print,
    open_recording: Callable[[Path], Recording] | None = None,
    profile=None,
    notes: Mapping[str, str] | None = None,
) -> ReviewResult:
    """Review the trials under `paths` one by one, writing labels to `store` (a LabelStore or its path).

    `viewer`: see open_cursor. `key_source`: a KeySource or an iterable of
    keys and answers (default: the terminal). `notes`: trial id -> why it is
    reviewed (a triage queue's findings), said with the trial.
    """
    from slipviz.labels.store import LabelStore
    from slipviz.recordings.source import find_recordings
    from slipviz.recordings.source import open_recording as default_open

    labels = store if isinstance(store, LabelStore) else LabelStore(store)
    found = find_recordings(paths)
    if not found:
        raise ReviewError(f"no recording found under {', '.join(str(p) for p in paths)}; pass bags or trial folders")
    opener = open_recording or ((lambda path: default_open(path, profile)) if profile is not None else default_open)
    detectors = load_detectors(models)
    keys = as_key_source(key_source)
    trials = [ReviewTrial(Path(p)) for p in found]
    cursor = open_cursor(viewer, detectors=detectors, images=images, audio=audio, say=say)
    result = ReviewResult(viewer=cursor.description)
    key_help = TYPED_KEY_HELP if isinstance(cursor, PromptCursor) else KEY_HELP

    def lanes_of(trial: ReviewTrial) -> LaneLabel:
        record = labels.get(trial.trial_id)
        label = None
        if record is not None and (record.has_drop or record.excluded):
            label = record.to_label(trial.meta.start_ns)
        return LaneLabel.of(trial.meta.start_ns, label, trial.meta.drop_ns, trial.meta.drop_source)

    def show(index: int) -> None:
        trial = trials[index]
        recording = None
        if not trial.shown:
            recording = opener(trial.path)
        try:
            if trial.meta is None:
                trial.meta = recording.meta
            lanes = lanes_of(trial)
            if trial.reference_ns is None:
                trial.reference_ns = TrialClock.at_drop(lanes.drop_ns if lanes.drop_ns is not None
                                                        else trial.meta.start_ns).reference_ns
                trial.lane_stamps = {entity: {t for t, _ in points} for entity, points in lane_points(lanes).items()}
            cursor.show(trial, recording, lanes)
        finally:
            close = getattr(recording, "close", None)
            if close is not None:
                close()
        note = (notes or {}).get(trial.trial_id)
        say(f"trial {index + 1}/{len(trials)} {trial.trial_id}: {_describe(lanes)}"
            + (f" (triage: {note})" if note else "") + f"   [{key_help}]")

    def record(key: str, trial: ReviewTrial, text: str) -> None:
        result.actions.append(ReviewAction(key, trial.trial_id, text))
        say(f"{trial.trial_id}: {text}")

    index = 0
    try:
        show(index)
        while True:
            trial = trials[index]
            pressed = keys.key("> ")
            if pressed is None:
                break
            key = pressed.strip().lower()[:1]
            try:
                if key == "q":
                    break
                if key == "d":
                    stamp = cursor.drop_stamp(trial, keys)
                    if stamp is None:
                        record("d", trial, "not labelled: no time given")
                        continue
                    meta = trial.meta
                    if not meta.start_ns <= stamp <= max(meta.end_ns, meta.start_ns):
                        raise ReviewError(
                            f"trial {trial.trial_id}: the cursor at {(stamp - meta.start_ns) / 1e9:.3f} s is outside the trial "
                            f"(0 .. {(meta.end_ns - meta.start_ns) / 1e9:.3f} s); move it onto the drop")
                    change = labels.set_drop(trial.trial_id, stamp_ns=stamp, meta=meta, source="manual")
                    lanes = lanes_of(trial)
                    cursor.update_lanes(trial, lanes, labels.user)
                    record("d", trial, _describe(lanes) + ("" if change else " (unchanged)"))
                elif key == "x":
                    reason = keys.line("reason for excluding it: ")
                    if not reason or not reason.strip():
                        record("x", trial, "not excluded: no reason given")
                        continue
                    labels.exclude(trial.trial_id, reason)
                    lanes = lanes_of(trial)
                    cursor.update_lanes(trial, lanes, labels.user)
                    record("x", trial, _describe(lanes))
                elif key == "u":
                    changes = labels.undo()
                    for change in changes:
                        for other in trials:
                            if other.trial_id == change.trial_id and other.shown:
                                cursor.update_lanes(other, lanes_of(other), labels.user)
                    touched = ", ".join(sorted({c.trial_id for c in changes}))
                    record("u", trial, f"undid change {', '.join(str(c.undoes) for c in changes)} ({touched})")
                elif key in ("n", "p"):
                    step = 1 if key == "n" else -1
                    if not 0 <= index + step < len(trials):
                        say("no " + ("next" if step > 0 else "previous") + " trial" + ("; q quits" if step > 0 else ""))
                        continue
                    index += step
                    show(index)
                elif key.isdigit() and isinstance(cursor, PromptCursor):
                    say(f"press d first, then type the drop time: {key_help}")
                elif key:
                    say(f"unknown key {key!r}: {key_help}")
            except SlipvizError as exc:  # one line, then the loop goes on
                say(f"error: {exc}")
    finally:
        cursor.close()
    return result


def _describe(lanes: LaneLabel) -> str:
    if lanes.excluded:
        return f"excluded ({lanes.reason})"
    if lanes.drop_ns is None:
        return "no drop known"
    return f"drop at {(lanes.drop_ns - lanes.start_ns) / 1e9:.3f} s ({lanes.source})"
