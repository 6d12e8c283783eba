"""Stream an online replay to Rerun as it plays: sensors, NAP, threshold and alarms tick by tick.

One recording stream per trial (application "slipviz", recording id = trial
id), the entity paths and the blueprint of the offline view, so a live trial
and its offline review look alike and merge in the viewer. Every message is
logged at its own stamp (`set_time` per message, on ros_time and drop_time);
scores as they are computed. Sinks: a native viewer (`spawn`) or .rrd files
(`save`: a file for one trial, a folder with one <trial_id>.rrd each and the
shared slipviz.rbl for several), written atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from slipviz.online.detector import TickScore
from slipviz.online.replay import AlarmOnset, TrialReplay
from slipviz.errors import SlipvizError
from slipviz.recordings.messages import ViewState, view
from slipviz.recordings.types import TrialLabel
from slipviz.viz import entities as E
from slipviz.viz.blueprint import review_blueprint
from slipviz.viz.output import OutputError, RerunOutput, serve_grpc, serve_web_page
from slipviz.viz.log import (
    LogSummary,
    ScoreTrack,
    TrialClock,
    _log_labels,
    _log_member_styles,
    _log_styles,
    _scaled,
    compressed_archetype,
    decoded_archetype,
    STALE_AFTER_NS,
    log_depth_scale,
    log_stale_mark,
    logs_compressed,
    send_drop_time_offset,
)
from slipviz.viz.rrdfile import commit, temp_beside
from slipviz.viz.rrdfile import new_stream, release_streams
from slipviz.viz.view import BLUEPRINT_FILE, save_blueprint


class LiveError(SlipvizError):
    pass


def live_sink(output: RerunOutput | None, record_rrd: Path | None = None, **options) -> tuple["LiveRerunSink | None", list[str]]:
    """The sink of `slipviz live`: a viewer (--spawn, --connect, --serve-web), its stream also kept as `record_rrd`,
    or the .rrd alone; and the lines to print (the web viewer's address)."""
    lines: list[str] = []
    server = None
    if output is not None and output.kind == "serve_web":
        server = new_stream("_server")  # the gRPC server lives as long as this stream (kept by the sink)
        url = serve_grpc(server, output.bind, review_blueprint(timeline=E.ROS_TIME))
        lines.append(f"web viewer: {serve_web_page(url)}")
        output = RerunOutput("connect", url=url)
    if output is None:
        if record_rrd is None:
            return None, lines
        sink = LiveRerunSink(RerunOutput("file", path=record_rrd), **options)
    else:
        sink = LiveRerunSink(output, also_save=record_rrd, **options)
    sink.server = server
    return sink, lines


class LiveRerunSink:
    """A ReplaySink (slipviz.online.replay) that logs each trial to Rerun while it plays."""

    #: the outputs a live replay can stream to
    OUTPUTS = ("file", "folder", "spawn", "connect")

    def __init__(self, output: RerunOutput, *, model_name: str = "online", images: bool = True, image_scale: float = 1.0,
                 also_save: Path | None = None):
        if output.kind not in self.OUTPUTS:
            raise LiveError(f"a live replay cannot use {output.kind}; choose --save OUT, --spawn or --connect URL")
        self.output = output
        output.start_viewer()  # --spawn / --connect: a viewer that cannot run or answer is said before the replay
        self.save = output.path
        self.model_name = E.safe_name(model_name)
        self.images = images
        self.image_scale = image_scale
        self.blueprint = review_blueprint(timeline=E.ROS_TIME)
        self.folder = output.kind == "folder"
        self.files: list[Path] = []
        self._rec: rr.RecordingStream | None = None
        self._temp: Path | None = None
        self._names_used: set[str] = set()
        self._target: Path | None = None
        self._clock: TrialClock | None = None
        self._view = ViewState()
        self._profile = None
        self._stale: tuple[str, ...] = ()
        self._trials = 0
        self.also_save = also_save  # a live viewer's stream kept as this .rrd too (`slipviz live --record`)
        self._spawned = False
        if self.folder:
            self.save.mkdir(parents=True, exist_ok=True)
            self.files.append(save_blueprint(self.blueprint, self.save / BLUEPRINT_FILE))

    # ------------------------------------------------------------ ReplaySink

    def begin(self, recording, replay: TrialReplay) -> None:
        meta = recording.meta
        rec = new_stream(meta.trial_id)
        if self.output.saves:
            self._target = self.output.target(meta.trial_id, self._names_used)
            self._temp = temp_beside(self._target)
            rec.save(self._temp, default_blueprint=None if self.folder else self.blueprint)
        elif self.also_save is not None:
            self._target = self.also_save
            self._temp = temp_beside(self._target)
            if not self._spawned or self.output.kind != "spawn":
                self._viewer = self.output.viewer_sink()
                self._spawned = True
            rec.set_sinks(self._viewer, rr.FileSink(self._temp), default_blueprint=self.blueprint)
        else:
            self.output.attach(rec, self.blueprint if self._trials == 0 else None)  # the viewer keeps it
        self._rec = rec
        self._trials += 1
        self._clock = TrialClock.at_drop(replay.drop_ns if replay.drop_ns is not None else meta.start_ns)
        self._view = ViewState()
        self._profile = getattr(recording, "profile", None)
        self._decoded: set[str] = set()  # image roles whose frames before the drop were logged decoded
        self._scaled_roles: set[str] = set()  # depth roles whose colour bar this trial has
        self._stale = ()
        self._frames: dict[str, tuple[int, tuple[int, ...], bool]] = {}  # camera -> (newest frame, shape, marked stale)
        self._members_styled = False
        self._threshold = float(replay.threshold)
        parts = [meta.trial_id] + [p for p in (meta.object, meta.pattern, meta.condition) if p]
        rec.send_recording_name(" · ".join(parts) + " (online)")
        rec.send_recording_start_time_nanos(int(meta.start_ns))
        send_drop_time_offset(rec)
        _log_styles(rec, [ScoreTrack(self.model_name, np.zeros(0, np.int64), np.zeros(0), replay.threshold,
                                     role=replay.role, rule=replay.rule, score_name=replay.score_name)])
        label = None
        if replay.excluded or replay.drop_source in ("manual",):
            label = TrialLabel(meta.trial_id, drop_ns=replay.drop_ns, excluded=replay.excluded, source=replay.drop_source)
        events: list[tuple[int, str, str]] = []
        _log_labels(rec, recording, self._clock, LogSummary(meta.trial_id, replay.drop_ns), replay.drop_ns,
                    replay.drop_source, label, events)
        for stamp, level, text in events:
            self._event(stamp, level, text)

    def message(self, role: str, stamp_ns: int, data: Any, jpeg: bytes | None) -> None:
        rec, clock = self._rec, self._clock
        clock.set(rec, stamp_ns)
        if role in E.IMAGE_ENTITIES:
            if not self.images:
                return
            entity = E.IMAGE_ENTITIES[role]
            known = self._frames.get(role)
            shape = known[1] if known else _scaled(np.asarray(data), self.image_scale).shape  # one resize per camera
            if role in E.DEPTH_ROLES and role not in self._scaled_roles:  # its colour bar, once per trial
                self._scaled_roles.add(role)
                log_depth_scale(rec, entity, shape)
            if known and known[2]:
                log_stale_mark(rec, entity, shape, None)  # fresh again
            self._frames[role] = (stamp_ns, shape, False)
            if logs_compressed(stamp_ns, clock):  # compressed, as a saved review holds it (log.compressed_frame)
                if role in self._decoded:  # pixels were logged before drop_time 0: cleared where compressed ones take over
                    self._decoded.discard(role)
                    rec.log(entity, rr.Image.cleared())
                    rec.log(entity, rr.DepthImage.cleared())
                rec.log(entity, compressed_archetype(np.asarray(data), jpeg, self.image_scale))
            else:  # over 1000 s before the drop: decoded (Rerun 0.41 shows no compressed frame at a negative time)
                self._decoded.add(role)
                rec.log(entity, decoded_archetype(np.asarray(data), self.image_scale))
        else:  # every other kind plots what the message table says of it
            for entity, values in view(role, data, self._view, self._profile):
                rec.log(entity, rr.Scalars(values))

    def tick(self, tick: TickScore) -> None:
        rec = self._rec
        self._clock.set(rec, tick.stamp_ns)
        rec.log(E.detector_entity(self.model_name, "nap"), rr.Scalars([tick.score]))
        if tick.members and not self._members_styled:  # a fused model: which sensor fired
            _log_member_styles(rec, self.model_name, tick.members)
            self._members_styled = True
        for member, surprise in tick.members.items():
            rec.log(E.detector_member_entity(self.model_name, member), rr.Scalars([surprise]))
        rec.log(E.detector_entity(self.model_name, "threshold"), rr.Scalars([self._threshold]))
        if tick.alarm:
            rec.log(E.detector_entity(self.model_name, "alarm"), rr.Scalars([tick.score]))
        for role, (newest, shape, _) in self._frames.items():  # a silent camera is marked on its image, as saved
            if tick.stamp_ns - newest >= STALE_AFTER_NS:
                log_stale_mark(rec, E.IMAGE_ENTITIES[role], shape, (tick.stamp_ns - newest) / 1e9)
                self._frames[role] = (newest, shape, True)
        stale = tuple(m for m, s in tick.stale.items() if s)
        if stale != self._stale:  # log changes only: a stalled camera is one line, not one per tick
            text = f"stale: {', '.join(stale)}" if stale else "all modalities fresh again"
            self._event(tick.stamp_ns, "WARN" if stale else "INFO", text)
            self._stale = stale

    def alarm(self, onset: AlarmOnset) -> None:
        if onset.after_drop_s is None:
            text = f"{self.model_name}: alarm (no drop known)"
        elif onset.after_drop_s >= 0:
            text = f"{self.model_name}: alarm {onset.after_drop_s * 1000:.0f} ms after the drop"
        else:
            text = f"{self.model_name}: false alarm {-onset.after_drop_s:.2f} s before the drop"
        self._event(onset.stamp_ns, "WARN" if onset.after_drop_s is None or onset.after_drop_s < 0 else "INFO", text)

    def end(self, replay: TrialReplay) -> None:
        rec = self._rec
        lat = replay.latency
        stamp = int(replay.ticks[-1].stamp_ns) if replay.ticks else int(replay.meta.end_ns)
        self._event(stamp, "INFO", f"online latency median {lat['median_ms']:.2f} ms, p99 {lat['p99_ms']:.2f} ms, "
                                   f"max {lat['max_ms']:.2f} ms over {lat['count']} ticks")
        try:
            if self.output.saves:
                rec.flush()
                rec.disconnect()
            else:
                self.output.finish(rec)  # within seconds, or one line saying the viewer is gone
            if self._temp is not None:
                commit(self._temp, self._target)
                self.files.append(self._target)
        finally:
            self._rec = None
            self._temp = None
            del rec
            release_streams()

    def abort(self) -> None:
        """Drop a trial that failed part-way: its temp file is removed."""
        if self._rec is not None:
            if self.output.saves:
                self._rec.disconnect()
            else:  # a live viewer may be the reason it failed: never wait on it
                try:
                    self.output.finish(self._rec)
                except OutputError:
                    pass
            self._rec = None
        if self._temp is not None:
            self._temp.unlink(missing_ok=True)
            self._temp = None

    # ------------------------------------------------------------ helpers

    def _event(self, stamp_ns: int, level: str, text: str) -> None:
        self._clock.set(self._rec, stamp_ns)
        self._rec.log(E.EVENTS, rr.TextLog(text, level=level))
