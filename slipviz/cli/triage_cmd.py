"""`slipviz triage`: the trials of a dataset an engineer should look at, worst first."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.cli.app import (AddressOption, EngineOption, ProfileOption, WorkersOption, app, engine_of, err, out,
                             progress_bar, topic_profile)


@app.command("triage", rich_help_panel="3. Review and labels")
def triage_command(
    dataset: Annotated[Path, typer.Argument(help="Dataset (.npz) from `slipviz dataset build`.")],
    model: Annotated[Path, typer.Option("--model", "-m", help="Trained model: its stored alarm policy decides missed drops and false alarms.")],
    recordings: Annotated[Optional[list[Path]], typer.Option(
        "--recordings", "-r", help="The bags or trial folders the dataset was built from (repeat, or a folder): compares each label "
                                   "with the drop detected in the recording, and lets --save and `label review --queue` show the trials.")] = None,
    top: Annotated[int, typer.Option("--top", min=0, help="Trials in the table and the queue (0: every trial with a finding).")] = 20,
    as_json: Annotated[bool, typer.Option("--json", help="Print the queue as JSON (what `label review --queue` reads) instead of a table.")] = False,
    save: Annotated[Optional[Path], typer.Option(
        "--save", metavar="QUEUE.rrd", help="Log the queued trials, in queue order, into one .rrd (open it with `slipviz open`) "
                                             "and write the queue beside it as QUEUE.json; needs --recordings.")] = None,
    labels: Annotated[Optional[Path], typer.Option("--labels", help="With --save: the label store whose drops and exclusions the viewer shows.")] = None,
    profile: ProfileOption = None,
    workers: WorkersOption = 0,
    engine: EngineOption = "local",
    address: AddressOption = None,
) -> None:
    """Rank trials by what to look at: missed drops, false alarms, labels far from the detected drop, stale or
    missing sensors, fused members that disagree. The alarms are the model's stored policy."""
    from slipviz.atomic import atomic_write_bytes, check_output_file
    from slipviz.evaluation.triage import TriageError, queue_dict, triage_dataset
    from slipviz.features.dataset import FeatureTable
    from slipviz.model.contract import load_model

    queue_path = None
    if save is not None:  # every check before the scoring
        if save.suffix != ".rrd":
            raise TriageError(f"--save {save}: give a file name ending in .rrd (the queue goes beside it as .json)")
        if not recordings:
            raise TriageError(f"--save {save}: the dataset holds features, not the cameras; add --recordings DIR "
                              "(the bags it was built from)")
        check_output_file(save, "Rerun recording", "queue.rrd")
        queue_path = check_output_file(save.with_suffix(".json"), "triage queue", "queue.json")
    runner = engine_of(workers, engine, address)
    detector = load_model(model)
    table = FeatureTable.load(dataset)
    with progress_bar("Scoring", None) as step:
        ranked, problems = triage_dataset(table, detector, recordings=recordings or (), profile=topic_profile(profile),
                                          engine=runner, model_path=model, on_progress=step, source=str(dataset))
    for line in problems:
        err.print(f"warning: {line}", markup=False, soft_wrap=True)
    queued = [t for t in ranked if t.findings][: top or None]
    queue = queue_dict(queued, dataset=str(dataset), model=str(model), policy=detector.policy.describe())
    if as_json:
        print(json.dumps(queue, indent=2))
    else:
        _print_table(queued, len(ranked), detector.policy.describe())
    note = err if as_json else out  # keep stdout pure JSON
    if save is not None:
        viewable = [t for t in queued if t.path]
        if not viewable:
            note.print("nothing saved: no queued trial is among the recordings given", markup=False, soft_wrap=True)
            return
        from slipviz.viz.view import save_merged

        with progress_bar("Logging trials", len(viewable)) as logged:
            save_merged([t.path for t in viewable], [model], save, labels=labels, progress=logged,
                        queue={t.trial_id: t.why for t in viewable})
        atomic_write_bytes(queue_path, (json.dumps(queue, indent=2) + "\n").encode())
        note.print(f"wrote {save} ({len(viewable)} trials, worst first: `slipviz open {save}`) and {queue_path} "
                   f"(`slipviz label review --queue {queue_path}`)", markup=False, soft_wrap=True)


def _print_table(queued, total: int, policy: str) -> None:
    from rich.table import Table

    if not queued:
        out.print(f"none of the {total} trials needs a look at the alarm policy {policy}", markup=False, soft_wrap=True)
        return
    table = Table(title=f"{len(queued)} of {total} trials to look at, worst first (alarms: {policy})")
    for name, justify in (("#", "right"), ("trial", "left"), ("split", "left"), ("score", "right"), ("why", "left")):
        table.add_column(name, justify=justify, overflow="fold")
    for i, t in enumerate(queued, 1):
        table.add_row(str(i), t.trial_id, t.split, f"{t.score:.0f}", t.why)
    out.print(table)
