"""`slipviz threshold`: candidate thresholds of a model on its validation rows, and choosing one."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich import box
from rich.table import Table

from slipviz.cli.app import app, err, out


def _f(value: float, digits: int = 3) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _g(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{value:.5g}"


@app.command("threshold", rich_help_panel="2. Detector")
def threshold_command(
    model: Annotated[Path, typer.Argument(help="Trained model file.")],
    dataset: Annotated[Path, typer.Option("--dataset", "-d", help="Dataset (.npz) the model was trained on.")],
    quantile: Annotated[Optional[float], typer.Option("--quantile", help="Threshold = this quantile of the validation normal scores (paper: 0.9).")] = None,
    fpr: Annotated[Optional[float], typer.Option("--fpr", help="Threshold giving this frame false-positive rate on validation normal rows.")] = None,
    best_f1_on: Annotated[Optional[str], typer.Option("--best-f1-on", help="'validation': the threshold with the best frame F1 on the validation rows.")] = None,
    max_fa: Annotated[Optional[float], typer.Option("--max-false-alarms-per-min", help="Tune the alarm policy (k of n ticks over a threshold, refractory time, re-arm level) on the validation trials for the most drops detected within 0.5 s at no more than this many false alarms per minute. False alarms = alarm onsets during normal operation (before the drop), per minute of it.")] = None,
    apply: Annotated[bool, typer.Option("--apply", help="Save the chosen threshold (or, with --max-false-alarms-per-min, the alarm policy) in the model (the old one stays in its history).")] = False,
    force: Annotated[bool, typer.Option("--force", help="With --apply: save even when the dataset's split is not the model's.")] = False,
    plot: Annotated[Optional[Path], typer.Option("--plot", help="Write a PNG: precision/recall/F1 and false alarms per minute vs threshold.")] = None,
    protocol: Annotated[Optional[str], typer.Option("--protocol", help="Split the model was trained with: trial (default) or paper.")] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Split seed (default: the model's seed).")] = None,
    condition: Annotated[Optional[str], typer.Option("--condition", help="The condition the model was trained on, if only one.")] = None,
) -> None:
    """Show what thresholds cost (false alarms per minute) and buy (recall, delay); choose and optionally apply one."""
    from slipviz.evaluation.threshold import analyse, apply as apply_threshold, check_apply, plot as write_plot
    from slipviz.features.dataset import FeatureTable
    from slipviz.model.contract import load_model

    if plot is not None:  # before any work: the table was printed, then the path refused
        from slipviz.atomic import check_output_file
        from slipviz.errors import SlipvizError

        if plot.suffix.lower() != ".png":
            raise SlipvizError(f"--plot {plot}: the plot is a PNG; give a file name ending in .png")
        check_output_file(plot, "plot", "threshold.png")
    detector = load_model(model)
    table = FeatureTable.load(dataset)
    result = analyse(detector, table, quantile=quantile, fpr=fpr, best_f1_on=best_f1_on, protocol=protocol, seed=seed,
                     condition=condition, max_false_alarms_per_min=max_fa, source=str(dataset))
    if apply:
        check_apply(result, model, force=force)  # refused: that one line, not a table and a warning before it
    for line in result.warnings:
        err.print(f"warning: {line}", markup=False, soft_wrap=True)
    rows = result.tuning
    table_view = Table(title=f"{model.name}: thresholds on {rows.normal} normal + {rows.slip} slip rows of {rows.trials} "
                             f"validation trial(s) ({result.split})", box=box.SIMPLE_HEAD, pad_edge=False)
    # short headers so the table fits 80 columns (frame FPR on these rows is 1 - val q); the caption spells them out
    for column in ("", "NAP thr", "val q", "prec", "recall", "F1", "FA/min", "delay s", "found"):
        table_view.add_column(column, justify="left" if not column else "right", no_wrap=True)
    table_view.caption = ("val q: share of validation normal scores at or below it; FA/min: false alarms per minute "
                          "of normal operation; delay s: median detection delay; found: slips detected")
    for c in result.candidates:
        style = "bold" if c.name == "chosen" else ("dim" if c.name.startswith("q") else None)
        table_view.add_row(c.name, _g(c.threshold), _f(c.quantile, 3), _f(c.precision), _f(c.recall), _f(c.f1),
                           _f(c.false_alarms_per_min, 1), _f(c.delay_median_s, 2),
                           f"{c.detected}/{c.trials}" if c.trials else "-", style=style)
    out.print(table_view)
    out.print(f"rows: {rows.description}", markup=False, soft_wrap=True)
    out.print(f"chosen: {_g(result.chosen.threshold)} by {result.method} (current {_g(result.current.threshold)})",
              markup=False, soft_wrap=True)
    if result.test is not None:
        t, c, tr = result.test, result.test_current, result.test_rows
        out.print(
            f"test ({tr.normal} normal + {tr.slip} slip rows of {tr.trials} trials, reported only): "
            f"F1 {_f(t.f1)} (current {_f(c.f1)}), recall {_f(t.recall)}, precision {_f(t.precision)}, "
            f"{_f(t.false_alarms_per_min, 2)} false alarms/min (current {_f(c.false_alarms_per_min, 2)}), "
            f"median delay {_f(t.delay_median_s, 2)} s",
            markup=False, soft_wrap=True,
        )
    if result.policy is not None:
        tuned = result.policy
        out.print(f"alarm policies on the validation trials (best detection within 0.5 s per false-alarm rate; "
                  f"false alarms = alarm onsets of normal operation per minute):\n{tuned.format_table()}", markup=False)
        out.print(f"chosen policy: {tuned.policy.describe()} (<= {tuned.budget_per_min:g} false alarms/min on validation: "
                  f"{tuned.counts.detected}/{tuned.counts.drops} drops, {tuned.counts.false_alarms_per_min:.2f}/min over "
                  f"{tuned.counts.normal_min:.1f} min)", markup=False, soft_wrap=True)
        if result.policy_test is not None:
            t = result.policy_test
            out.print(f"test trials at it (reported only): {t.detected}/{t.drops} drops detected within 0.5 s, median delay "
                      f"{_f(t.delay_median_s, 2)} s, {_f(t.false_alarms_per_min, 2)} false alarms/min over {t.normal_min:.1f} min",
                      markup=False, soft_wrap=True)
    if plot is not None:
        out.print(f"wrote {write_plot(result, plot)}", markup=False, soft_wrap=True)
    if apply:
        apply_threshold(detector, result, model, force=force)
        if result.policy is not None:
            out.print(f"{model}: alarm policy {result.policy.policy.describe()} saved", markup=False, soft_wrap=True)
        else:
            out.print(f"{model}: threshold {_g(result.chosen.threshold)} saved (was {_g(result.current.threshold)}; "
                      f"{len(detector.threshold_history_)} entries in its history)", markup=False, soft_wrap=True)
    else:
        chosen = "alarm policy" if result.policy is not None else "threshold"
        out.print(f"nothing written: add --apply to save the chosen {chosen} in the model", markup=False)
