"""Review trials in Rerun: each trial its own recording of the application "slipviz".

Sinks: `save` writes .rrd files (one trial: the given file, blueprint embedded,
and with --compare the overlay as X.compare.rrd beside X.rrd;
several trials: a folder with one <trial_id>.rrd each plus slipviz.rbl, the
shared blueprint; open them together with `rerun DIR/*.rrd DIR/slipviz.rbl`),
`spawn` streams to a native viewer, `serve_web` serves a web viewer. Each
recording stream is flushed and disconnected after its trial, and the trial
closed, so memory stays flat over hundreds of trials.

`compare=True` adds one more recording, "compare" (application
"slipviz-compare", so it keeps its own layout), in which every trial's
weight, NAP scores and label lanes are overlaid on the `drop_time` timeline.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Mapping, Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from slipviz.engine import one_thread
from slipviz.errors import RecordingError, SlipvizError, warn
from slipviz.recordings.profile import HSR, TopicProfile
from slipviz.recordings.types import Recording, TrialLabel, effective_drop
from slipviz.viz import entities as E
from slipviz.viz.rrdfile import APPLICATION_ID, commit, new_stream, release_streams, saved_stream, temp_beside
from slipviz.viz.blueprint import COMPARE_KEY, compare_blueprint, review_blueprint
from slipviz.viz.output import GRPC_PORT, WEB_PORT, RerunOutput, serve_grpc, serve_web_page  # noqa: F401  WEB_PORT: re-exported
if TYPE_CHECKING:  # the model layer (torch) is imported only when a model is given
    from slipviz.model.contract import FrameDetector
from slipviz.viz.log import (ABNORMAL_WINDOW_NS, STATE_COLORS, THRESHOLD_COLOR, TRIAL_COLOR_NAMES, TRIAL_COLORS, LogSummary, ScoreTrack,
                             TrialClock, log_recording, send_drop_time_offset)

COMPARE_RECORDING_ID = "compare"
#: blueprints belong to an application: the comparison has its own layout, so its own application id
COMPARE_APPLICATION_ID = "slipviz-compare"
BLUEPRINT_FILE = "slipviz.rbl"  # a folder of saved trials shares one blueprint file


class ViewError(SlipvizError):
    """A view request that cannot be carried out (bad output path, no trial)."""


@dataclass(frozen=True)
class NamedDetector:
    name: str
    detector: FrameDetector


@dataclass
class ViewResult:
    summaries: list[LogSummary] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    url: str | None = None
    web_url: str | None = None  # --serve-web: the page to open in a browser
    skipped: list[str] = field(default_factory=list)  # trials that could not be opened, one line each
    server: rr.RecordingStream | None = None  # --serve-web: the stream that owns the gRPC server


# ---------------------------------------------------------------- inputs


def load_detectors(paths: Sequence[Path | str]) -> list[NamedDetector]:
    """Models by path; each named after its file (made unique when two share a stem)."""
    from slipviz.model.contract import load_model

    out: list[NamedDetector] = []
    used: set[str] = set()
    for path in paths:
        path = Path(path)
        name = E.safe_name(path.stem)
        k = 2
        while name in used:
            name, k = f"{E.safe_name(path.stem)}_{k}", k + 1
        used.add(name)
        out.append(NamedDetector(name, load_model(path)))
    return out


def load_labels(path: Path | str | None):
    """Label records by trial id (empty without a store)."""
    if path is None:
        return {}
    from slipviz.labels.store import LabelStore

    return LabelStore.existing(path).all()


def label_for(records: Mapping[str, object], recording: Recording) -> TrialLabel | None:
    record = records.get(recording.meta.trial_id)
    if record is None or not (record.has_drop or record.excluded):
        return None
    return record.to_label(recording.meta.start_ns)


def score_tracks(recording: Recording, detectors: Sequence[NamedDetector], label: TrialLabel | None = None) -> list[ScoreTrack]:
    """NAP scores of each detector over the whole trial (not cropped at drop + 0.5 s, excluded trials too).

    A fused model's track also holds each member's calibrated surprise (lanes under /detector/<model>/members).
    """
    if not detectors:
        return []
    from slipviz.features.dataset import assemble
    from slipviz.features.extract import extract_trial
    from slipviz.evaluation.split import trial_role
    from slipviz.model.fusion import firing_member

    trial = extract_trial(recording)
    # no drop: assemble keeps every tick instead of cropping after the slip window
    trial = replace(trial, meta=replace(trial.meta, drop_ns=None))
    tracks = []
    for named in detectors:
        det = named.detector
        try:
            table = assemble([trial], None, det.modalities, ft_mode=det.ft_mode)
        except SlipvizError as exc:
            warn(recording.meta.source, f"model {named.name} cannot score this trial ({exc})", "its NAP lane is left out")
            continue
        with one_thread():  # the scores `train` and `score` give these rows, so the same alarms
            nap = np.asarray(det.score_samples(table.features, trial_id=table.trial_id), np.float64)
        policy = det.alarm_policy_  # the model's alarm rule, as online
        members = det.member_surprises(table.features, table.trial_id) if det.has_members else {}
        fired_by = firing_member(det.rule_, members, det.novelty_share).tolist() if members else None
        # the line drawn is the level the stored policy raises alarms over, not the plain quantile threshold
        tracks.append(ScoreTrack(named.name, table.stamp_ns, nap, det.alarm_level_,
                                 None if policy is None else policy.alarms(nap), members,
                                 role=trial_role(det.training_context_, recording.meta.trial_id),
                                 score_name=det.score_name, fired_by=fired_by,
                                 rule="" if policy is None else policy.describe()))
    return tracks


# ---------------------------------------------------------------- sinks




def save_blueprint(blueprint: rrb.Blueprint, path: Path) -> Path:
    """The blueprint alone as an .rbl file (atomically); it applies to every recording of the application."""
    temp = temp_beside(path)
    try:
        blueprint.save(APPLICATION_ID, temp)
        commit(temp, path)
    except BaseException:
        temp.unlink(missing_ok=True)
        raise
    return path




def save_trial(recording: Recording, path: Path | str, *, scores: Sequence[ScoreTrack] = (), label: TrialLabel | None = None,
               blueprint: rrb.Blueprint | None = None, embed_blueprint: bool = True, **log_options) -> LogSummary:
    """Write one trial to an .rrd file atomically (temp file in the same folder, fsync, rename).

    `embed_blueprint=False` leaves the blueprint out: many trials then share one
    .rbl file (see save_blueprint), because every embedded blueprint costs
    rerun 0.41 about 1.3 MiB of memory that is never given back.
    """
    blueprint = (blueprint or review_blueprint(models=[t.name for t in scores], rules=[t.rule for t in scores],
                                               members=[list(t.members) for t in scores])
                 ) if embed_blueprint else None
    with saved_stream(path, recording.meta.trial_id, blueprint=blueprint) as rec:
        summary = log_recording(rec, recording, scores=scores, label=label, **log_options)
    return summary


def member_names(detector) -> list[str]:
    """A fused or hybrid model's members in the order their lanes are logged (none for other models)."""
    return list(getattr(detector, "detectors_", {})) if detector.has_members else []


# ---------------------------------------------------------------- compare


def log_comparison(rec: rr.RecordingStream, recordings: Sequence[tuple[Recording, TrialLabel | None, Sequence[ScoreTrack]]]) -> None:
    """Every trial's weight, NAP and label lane overlaid on drop_time (one recording).

    A trial keeps one colour in every panel (its name is the legend), and each
    model's threshold is drawn across the NAP panel.
    """
    span: list[float] = []  # drop_time seconds every trial covers, for the threshold lines
    thresholds: dict[str, float] = {}
    key: list[str] = []  # the colour key beside the plots, one line per trial
    for index, (recording, label, tracks) in enumerate(recordings):
        tid = E.safe_name(recording.meta.trial_id)
        drop_ns, _ = effective_drop(recording.meta, label)
        if drop_ns is None:
            continue  # nothing to line up on
        clock = TrialClock.at_drop(drop_ns)
        style = rr.SeriesLines(names=[recording.meta.trial_id], colors=[TRIAL_COLORS[index % len(TRIAL_COLORS)]])
        key.append(f"- **{TRIAL_COLOR_NAMES[index % len(TRIAL_COLOR_NAMES)]}**: {recording.meta.trial_id}")
        span += [(recording.meta.start_ns - clock.reference_ns) / 1e9, (recording.meta.end_ns - clock.reference_ns) / 1e9]

        def send(entity: str, stamps: np.ndarray, values: np.ndarray) -> None:
            if len(stamps):
                rec.log(entity, style, static=True)
                rec.send_columns(entity, indexes=clock.columns(stamps)[1:], columns=rr.Scalars.columns(scalars=values))

        if recording.has("wrench") or hasattr(recording, "weight"):
            try:
                weight = recording.weight()
                send(f"/compare/weight/{tid}", weight.stamps_ns, weight.values)
            except (SlipvizError, KeyError):
                pass
        for track in tracks:
            send(f"/compare/nap/{E.safe_name(track.name)}/{tid}", np.asarray(track.stamps_ns), np.asarray(track.nap))
            thresholds.setdefault(track.name, float(track.threshold))
        state = "excluded" if label is not None and label.excluded else None
        stamps = np.array([recording.meta.start_ns, drop_ns, drop_ns + ABNORMAL_WINDOW_NS], np.int64)
        states = [state or "holding", state or "slip window", state or "after"]
        rec.send_columns(f"/compare/labels/{tid}", indexes=clock.columns(stamps)[1:], columns=rr.StateChange.columns(state=states))
        rec.log(f"/compare/labels/{tid}", rr.StateConfiguration(values=list(STATE_COLORS), colors=list(STATE_COLORS.values())), static=True)
    rec.log(COMPARE_KEY, rr.TextDocument("\n".join(key) or "no trial with a drop", media_type=rr.MediaType.MARKDOWN),
            static=True)
    if span:
        ends = np.array([min(span), max(span)])
        for name, value in thresholds.items():
            entity = f"/compare/nap/{E.safe_name(name)}/threshold"
            rec.log(entity, rr.SeriesLines(names=[f"{name} threshold"], colors=[THRESHOLD_COLOR], widths=[2.0]), static=True)
            rec.send_columns(entity, indexes=[rr.TimeColumn(E.DROP_TIME, duration=ends)],
                             columns=rr.Scalars.columns(scalars=[value, value]))


# ---------------------------------------------------------------- the call


@dataclass
class ViewPlan:
    """Checked inputs of a view: recordings found, models loaded, labels read, output validated."""

    found: list[Path]
    detectors: list[NamedDetector]
    records: dict
    output: RerunOutput
    profile: TopicProfile = HSR
    models: tuple[str, ...] = ()  # the detectors' files: each worker of a parallel save loads them once


def plan_view(
    paths: Sequence[Path | str],
    models: Sequence[Path | str] = (),
    *,
    labels: Path | str | None = None,
    save: Path | str | None = None,
    spawn: bool = False,
    serve_web: bool = False,
    connect: str | None = None,
    profile: TopicProfile = HSR,
    bind: str | None = None,
    port: int = GRPC_PORT,
) -> ViewPlan:
    """Everything that can fail before logging starts, so bad input fails fast with one line."""
    from slipviz.recordings.source import find_recordings

    output = RerunOutput.choose(save=save, spawn=spawn, serve_web=serve_web, connect=connect, bind=bind,
                                port=port)  # before any file is walked
    found = find_recordings(paths)
    if not found:
        raise ViewError(f"no recording found under {', '.join(str(p) for p in paths)}; pass bags or trial folders")
    missing = [p for p in found if not p.exists()]
    if missing:
        raise RecordingError(missing[0], "path does not exist", "check the path")
    output.check_fits(len(found))
    detectors, records = load_detectors(models), load_labels(labels)
    # last, once the input is known good: --spawn's viewer that cannot run here is said now, not after the trials
    output.start_viewer()
    return ViewPlan(found, detectors, records, output, profile, tuple(map(str, models)))


def view(
    paths: Sequence[Path | str],
    models: Sequence[Path | str] = (),
    *,
    labels: Path | str | None = None,
    save: Path | str | None = None,
    spawn: bool = False,
    serve_web: bool = False,
    connect: str | None = None,
    profile: TopicProfile = HSR,
    compare: bool = False,
    images: bool = True,
    audio: bool = True,
    progress: Callable[[str], None] | None = None,
    open_recording: Callable[[Path], Recording] | None = None,
    engine=None,
    bind: str | None = None,
    image_scale: float = 1.0,
) -> ViewResult:
    """Log every trial under `paths` (folders expand) to the chosen sink; see the module doc."""
    plan = plan_view(paths, models, labels=labels, save=save, spawn=spawn, serve_web=serve_web, connect=connect,
                     profile=profile, bind=bind)
    return run_view(plan, compare=compare, images=images, audio=audio, progress=progress, open_recording=open_recording,
                    engine=engine, image_scale=image_scale)


def save_merged(paths: Sequence[Path | str], models: Sequence[Path | str], out: Path, *, labels=None,
                progress: Callable[[str], None] | None = None, queue: Mapping[str, str] | None = None) -> Path:
    """The trials under `paths`, each with every model's lane, into one .rrd `out` (one recording per trial, one
    blueprint), written atomically.

    `queue`: trial id -> why it is queued, worst first. Each queued recording is then named "#RANK TRIAL: WHY" in
    the viewer's list and carries its rank (E.TRIAGE_PROPERTY), so `slipviz open` starts at the worst: an .rrd
    keeps its recordings by id, whatever order they were written in.
    """
    import tempfile

    from slipviz.viz.rrdfile import merge_rrd

    with tempfile.TemporaryDirectory(prefix="slipviz-merge-") as tmp:
        result = view(paths, list(models), labels=labels, save=Path(tmp) / "trials", progress=progress)
        files = [f for f in result.files if f.suffix == ".rrd"]
        if not files:
            raise ViewError("no trial could be logged for review; see the warnings above")
        for rank, (tid, why) in enumerate((queue or {}).items(), 1):
            if any(s.trial_id == tid for s in result.summaries):
                files.append(_rank_sidecar(Path(tmp) / f"rank-{rank}.rrd", tid, rank, why))
        return merge_rrd(files + [f for f in result.files if f.suffix != ".rrd"], out)


def _rank_sidecar(path: Path, trial_id: str, rank: int, why: str) -> Path:
    """A few rows for trial `trial_id`'s recording: its queue rank (property and name) and why."""
    rec = new_stream(trial_id)
    rec.save(path)
    rec.send_recording_name(f"#{rank} {trial_id}: {why}")
    rec.send_property(E.TRIAGE_PROPERTY, rr.AnyValues(rank=rank, why=why))
    rec.flush()
    rec.disconnect()
    return path


def run_view(
    plan: ViewPlan,
    *,
    compare: bool = False,
    images: bool = True,
    audio: bool = True,
    progress: Callable[[str], None] | None = None,
    open_recording: Callable[[Path], Recording] | None = None,
    engine=None,
    image_scale: float = 1.0,
) -> ViewResult:
    """Log a planned view: one recording stream per trial, flushed and closed as it is done.

    Saving to a folder, the trials are logged by `engine`'s workers (default:
    here), each into its own file; the files hold what a serial run writes.
    """
    from slipviz.recordings.source import open_recording as default_open

    opener = open_recording or (lambda path: default_open(path, plan.profile))
    found, detectors, records, output = plan.found, plan.detectors, plan.records, plan.output
    result = ViewResult()
    # drop_time for review too: every trial opens lined up on its drop (the start when none is known)
    blueprint = review_blueprint(audio=audio, models=[d.name for d in detectors],
                                 rules=[d.detector.policy.describe() if d.detector.alarm_policy_ else "" for d in detectors],
                                 members=[member_names(d.detector) for d in detectors])
    url = None
    if output.kind == "serve_web":
        # one gRPC server for all trials; each trial's stream connects to it
        result.server = new_stream("_server")  # kept alive by the result: the server lives as long as it
        url = serve_grpc(result.server, output.bind, blueprint)
        result.url = url
        output = RerunOutput("connect", url=url)
    folder = output.kind == "folder"
    if folder:
        output.path.mkdir(parents=True, exist_ok=True)
        result.files.append(save_blueprint(blueprint, output.path / BLUEPRINT_FILE))
    kept_for_compare = []
    ids_seen: list[str] = []
    names_used: set[str] = set()

    def seen(path: Path, tid: str) -> None:
        if tid in ids_seen:  # same content twice (a copy): both would land in one recording
            warn(path, f"trial id {tid} seen before", "its data merges with the earlier trial's in the viewer")
        ids_seen.append(tid)

    options = dict(images=images, audio=audio, image_scale=image_scale)
    if folder and open_recording is None and engine is not None and len(found) > 1:
        saved = _save_in_parallel(plan, engine, options, progress)
        for path, outcome in zip(found, saved):
            if isinstance(outcome, str):
                result.skipped.append(outcome)
                warn(path, f"not viewed ({outcome})", "the other trials are shown")
                continue
            provisional, summary, light, label, tracks = outcome
            seen(path, summary.trial_id)
            target = output.target(summary.trial_id, names_used)
            commit(provisional, target)
            result.files.append(target)
            result.summaries.append(summary)
            if compare:
                kept_for_compare.append((light, label, tracks))
        found = []  # all done
    for path in found:
        try:
            recording = opener(path)
        except SlipvizError as exc:
            if len(found) == 1:
                raise
            result.skipped.append(str(exc))
            warn(path, f"not viewed ({exc})", "the other trials are shown")
            continue
        try:
            tid = recording.meta.trial_id
            seen(path, tid)
            label = label_for(records, recording)
            tracks = score_tracks(recording, detectors, label)
            if output.saves:
                target = output.target(tid, names_used)
                summary = save_trial(recording, target, scores=tracks, label=label, blueprint=blueprint,
                                     embed_blueprint=not folder, **options)
                result.files.append(target)
            else:
                rec = new_stream(tid)
                first = not result.summaries  # the viewer keeps the application's blueprint: send it once
                output.attach(rec, blueprint if first else None)
                summary = log_recording(rec, recording, scores=tracks, label=label, **options)
                output.finish(rec)  # within seconds, or one line saying the viewer is gone
                del rec
                release_streams()
            result.summaries.append(summary)
            if compare:
                kept_for_compare.append((_LightTrial.of(recording), label, tracks))
        finally:
            close = getattr(recording, "close", None)
            if close is not None:
                close()
        if progress is not None:
            progress(tid)
    if compare and kept_for_compare:
        rec = new_stream(COMPARE_RECORDING_ID, COMPARE_APPLICATION_ID)
        target = None
        if output.saves:
            target = output.compare_target()
            temp = temp_beside(target)
            rec.save(temp, default_blueprint=compare_blueprint())
        else:
            output.attach(rec, compare_blueprint())
        rec.send_recording_name(f"compare {len(kept_for_compare)} trials on drop_time")
        send_drop_time_offset(rec)  # `open`, --at and the screenshots place the cursor from the drop
        log_comparison(rec, kept_for_compare)
        if target is None:
            output.finish(rec)
        else:
            rec.flush()
            rec.disconnect()
            commit(temp, target)
            result.files.append(target)
    if not result.summaries:
        raise ViewError(f"none of the {len(found)} recordings could be opened; see the warnings above")
    if plan.output.kind == "serve_web":
        result.web_url = serve_web_page(url)
    return result


def _save_in_parallel(plan: ViewPlan, engine, options: dict, progress) -> list:
    """Each trial of a folder save logged by a worker into a provisional file beside its final one.

    Returns, per recording in order, (provisional file, summary, light trial,
    label, tracks) or why it could not be opened; the caller names the files in
    input order (unique names do not depend on which worker finished first). On
    an error or Ctrl-C the provisional files are removed.
    """
    from slipviz.engine import run_tasks

    jobs = [(path, plan.output.path / f".{i:06d}.pending.rrd") for i, path in enumerate(plan.found)]
    state = (plan.models, plan.records, plan.profile, options)
    step = (lambda i, outcome: progress(outcome if isinstance(outcome, str) else outcome[1].trial_id)) if progress else None
    try:
        return run_tasks(_save_one, jobs, engine, setup=partial(_save_setup, state), on_result=step)
    except BaseException:
        for _, provisional in jobs:
            provisional.unlink(missing_ok=True)
        raise


def _save_setup(state: tuple) -> tuple:
    models, records, profile, options = state
    return load_detectors(models), records, profile, options


def _save_one(state: tuple, job: tuple):
    """One trial opened, scored and saved (a worker's task); the reason when it cannot be opened."""
    from slipviz.recordings.source import open_recording

    detectors, records, profile, options = state
    path, provisional = job
    try:
        recording = open_recording(path, profile)
    except SlipvizError as exc:
        return str(exc)
    try:
        label = label_for(records, recording)
        tracks = score_tracks(recording, detectors, label)
        summary = save_trial(recording, provisional, scores=tracks, label=label, embed_blueprint=False, **options)
        return provisional, summary, _LightTrial.of(recording), label, tracks
    finally:
        close = getattr(recording, "close", None)
        if close is not None:
            close()


@dataclass
class _LightTrial:
    """What the comparison needs of a trial, kept after the recording itself is closed."""

    meta: object
    _weight: object | None
    streams: dict = field(default_factory=dict)

    @classmethod
    def of(cls, recording: Recording) -> "_LightTrial":
        weight = None
        try:
            weight = recording.weight()
        except (SlipvizError, KeyError, AttributeError):
            pass
        return cls(recording.meta, weight)

    def has(self, role: str) -> bool:
        return role == "wrench" and self._weight is not None

    def weight(self):
        if self._weight is None:
            raise KeyError("weight")
        return self._weight
