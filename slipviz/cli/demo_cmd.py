"""`slipviz demo`: the README's main job."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.cli.detector_cmd import ceiling_line, policy_line
from slipviz.cli.app import app, err, out


@app.command(rich_help_panel="Start here")
def demo(
    recordings: Annotated[Optional[Path], typer.Option(help="Recordings to run on; default: the committed recordings/demo.")] = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Where demo.rrd is written.")] = Path("out"),
    work_dir: Annotated[Path, typer.Option(help="Feature cache and trained models.")] = Path(".slipviz"),
    seed: Annotated[int, typer.Option(help="Seed of split, network and training.")] = 0,
    epochs: Annotated[int, typer.Option(help="Maximum training epochs.")] = 20,
    viewer: Annotated[bool, typer.Option("--viewer/--no-viewer", help="Open the Rerun viewer on the result when a display is there.")] = True,
) -> None:
    """Build the dataset, train (or reuse) the detector, score every trial, print the evaluation, write out/demo.rrd."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from slipviz.demo import run_demo

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(), console=err) as bar:
        tasks: dict[str, int] = {}

        def progress(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bar.add_task({"features": "Features", "review": "Review .rrd"}.get(stage, stage), total=total)
            bar.update(tasks[stage], completed=done)

        res = run_demo(recordings, out_dir, work_dir, seed, epochs, on_progress=progress)
    for note in res.notes:
        err.print(note, markup=False)
    lines = [
        f"recordings: {res.recordings} ({res.n_trials} trials used, {len(res.excluded)} excluded: "
        + ", ".join(f"{t} ({why})" for t, why in res.excluded.items()) + ")",
        "split by trial: " + ", ".join(f"{name} {part['rows']} rows ({part['abnormal']} slip)"
                                       for name, part in res.split.items()),
    ]
    from slipviz.demo import alarm_verdict

    verdicts = {}
    for kind, model in res.models.items():
        r = model.result
        m, at = r.metrics(), r.policy_events()
        lines += [
            f"{kind} detector: {model.path} ({'reused' if model.cached else 'trained'}), {model.training}",
            f"  test frames: AUROC {m['auroc']:.3f}  AUPRC(AP) {m['auprc_ap']:.3f}  F1 {m['f1']:.3f}",
        ]
        if at is not None:
            lines.append(f"  test trials at its alarm policy ({at['policy']}, tuned on the validation trials for "
                         f"<= 1 false alarm/min): " + policy_line(at))
            verdicts[kind] = alarm_verdict(at)
        for cond in r.row_conditions():
            cm, cond_at = r.metrics(r.rows_of(cond)), r.policy_events(cond)
            line = f"    {cond:<12} AUROC {cm['auroc']:.3f}"
            if cond_at is not None:
                line += (f"  | at the policy: {cond_at['detected']}/{cond_at['drops']} drops within 0.5 s, "
                         f"{cond_at['false_alarms_per_min']:.2f} false alarms/min over {cond_at['normal_min']:.1f} min")
            lines.append(line)
        ceiling = r.detection_at_budget(1.0)
        if ceiling is not None:
            lines.append(f"    {ceiling_line(ceiling)}")
    for kind, verdict in verdicts.items():
        lines.append(f"{kind} {verdict}")
    for line in lines:
        out.print(line, markup=False, soft_wrap=True)
    if res.rrd:
        trial = f" --trial {res.featured}" if res.featured else ""
        out.print(f"review: {res.rrd}  (open with `slipviz open {res.rrd}{trial}`: on that trial, 2 s before its drop)",
                  markup=False, soft_wrap=True)
        from slipviz.viz.output import has_display

        if viewer and has_display():
            from slipviz.viz.viewer import open_review

            open_review([res.rrd], trial=res.featured)
