"""Evaluation results as an .rrd: ROC series, histograms, tables; read back and checked."""

from __future__ import annotations

import subprocess

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from slipviz.evaluation.report import Result
from slipviz.viz.report import FPR_TIMELINE, ROC_POINTS, log_report, roc_on_grid


def make_result(modalities, seed: int, separation: float) -> Result:
    rng = np.random.default_rng(seed)
    n = 400
    label = (np.arange(n) % 8 == 0).astype(np.int8)
    score = np.exp(rng.normal(0, 1, n) + separation * label)
    objects = np.where(np.arange(n) % 2 == 0, "book", "eraser")
    return Result(
        modalities=modalities, condition="moving", protocol="trial", threshold=float(np.quantile(score[label == 0], 0.9)),
        score=score, label=label, trial_id=np.array([f"t{i // 40}" for i in range(n)]), object=objects,
        pattern=np.full(n, "forward"), row_condition=np.full(n, "moving"), t_drop_s=np.zeros(n),
    )


def entity_batches(path, entity: str, static: bool):
    out = []
    for chunk in RrdReader(path).stream().filter(content=entity, is_static=static).to_chunks():
        batch = chunk.to_record_batch()
        if batch.schema.metadata[b"rerun:entity_path"].decode() == entity:
            out.append(batch)
    return pa.Table.from_batches(out) if out else None


def test_report_round_trip(tmp_path):
    rr.set_strict_mode(True)
    results = [make_result(("hand_rgb", "head_depth", "ft", "mic"), 0, 3.0), make_result(("ft",), 1, 0.5)]
    path = log_report(results, tmp_path / "report.rrd")
    assert path.exists() and [p.name for p in tmp_path.iterdir()] == ["report.rrd"]
    done = subprocess.run(["rerun", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr

    roc = entity_batches(path, "/report/roc/multimodal_moving_trial", static=False)
    assert roc.num_rows == ROC_POINTS
    tpr = np.array(roc.column("Scalars:scalars").to_pylist())[:, 0]
    order = np.argsort(roc.column(FPR_TIMELINE).to_numpy())
    tpr = tpr[order]
    assert np.all(np.diff(tpr) >= 0) and tpr[-1] == 1.0
    # area under the logged curve ~ the reported AUROC
    assert np.trapezoid(tpr, dx=1 / (ROC_POINTS - 1)) == pytest.approx(results[0].metrics()["auroc"], abs=0.01)

    hist = entity_batches(path, "/report/scores/force-torque_moving_trial/slip", static=True)
    assert hist.num_rows == 1 and "BarChart:values" in hist.column_names
    table = entity_batches(path, "/report/tables/per_object", static=True)
    text = table.column("TextDocument:text").to_pylist()[0]
    text = text[0] if isinstance(text, list) else text
    assert "| multimodal_moving_trial | book |" in text and "| force-torque_moving_trial | eraser |" in text


def test_roc_grid_one_class_is_none():
    assert roc_on_grid(np.zeros(5), np.arange(5.0)) is None
    tpr = roc_on_grid(np.array([0, 0, 1, 1]), np.array([0.1, 0.2, 0.8, 0.9]))
    assert tpr[0] == 1.0 and len(tpr) == ROC_POINTS  # perfect separation: full TPR at zero FPR


def test_empty_results_one_line(tmp_path):
    from slipviz.errors import SlipvizError

    with pytest.raises(SlipvizError, match="no evaluation results"):
        log_report([], tmp_path / "r.rrd")
