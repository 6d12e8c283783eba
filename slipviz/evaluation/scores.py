"""Per-frame score tables (CSV or Parquet)."""

from __future__ import annotations

import csv
import io
import os
from functools import partial
from pathlib import Path

import numpy as np

from slipviz.atomic import atomic_write_bytes
from slipviz.features.dataset import FeatureTable


def split_column(detector, table: FeatureTable) -> np.ndarray:
    """Which split each row was in when the model was trained: train / validation / test.

    The split is the model's stored trials (threshold.model_split), or for older
    models rebuilt from its training context (protocol, seed, condition). Rows of other conditions are "other"; "unknown" everywhere when
    the rebuilt split does not match the model (another dataset) or the model
    has no context.
    """
    from slipviz.evaluation.threshold import model_split

    column = np.full(len(table), "unknown", dtype=object)
    context = detector.training_context_ or {}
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
    if split.protocol != "paper":
        # split by trial: a slip row is in its trial's part (a learned detector fitted the training trials' slip
        # rows, the policy was tuned on the validation trials' drops); the paper's per-row split keeps "unused"
        ids = table.trial_id[rows]
        of_trial = {t: name for name, trial_ids in split.trials(ids).items() for t in trial_ids}
        unused = np.flatnonzero(part == "unused")
        part[unused] = [of_trial.get(str(ids[i]), "unused") for i in unused]
    column[:] = "other"
    column[rows] = part
    return column.astype(str)


def side_scores(detector, features, trial_id=None) -> dict[str, np.ndarray]:
    """The scores beside the detector's own (`Detector.side_scores`): SAP and reconstruction error, or a fused
    model's per-member surprises (``surprise_<member>``: which sensor fired), none for a learned model."""
    return detector.side_scores(features, trial_id)


#: trials per scoring task: enough rows that a task costs more than sending it
TRIALS_PER_TASK = 8
#: with --workers 0 (all cores), fewer tasks than this per worker are scored here: a worker's start (torch, the
#: model) costs about what scoring 100 trials does
MIN_TASKS_PER_AUTO_WORKER = 12
#: trials per Parquet partition file of a score folder
TRIALS_PER_PART = 1000


def trial_runs(trial_id: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of each run of equal trial ids, in row order (a dataset holds each trial's rows together)."""
    if len(trial_id) == 0:
        return []
    change = np.flatnonzero(trial_id[1:] != trial_id[:-1]) + 1
    bounds = [0, *change.tolist(), len(trial_id)]
    return list(zip(bounds[:-1], bounds[1:]))


def _score_trials(detector, trials: list[dict[str, np.ndarray]]) -> list[dict[str, np.ndarray]]:
    """The detector's score and its side scores of each trial's rows, one trial at a time (a worker's task)."""
    out = []
    for features in trials:
        trial_id = np.zeros(len(next(iter(features.values()))), np.int8)  # one trial: one id (a context-lag model's history)
        score = np.asarray(detector.score_samples(features, trial_id=trial_id))
        out.append({"nap": score, **side_scores(detector, features, trial_id),
                    "policy_alarm": detector.policy.alarms(score, trial_id).astype(np.int8)})
    return out


def score_table(detector, table: FeatureTable, engine=None, on_progress=None,
                model_path: Path | str | None = None, source: str = "dataset") -> dict[str, np.ndarray]:
    """Columns: trial, split, stamp, times, label, NAP / SAP / reconstruction scores (a fused model: per-member
    surprises), alarm (each tick over the threshold) and policy_alarm (each onset of the stored alarm policy).

    Each trial is scored on its own, on one thread (in `engine`'s workers, each
    loading the model once: from `model_path` when given, a file every node
    must see, else sent to it; default: here), then the trials are concatenated
    in order: the scores are the same for any number of workers.
    `on_progress(trial, total)` after each task. A table the model cannot read is a DatasetError naming `source`.
    """
    from slipviz.engine import SERIAL, run_tasks, shared
    from slipviz.model.contract import load_model

    sub = table.for_model(detector, source)
    split = split_column(detector, sub)  # first: a model whose training context is foreign fails before any scoring
    runs = trial_runs(sub.trial_id)
    chunks = [runs[i : i + TRIALS_PER_TASK] for i in range(0, len(runs), TRIALS_PER_TASK)]
    items = [[{m: v[a:b] for m, v in sub.features.items()} for a, b in chunk] for chunk in chunks]
    step = None
    if on_progress is not None:
        step = lambda i, _: on_progress(sub.trial_id[chunks[i][-1][0]], len(chunks))  # noqa: E731
    engine = engine or SERIAL
    setup = partial(load_model, str(model_path)) if model_path is not None else shared(detector)
    done = run_tasks(_score_trials, items, engine, setup=setup, on_result=step,
                     min_items_per_worker=1 if engine.workers else MIN_TASKS_PER_AUTO_WORKER)
    parts = [p for chunk in done for p in chunk]
    scores = {kind: np.concatenate([p[kind] for p in parts]) for kind in parts[0]} if parts else {"nap": np.zeros(0)}
    nap = scores["nap"]
    return {
        "trial_id": sub.trial_id,
        "split": split,
        "stamp_ns": sub.stamp_ns,
        "t_s": sub.t_s,
        "t_drop_s": sub.t_drop_s,
        "object": sub.object,
        "pattern": sub.pattern,
        "condition": sub.condition,
        "label": sub.label,
        "nap": nap,
        **{kind: values for kind, values in scores.items() if kind not in ("nap", "policy_alarm")},
        "threshold": np.full(len(nap), detector.threshold_),
        "alarm": (nap > detector.threshold_).astype(np.int8),  # each tick over the threshold (the paper's rule)
        # 1 at each alarm onset of the model's stored policy (k of n, refractory): the alarms the robot raises
        "policy_alarm": scores["policy_alarm"] if "policy_alarm" in scores else np.zeros(len(nap), np.int8),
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


def is_parquet_folder(path: Path | str) -> bool:
    """A score output ending in a separator (`-o DIR/`) asks for a folder of Parquet partitions; a folder named
    without one is refused like any other folder in place of a file (it may be a typo)."""
    return str(path).endswith(("/", os.sep))


def _parquet_bytes(columns: dict[str, np.ndarray]) -> bytes:
    import pyarrow as pa
    import pyarrow.parquet as pq

    buf = pa.BufferOutputStream()
    pq.write_table(pa.table({k: np.asarray(v) for k, v in columns.items()}), buf)
    return buf.getvalue().to_pybytes()


def write_scores(columns: dict[str, np.ndarray], path: Path | str) -> list[Path]:
    """Scores as CSV, one .parquet, or a folder of Parquet partitions (part-00000.parquet, ... of whole trials,
    in row order: `pyarrow.parquet.read_table(folder)` is the one-file table); returns the files written."""
    if is_parquet_folder(path):
        folder = Path(path)
        runs = trial_runs(np.asarray(columns["trial_id"]))
        files = []
        for k, first in enumerate(range(0, max(len(runs), 1), TRIALS_PER_PART)):
            group = runs[first : first + TRIALS_PER_PART]
            a, b = (group[0][0], group[-1][1]) if group else (0, 0)
            files.append(folder / f"part-{k:05d}.parquet")
            atomic_write_bytes(files[-1], _parquet_bytes({name: np.asarray(v)[a:b] for name, v in columns.items()}))
        for old in set(folder.glob("part-*.parquet")) - set(files):  # partitions of an earlier, larger run
            old.unlink(missing_ok=True)
        return files
    path = check_scores_path(path)
    if path.suffix.lower() == ".parquet":
        atomic_write_bytes(path, _parquet_bytes(columns))
        return [path]
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(columns)
    writer.writerows(zip(*(np.asarray(v).tolist() for v in columns.values())))
    atomic_write_bytes(path, text.getvalue().encode())
    return [path]
