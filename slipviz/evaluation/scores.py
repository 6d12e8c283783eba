"""Per-frame score tables (CSV or Parquet)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from slipviz.atomic import atomic_write_bytes
from slipviz.features.dataset import FeatureTable


def split_column(detector, table: FeatureTable) -> np.ndarray:
    """Which split each row was in when the model was trained: train / validation / test.

    The split is rebuilt from the model's training context (protocol, seed,
    condition). Rows of other conditions are "other"; "unknown" everywhere when
    the rebuilt split does not match the model (another dataset) or the model
    has no context.
    """
    from slipviz.evaluation.threshold import model_split

    column = np.full(len(table), "unknown", dtype=object)
    context = getattr(detector, "training_context_", {}) or {}
    if not context:
        return column.astype(str)
    condition = context.get("condition")
    rows = np.ones(len(table), bool) if condition in (None, "all") else table.condition == condition
    if not rows.any():
        return column.astype(str)
    split, notes = model_split(table.select(rows), detector)
    if notes:
        return column.astype(str)
    part = np.full(int(rows.sum()), "unused", dtype=object)  # the paper split leaves no normal row unused; trial splits neither
    part[split.train], part[split.val], part[split.test] = "train", "validation", "test"
    column[:] = "other"
    column[rows] = part
    return column.astype(str)


def side_scores(detector, features) -> dict[str, np.ndarray]:
    """The scores beside the detector's own: SAP and reconstruction error, or a fused model's per-member surprises.

    A fused model (model/fusion.py) has no SAP of its own: ``surprise_<member>`` is each member's calibrated
    surprise (-log tail probability under its validation normal scores), which sensor fired.
    """
    members = getattr(detector, "member_surprises", None)
    if members is not None:
        return {f"surprise_{name}": values for name, values in members(features).items()}
    return {kind: detector.score_samples(features, kind=kind) for kind in ("sap", "recon")}


def score_table(detector, table: FeatureTable) -> dict[str, np.ndarray]:
    """Columns: trial, split, stamp, times, label, NAP / SAP / reconstruction scores (a fused model: per-member surprises), alarm."""
    sub = table.with_modalities(detector.modalities)
    nap = detector.score_samples(sub.features)
    return {
        "trial_id": sub.trial_id,
        "split": split_column(detector, sub),
        "stamp_ns": sub.stamp_ns,
        "t_s": sub.t_s,
        "t_drop_s": sub.t_drop_s,
        "object": sub.object,
        "pattern": sub.pattern,
        "condition": sub.condition,
        "label": sub.label,
        "nap": nap,
        **side_scores(detector, sub.features),
        "threshold": np.full(len(nap), detector.threshold_),
        "alarm": (nap > detector.threshold_).astype(np.int8),
    }


SCORE_FORMATS = (".csv", ".parquet")


def check_scores_path(path: Path | str) -> Path:
    """A scores file name with a known format: a typo (.parqet) would otherwise get CSV under the wrong name."""
    from slipviz.errors import SlipvizError

    path = Path(path)
    if path.suffix.lower() not in SCORE_FORMATS:
        raise SlipvizError(f"{path}: unknown scores format {path.suffix or '(no extension)'!r}; "
                           f"name the file .csv or .parquet, e.g. {path.parent / (path.stem + '.csv')}")
    return path


def write_scores(columns: dict[str, np.ndarray], path: Path | str) -> None:
    path = check_scores_path(path)
    if path.suffix.lower() == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        buf = pa.BufferOutputStream()
        pq.write_table(pa.table({k: np.asarray(v) for k, v in columns.items()}), buf)
        atomic_write_bytes(path, buf.getvalue().to_pybytes())
        return
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(columns)
    writer.writerows(zip(*(np.asarray(v).tolist() for v in columns.values())))
    atomic_write_bytes(path, text.getvalue().encode())
