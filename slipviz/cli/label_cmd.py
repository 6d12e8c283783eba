"""`slipviz label ...`: set, exclude, include, list, undo, history, recover, auto."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from slipviz.cli.app import (AddressOption, EngineOption, ProfileOption, WorkersOption, app, engine_of, err, out,
                             topic_profile)
from slipviz.labels.errors import LabelError
from slipviz.labels.journal import Change
from slipviz.labels.store import DEFAULT_STORE, LabelStore

label_app = typer.Typer(
    name="label",
    help="Engineers' drop times and exclusions: a TOML store with a journal (undo, history, recover).",
    no_args_is_help=True,
)
app.add_typer(label_app, name="label", rich_help_panel="3. Review and labels")

StoreOption = Annotated[
    Path,
    typer.Option("--store", envvar="SLIPVIZ_LABELS", help="Label store file (env SLIPVIZ_LABELS; default ./labels.toml)."),
]
TrialArg = Annotated[str, typer.Argument(help="Stable trial id (as `slipviz inspect` or `slipviz label list` shows).")]


def _describe(change: Change | None, what: str) -> None:
    if change is None:
        out.print(f"{what}: unchanged", markup=False, soft_wrap=True)
    else:
        out.print(f"{what} (change {change.seq})", markup=False, soft_wrap=True)


def _fmt_s(value: float | None) -> str:
    return "" if value is None else f"{value:.3f}"


@label_app.command("set")
def set_drop(
    trial: TrialArg,
    drop_at: Annotated[Optional[float], typer.Option("--drop-at", help="Drop time in seconds from the recording start.")] = None,
    stamp: Annotated[Optional[int], typer.Option("--stamp", help="Drop time as a ROS stamp in nanoseconds.")] = None,
    recording: Annotated[Optional[Path], typer.Option("--recording", help="The trial's recording: gives the start stamp (and object, pattern, condition).")] = None,
    note: Annotated[Optional[str], typer.Option("--note", help="Free text kept with the label.")] = None,
    store: StoreOption = DEFAULT_STORE,
    profile: ProfileOption = None,
    force: Annotated[bool, typer.Option("--force", help="Store it even for a trial the store has never seen, or a drop outside the recording.")] = False,
) -> None:
    """Set a trial's drop time by hand (source "manual").

    Example: slipviz label set book-rotation-standing-000-s2021 --drop-at 4.82 --recording recordings/demo/book-rotation-standing-000-s2021
    """
    labels = LabelStore(store)
    meta = None
    if recording is not None:
        from slipviz.recordings.source import open_recording

        meta = open_recording(recording, topic_profile(profile)).meta
        if meta.trial_id != trial:
            raise LabelError(store, f"{recording} is trial {meta.trial_id!r}, not {trial!r}", "give the matching trial id or recording")
    if not force and (drop_at is not None or stamp is not None):
        labels.check_drop(trial, drop_s=drop_at, stamp_ns=stamp, meta=meta)
    change = labels.set_drop(trial, drop_s=drop_at, stamp_ns=stamp, meta=meta, note=note)
    record = labels.get(trial)
    _describe(change, f"{trial}: drop at {_fmt_s(record.drop_s) or '?'} s, stamp {record.drop_ns if record.drop_ns is not None else '?'}")
    if record.drop_ns is None:
        err.print(
            f"warning: {store}: {trial} has no start stamp, so the drop is kept in seconds only; "
            "datasets need the stamp: pass --recording or run `slipviz label auto PATH --apply`",
            markup=False, soft_wrap=True,
        )


@label_app.command()
def exclude(
    trial: TrialArg,
    reason: Annotated[str, typer.Option("--reason", help="Why the trial is unusable (e.g. 'toy caught in the gripper').")],
    store: StoreOption = DEFAULT_STORE,
    force: Annotated[bool, typer.Option("--force", help="Exclude it even if the store has never seen this trial id.")] = False,
) -> None:
    """Leave a trial out of datasets (its drop time is kept)."""
    labels = LabelStore(store)
    if not force:
        labels.check_known(trial)
    _describe(labels.exclude(trial, reason), f"{trial}: excluded")


@label_app.command()
def include(trial: TrialArg, store: StoreOption = DEFAULT_STORE) -> None:
    """Take an excluded trial back into datasets."""
    _describe(LabelStore(store).include(trial), f"{trial}: included")


@label_app.command("list")
def list_labels(
    object_name: Annotated[Optional[str], typer.Option("--object", help="Only this object.")] = None,
    condition: Annotated[Optional[str], typer.Option("--condition", help="Only this condition.")] = None,
    pattern: Annotated[Optional[str], typer.Option("--pattern", help="Only this motion pattern.")] = None,
    excluded: Annotated[bool, typer.Option("--excluded", help="Only excluded trials.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON object trial id -> label instead of a table.")] = False,
    store: StoreOption = DEFAULT_STORE,
) -> None:
    """Show the stored labels."""
    if not Path(store).exists():
        err.print(f"warning: {store}: no label store here yet (0 trials); check --store or $SLIPVIZ_LABELS", markup=False,
                  soft_wrap=True)
    records = [
        r for r in LabelStore(store).all().values()
        if (object_name is None or r.object == object_name)
        and (condition is None or r.condition == condition)
        and (pattern is None or r.pattern == pattern)
        and (not excluded or r.excluded)
    ]
    if as_json:
        print(json.dumps({r.trial_id: r.to_dict() for r in records}, indent=2))
        return
    # stamps and times stay in --json: the table is for reading at a glance
    table = Table(title=f"{store}: {len(records)} trial(s)")
    table.add_column("trial", no_wrap=True)
    table.add_column("drop s", justify="right")
    for column in ("source", "object", "pattern", "condition", "excluded", "who"):
        table.add_column(column)
    for r in records:
        drop = _fmt_s(r.drop_s) or ("@stamp" if r.drop_ns is not None else "")
        table.add_row(r.trial_id, drop, r.source, r.object or "", r.pattern or "", r.condition or "",
                      r.reason if r.excluded else "", r.who)
    out.print(table)


@label_app.command()
def undo(store: StoreOption = DEFAULT_STORE) -> None:
    """Revert the latest change not yet undone (a whole `auto --apply` at once)."""
    for change in LabelStore(store).undo():
        out.print(f"undid change {change.undoes} of {change.trial_id} (change {change.seq})", markup=False, soft_wrap=True)


@label_app.command()
def history(
    trial: Annotated[Optional[str], typer.Argument(help="Only this trial.")] = None,
    limit: Annotated[int, typer.Option("--limit", min=0, help="Show the latest N changes (0: all).")] = 50,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON lines as journaled.")] = False,
    store: StoreOption = DEFAULT_STORE,
) -> None:
    """Show the journaled changes, oldest first."""
    changes = LabelStore(store).history(trial)
    if limit:
        changes = changes[-limit:]
    if as_json:
        for change in changes:
            print(change.to_json())
        return
    table = Table(title=f"{store}: {len(changes)} change(s)")
    for column in ("seq", "when", "who", "op", "trial", "before", "after"):
        # trial ids are what a user types next: never cut or wrapped (the other columns give way)
        table.add_column(column, no_wrap=column == "trial", overflow="fold" if column != "trial" else "ignore")
    for c in changes:
        op = f"undo {c.undoes}" if c.op == "undo" else c.op
        table.add_row(str(c.seq), c.when, c.who, op, c.trial_id, _summary(c.before), _summary(c.after))
    out.print(table)


def _summary(side: dict | None) -> str:
    if side is None:
        return "-"
    parts = []
    if "drop_s" in side or "drop_ns" in side:
        drop = f"{side['drop_s']:.3f} s" if "drop_s" in side else f"@{side['drop_ns']}"
        parts.append(f"drop {drop} ({side.get('source', '?')})")
    if side.get("excluded"):
        parts.append(f"excluded: {side.get('reason', '')}")
    for key in ("object", "pattern", "condition"):
        if key in side:
            parts.append(str(side[key]))
    return ", ".join(parts) or "(empty)"


@label_app.command()
def recover(store: StoreOption = DEFAULT_STORE) -> None:
    """Rebuild the store from its journal (a differing store file is kept aside)."""
    result = LabelStore(store).recover()
    if result.already_consistent:
        out.print(f"{store}: consistent with its journal ({result.trials} trial(s)); nothing to do", markup=False, soft_wrap=True)
        return
    aside = f"; the previous file is kept as {result.kept_aside}" if result.kept_aside else ""
    out.print(f"{store}: rebuilt {result.trials} trial(s) from {result.changes} journaled change(s){aside}", markup=False, soft_wrap=True)


@label_app.command()
def auto(
    paths: Annotated[list[Path], typer.Argument(help="Recordings (bags, authors' trial folders) or folders holding them.")],
    apply: Annotated[bool, typer.Option("--apply", help="Write the proposed drops (one undoable change).")] = False,
    force: Annotated[bool, typer.Option("--force", help="Also overwrite manual labels and drops from more trusted sources.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the proposals as JSON.")] = False,
    store: StoreOption = DEFAULT_STORE,
    profile: ProfileOption = None,
    workers: WorkersOption = 0,
    engine: EngineOption = "local",
    address: AddressOption = None,
) -> None:
    """Propose drop times detected in recordings (opened on all cores) and show how they differ from the stored labels.

    Exit code 2 when any recording cannot be opened; the others are still proposed (and, with --apply, written).
    """
    from slipviz.labels.auto import apply as apply_proposals
    from slipviz.labels.auto import open_metas, propose

    labels = LabelStore(store)
    metas, problems = open_metas(paths, topic_profile(profile), engine=engine_of(workers, engine, address))
    for line in problems:
        err.print(f"error: {line}", markup=False, soft_wrap=True)
    proposals = propose(metas, labels.all(), force=force)
    if as_json:
        print(json.dumps([
            {"trial": p.trial_id, "path": p.meta.source, "action": p.action, "proposed_s": p.meta.drop_s,
             "proposed_ns": p.meta.drop_ns, "source": p.meta.drop_source,
             "stored_s": p.stored.drop_s if p.stored else None,
             "stored_source": p.stored.source if p.stored else None, "difference_s": p.difference_s}
            for p in proposals
        ], indent=2))
    else:
        table = Table(title=f"drop times proposed for {store}")
        for column in ("trial", "proposed s", "source", "stored s", "stored source", "difference s", "action"):
            table.add_column(column, justify="right" if column.endswith(" s") else "left", no_wrap=column == "trial",
                             overflow="ignore" if column == "trial" else "fold")
        for p in proposals:
            diff = "" if p.difference_s is None else f"{p.difference_s:+.3f}"
            table.add_row(p.trial_id, _fmt_s(p.meta.drop_s), p.meta.drop_source,
                          _fmt_s(p.stored.drop_s) if p.stored else "", p.stored.source if p.stored else "", diff, p.action)
        out.print(table)
    note = err if as_json else out  # keep stdout pure JSON
    if apply:
        changes = apply_proposals(labels, proposals)
        # with nothing written, `undo` would revert an earlier command's change: no hint then
        note.print(f"{store}: wrote {len(changes)} change(s); `slipviz label undo` reverts them" if changes else
                   f"{store}: nothing written: no proposal changes what it holds", markup=False, soft_wrap=True)
    elif any(p.writes_drop for p in proposals):
        note.print("nothing written: add --apply to store the new/update rows", markup=False, soft_wrap=True)
    if problems:
        raise typer.Exit(2)


@label_app.command()
def review(
    paths: Annotated[Optional[list[Path]], typer.Argument(help="Recordings (bags, authors' trial folders) or folders holding them.")] = None,
    queue: Annotated[Optional[Path], typer.Option("--queue", help="Walk a triage queue (queue.json from `slipviz triage --save` or `--json`) worst first, each trial with why it is there, instead of RECORDINGS.")] = None,
    model: Annotated[Optional[list[Path]], typer.Option("--model", "-m", help="Detector model(s): adds NAP lanes to each trial.")] = None,
    connect: Annotated[Optional[str], typer.Option("--connect", help="Drive a viewer that already runs (rerun+http://HOST:PORT/proxy) instead of spawning one.")] = None,
    no_viewer: Annotated[bool, typer.Option("--no-viewer", help="No viewer: type each drop time in seconds from the start.")] = False,
    no_images: Annotated[bool, typer.Option("--no-images", help="Leave the camera streams out (faster to load).")] = False,
    store: StoreOption = DEFAULT_STORE,
    profile: ProfileOption = None,
) -> None:
    """Label trials in the viewer: scrub to the moment the object leaves the gripper, press d.

    Keys: d drop at the time cursor, x exclude (asks why), n / p next / previous
    trial, u undo, q quit. From a pipe, one key or answer per line.
    """
    from slipviz.viz.review import review as run_review

    notes = None
    if queue is not None:
        if paths:
            raise LabelError(store, "give RECORDINGS or --queue, not both", "the queue names its trials' recordings")
        paths, notes = _queue_paths(queue)
    elif not paths:
        raise LabelError(store, "no recordings to review", "give RECORDINGS (bags or folders) or --queue queue.json")
    if no_viewer and connect:
        raise LabelError(store, "--no-viewer and --connect exclude each other", "give one of them")
    if connect is not None:
        from slipviz.viz.output import RerunOutput

        connect = RerunOutput.choose(connect=connect, allowed=("connect",)).url  # the same URL rules as view / replay
    viewer = None if no_viewer else (connect or "spawn")  # spawn falls back to typed times without a display
    result = run_review(paths, store, viewer=viewer, models=model or (), images=not no_images, profile=topic_profile(profile),
                        say=lambda line: err.print(line, markup=False, soft_wrap=True), notes=notes)
    # with no change, `undo` would revert an earlier command's: no hint then
    out.print(f"{store}: {result.changes} change(s) in this review ({result.viewer})"
              + ("; `slipviz label undo` reverts the latest" if result.changes else ""), markup=False, soft_wrap=True)


def _queue_paths(queue: Path) -> tuple[list[Path], dict[str, str]]:
    """The recordings of a triage queue, in its order, and why each trial is in it; one line when unusable."""
    from slipviz.evaluation.triage import TriageError, read_queue

    trials = read_queue(queue)
    if not trials:
        raise TriageError(f"{queue}: the queue is empty (no trial needed a look); nothing to review")
    missing = [t["trial_id"] for t in trials if not t.get("path")]
    if missing:
        raise TriageError(f"{queue}: trial {missing[0]} has no recording path ({len(missing)} in all); "
                          "rerun `slipviz triage` with --recordings DIR")
    gone = [t["path"] for t in trials if not Path(t["path"]).exists()]
    if gone and not Path(gone[0]).is_absolute():  # a queue written before its paths were absolute
        raise TriageError(f"{queue}: recording {gone[0]} is not here ({len(gone)} in all): its path is relative to "
                          "the folder triage ran in; run the review there, or rerun `slipviz triage`")
    if gone:
        raise TriageError(f"{queue}: recording {gone[0]} is gone ({len(gone)} in all); rerun `slipviz triage` "
                          "with --recordings where they are now")
    return [Path(t["path"]) for t in trials], {t["trial_id"]: str(t.get("why", "")) for t in trials}


@label_app.command()
def sidecar(
    trial: Annotated[str, typer.Argument(help="Trial id, or the trial's recording (bag / trial folder).")],
    rrd: Annotated[Path, typer.Option("--rrd", help="The trial's .rrd saved by `slipviz view --save` (left untouched).")],
    out_path: Annotated[Path, typer.Option("--out", "-o", help="Sidecar .rrd to write: new label lanes, drop mark, events, thresholds.")],
    model: Annotated[Optional[list[Path]], typer.Option("--model", "-m", help="Model(s) whose current threshold to draw (named as in the saved file).")] = None,
    store: StoreOption = DEFAULT_STORE,
) -> None:
    """A small .rrd that updates a saved trial in the viewer: open both, `rerun SAVED.rrd SIDE.rrd`."""
    from slipviz.viz.sidecar import trial_sidecar

    if not store.exists() and not model:  # said as itself: "nothing to write" did not say the store is not there
        raise LabelError(store, "no label store there, and no --model: the sidecar would draw nothing",
                         "give the label store with --store (or SLIPVIZ_LABELS), or a model with --model")
    result = trial_sidecar(trial, rrd, out_path, store=store if store.exists() else None, models=model or ())
    parts = [f"{entity} {rows} rows" for entity, rows in result.lanes.items()]
    parts += [f"{name} threshold {value:.6g} ({alarms} alarm ticks)" for name, (value, alarms) in result.thresholds.items()]
    out.print(f"{out_path}: sidecar of recording {result.recording_id}: {', '.join(parts)}; view with `rerun {rrd} {out_path}`",
              markup=False, soft_wrap=True)
