"""Frame-level and event-level metrics.

Frame level uses scikit-learn (ROC AUC, average precision, PR curve): well
tested, and its edge cases (ties, a single class) are handled the same way
everywhere. The authors' AUPRC is the trapezoid under the PR curve, which
overestimates average precision; both are reported, labelled.

Event level is per trial: a slip counts as detected when an alarm fires in
[drop, drop + 0.5 s]; the delay is the first such alarm's time after the drop;
false alarms are alarm onsets (a tick over the threshold after one under it)
in the normal part, per minute of normal operation.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from sklearn.metrics import auc, average_precision_score, f1_score, precision_recall_curve, precision_score, recall_score, roc_auc_score

from slipviz.features.sync import TICK_NS

TICK_S = TICK_NS / 1e9


def false_alarms_per_min(false_alarms: int, normal_s: float) -> float:
    """Alarm onsets during normal operation per minute of it (NaN without normal operation): the one definition."""
    return false_alarms / (normal_s / 60.0) if normal_s > 0 else float("nan")


@dataclass(frozen=True)
class FrameMetrics:
    n: int
    n_abnormal: int
    auroc: float
    auprc_ap: float  # average precision (scikit-learn)
    auprc_trapezoid: float  # the authors' trapezoid under the PR curve
    f1: float
    precision: float
    recall: float

    def as_dict(self) -> dict:
        return asdict(self)


def frame_metrics(label: np.ndarray, score: np.ndarray, threshold: float) -> FrameMetrics:
    label = np.asarray(label).astype(int)
    score = np.asarray(score, float)
    predicted = (score > threshold).astype(int)
    both = 0 < label.sum() < len(label)
    if both:
        precision, recall, _ = precision_recall_curve(label, score)
        trapezoid = float(auc(recall, precision))
    nan = float("nan")
    return FrameMetrics(
        n=len(label),
        n_abnormal=int(label.sum()),
        auroc=float(roc_auc_score(label, score)) if both else nan,
        auprc_ap=float(average_precision_score(label, score)) if both else nan,
        auprc_trapezoid=trapezoid if both else nan,
        f1=float(f1_score(label, predicted, zero_division=0)),
        precision=float(precision_score(label, predicted, zero_division=0)),
        recall=float(recall_score(label, predicted, zero_division=0)),
    )


@dataclass(frozen=True)
class TrialEvent:
    trial_id: str
    has_slip: bool  # the trial has labelled slip rows
    detected: bool
    delay_s: float  # first alarm in the slip window, after the drop (NaN when missed)
    false_alarms: int  # alarm onsets before the drop
    normal_s: float  # seconds of normal operation


def trial_events(trial_id: np.ndarray, t_drop_s: np.ndarray, label: np.ndarray, alarm: np.ndarray) -> list[TrialEvent]:
    """Per trial: detected, delay, false alarms; rows must be in time order within each trial."""
    events = []
    for trial in dict.fromkeys(trial_id.tolist()):
        rows = trial_id == trial
        a, lab, t = alarm[rows].astype(bool), label[rows].astype(bool), t_drop_s[rows]
        hits = np.flatnonzero(a & lab)
        normal = ~lab & ~(t >= 0)  # before the drop (or the whole trial when there is none)
        onsets = a & ~np.concatenate([[False], a[:-1]])
        events.append(
            TrialEvent(
                trial_id=trial,
                has_slip=bool(lab.any()),
                detected=bool(len(hits)),
                delay_s=float(t[hits[0]]) if len(hits) else float("nan"),
                false_alarms=int((onsets & normal).sum()),
                normal_s=float(normal.sum() * TICK_S),
            )
        )
    return events


def event_summary(events: list[TrialEvent]) -> dict:
    with_slip = [e for e in events if e.has_slip]
    detected = [e for e in with_slip if e.detected]
    delays = np.array([e.delay_s for e in detected])
    return {
        "trials": len(with_slip),
        "detected": len(detected),
        "detection_rate": len(detected) / len(with_slip) if with_slip else float("nan"),
        "delay_median_s": float(np.median(delays)) if len(delays) else float("nan"),
        "delay_max_s": float(delays.max()) if len(delays) else float("nan"),
        "false_alarms": int(sum(e.false_alarms for e in events)),
        "false_alarms_per_min": false_alarms_per_min(sum(e.false_alarms for e in events), sum(e.normal_s for e in events)),
        "normal_min": sum(e.normal_s for e in events) / 60.0,
    }
