"""`slipviz demo`: the README's main job."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from slipviz.cli.detector_cmd import ceiling_line
from slipviz.cli.app import app, err, out


@app.command(rich_help_panel="Start here")
def demo(
    recordings: Annotated[Optional[Path], typer.Option(help="Recordings to run on; default: the committed recordings/demo.")] = None,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Where demo.rrd is written.")] = Path("out"),
    work_dir: Annotated[Path, typer.Option(help="Feature cache and trained models.")] = Path(".slipviz"),
    seed: Annotated[int, typer.Option(help="Seed of split, network and training.")] = 0,
    epochs: Annotated[int, typer.Option(help="Maximum training epochs.")] = 20,
    viewer: Annotated[bool, typer.Option("--viewer/--no-viewer", help="Open the Rerun viewer on the result when a display is there.")] = True,
    details: Annotated[bool, typer.Option("--details", help="Also print frame metrics, each condition and the ceiling.")] = False,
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
    for line in summary_lines(res, details):
        out.print(line, markup=False, soft_wrap=True)
    if res.rrd:
        from slipviz.viz.output import has_display

        if viewer and has_display():
            from slipviz.viz.viewer import open_review

            open_review([res.rrd], trial=res.featured)


def summary_lines(res, details: bool = False) -> list[str]:
    """What the demo trained on; per detector, the recommended first, one detection count at its stored policy
    and the verdict; the command that opens the worst held-out trial. `details`: frame metrics, each condition
    and the ceiling too."""
    from slipviz.demo import DEMO_DETECTORS, RECOMMENDED, alarm_verdict, events_line

    excluded = (f" ({len(res.excluded)} excluded by their labels: {', '.join(res.excluded)})" if res.excluded else "")
    n = res.trials
    lines = [f"trained on: {res.recordings}, {res.n_trials} trials{excluded}, split by trial: {n.get('train', 0)} "
             f"training, {n.get('validation', 0)} validation (they tune the alarm), {n.get('test', 0)} held out"]
    order = [RECOMMENDED] + [k for k in DEMO_DETECTORS if k != RECOMMENDED]
    for kind in (k for k in order if k in res.models):
        model = res.models[kind]
        r = model.result
        at = r.policy_events()
        role = "recommended, learns from the labelled drops" if kind == RECOMMENDED else "Yoo et al. 2021, unsupervised"
        lines.append(f"{kind} detector ({role}): {model.training}; {model.path} "
                     f"({'reused' if model.cached else 'trained'})")
        if at is None:
            lines.append("  no alarm policy stored: retrain it with `slipviz train`")
            continue
        lines += [f"  held-out trials at its alarm policy ({at['policy']}): {events_line(at)}",
                  f"  {alarm_verdict(at)}"]
        if details:
            m = r.metrics()
            lines.append(f"    test frames: AUROC {m['auroc']:.3f}  AUPRC(AP) {m['auprc_ap']:.3f}  F1 {m['f1']:.3f}")
            for cond in r.row_conditions():
                cond_at = r.policy_events(cond)
                line = f"    {cond:<12} AUROC {r.metrics(r.rows_of(cond))['auroc']:.3f}"
                if cond_at is not None:
                    line += f"  | {events_line(cond_at)}"
                lines.append(line)
            ceiling = r.detection_at_budget(1.0)
            if ceiling is not None:
                lines.append(f"    {ceiling_line(ceiling)}")
    if res.rrd:
        worst = (f"worst held-out trial: {res.featured} ({res.queue.get(res.featured, '')}); " if res.featured else "")
        lines.append(f"review: {worst}open it with `slipviz open {res.rrd}` (every trial is there, the held-out "
                     "ones ranked first)")
    if not details:
        lines.append("per condition, frame AUROC and the ceiling: `slipviz demo --details`")
    return lines
