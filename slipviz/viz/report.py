"""Evaluation results as one Rerun recording: ROC curves, score histograms, per-object tables.

ROC curves are time series over a sequence timeline `fpr_permille` (the false
positive rate in 1/1000): a TimeSeriesView then draws them with the y axis up
and a legend, which a 2D view would not. Histograms of log10(NAP) for normal
and slip rows are BarCharts; tables are Markdown TextDocuments.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from slipviz.viz import entities as E
from slipviz.viz.rrdfile import saved_stream

FPR_TIMELINE = "fpr_permille"
REPORT_RECORDING_ID = "report"
HISTOGRAM_BINS = 40
ROC_POINTS = 1001  # fpr 0, 0.001, ..., 1


def result_name(result) -> str:
    parts = [result.row_name, result.condition, result.protocol]
    return E.safe_name("_".join(str(p) for p in parts if p))


def roc_on_grid(label: np.ndarray, score: np.ndarray) -> np.ndarray | None:
    """TPR at fpr = 0, 0.001, ..., 1 (step interpolation of the ROC); None with one class only."""
    from sklearn.metrics import roc_curve

    label = np.asarray(label).astype(int)
    if not 0 < label.sum() < len(label):
        return None
    fpr, tpr, _ = roc_curve(label, np.asarray(score, float))
    grid = np.linspace(0.0, 1.0, ROC_POINTS)
    # the best TPR reachable at or below each FPR
    index = np.searchsorted(fpr, grid, side="right") - 1
    return tpr[np.clip(index, 0, len(tpr) - 1)]


def per_object_markdown(results: Sequence) -> str:
    objects = sorted({str(o) for r in results for o in np.asarray(r.object).tolist()})
    lines = ["## Per object", "", "| model | object | rows | slip rows | AUROC | AUPRC (AP) | F1 |", "|---|---|---|---|---|---|---|"]
    for result in results:
        column = np.asarray(result.object).astype(str)
        for obj in objects:
            mask = column == obj
            if not mask.any():
                continue
            m = result.metrics(mask)
            cells = [result_name(result), obj, str(m["n"]), str(m["n_abnormal"])] + [_fmt(m[k]) for k in ("auroc", "auprc_ap", "f1")]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def summary_markdown(results: Sequence) -> str:
    lines = ["## Overall", "", "| model | threshold | rows | AUROC | AUPRC (AP) | AUPRC (trapezoid) | F1 |", "|---|---|---|---|---|---|---|"]
    for result in results:
        m = result.metrics()
        lines.append("| " + " | ".join([result_name(result), f"{result.threshold:.4g}", str(m["n"])]
                                       + [_fmt(m[k]) for k in ("auroc", "auprc_ap", "auprc_trapezoid", "f1")]) + " |")
    return "\n".join(lines) + "\n"


def _fmt(x) -> str:
    return "—" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.4f}"


def log_results(rec: rr.RecordingStream, results: Sequence) -> None:
    """Log every result into `rec`: ROC series, histograms, tables."""
    grid = np.arange(ROC_POINTS, dtype=np.int64)
    rec.log("/report/roc/chance", rr.SeriesLines(names=["chance"], colors=[0x9E9E9EFF], widths=[1.0]), static=True)
    rec.send_columns("/report/roc/chance", indexes=[rr.TimeColumn(FPR_TIMELINE, sequence=grid)],
                     columns=rr.Scalars.columns(scalars=grid / (ROC_POINTS - 1)))
    for result in results:
        name = result_name(result)
        tpr = roc_on_grid(result.label, result.score)
        if tpr is not None:
            auroc = result.metrics()["auroc"]
            rec.log(f"/report/roc/{name}", rr.SeriesLines(names=[f"{name} (AUROC {auroc:.3f})"]), static=True)
            rec.send_columns(f"/report/roc/{name}", indexes=[rr.TimeColumn(FPR_TIMELINE, sequence=grid)],
                             columns=rr.Scalars.columns(scalars=tpr))
        score = np.log10(np.maximum(np.asarray(result.score, float), 1e-12))
        label = np.asarray(result.label).astype(bool)
        edges = np.histogram_bin_edges(score, bins=HISTOGRAM_BINS)
        centres = (edges[:-1] + edges[1:]) / 2
        for part, mask, color in (("normal", ~label, 0x43A047FF), ("slip", label, 0xE53935FF)):
            counts, _ = np.histogram(score[mask], bins=edges)
            rec.log(f"/report/scores/{name}/{part}", rr.BarChart(counts, abscissa=centres, color=color), static=True)
    rec.log("/report/tables/overall", rr.TextDocument(summary_markdown(results), media_type="text/markdown"), static=True)
    rec.log("/report/tables/per_object", rr.TextDocument(per_object_markdown(results), media_type="text/markdown"), static=True)
    try:
        from slipviz.evaluation.report import table_markdown

        conditions = list(dict.fromkeys(str(r.condition) for r in results))
        protocols = list(dict.fromkeys(str(r.protocol) for r in results))
        text = "## Table II shape\n\n" + table_markdown(results, conditions, protocols)
        rec.log("/report/tables/table_ii", rr.TextDocument(text, media_type="text/markdown"), static=True)
    except (ImportError, KeyError):
        pass  # the evaluation table is a bonus; the rest of the report stands alone


def report_blueprint(results: Sequence) -> rrb.Blueprint:
    histograms = [rrb.BarChartView(origin=f"/report/scores/{result_name(r)}", name=f"log10 NAP: {result_name(r)}") for r in results]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/report/roc", name="ROC (x: false positive rate, 1/1000; y: true positive rate)",
                                   axis_y=rrb.ScalarAxis(range=(0.0, 1.0))),
                rrb.Tabs(*histograms, name="score distributions") if histograms else rrb.TextDocumentView(origin="/report/none"),
                row_shares=[3, 2],
            ),
            rrb.Tabs(
                rrb.TextDocumentView(origin="/report/tables/overall", name="overall"),
                rrb.TextDocumentView(origin="/report/tables/per_object", name="per object"),
                rrb.TextDocumentView(origin="/report/tables/table_ii", name="Table II"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=FPR_TIMELINE, state="collapsed"),
    )


def log_report(results: Sequence, path: Path | str) -> Path:
    """Write evaluation results as an .rrd (atomically) and return its path."""
    from slipviz.viz.view import ViewError

    results = list(results)
    if not results:
        raise ViewError(f"{path}: no evaluation results to report; run `slipviz ablate` first")
    target = Path(path)
    with saved_stream(target, REPORT_RECORDING_ID, blueprint=report_blueprint(results)) as rec:
        rec.send_recording_name(f"evaluation report ({len(results)} models)")
        log_results(rec, results)
    return target
