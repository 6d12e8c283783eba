"""A trained model judged where it will be used: on a dataset it never saw (a new session, a new robot day).

`evaluate_model` scores every trial of the dataset whole, with the model's own
threshold and stored alarm policy, nothing refitted: frame AUROC, drops
detected within 0.5 s, false alarms per minute of normal operation and the
minutes counted over, per condition too. Trials the model trained or was tuned
on are left out and named (their scores are in-sample); trials it tested on
stay in, since they are unseen by it.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from slipviz.errors import warn
from slipviz.evaluation.experiment import longest_trial_s, score_rows
from slipviz.evaluation.report import Result
from slipviz.features.dataset import DatasetError, FeatureTable, listed


def seen_trials(detector, table: FeatureTable) -> list[str]:
    """The dataset's trials the model trained or was tuned on (by the ids its training context stored)."""
    trials = (detector.training_context_ or {}).get("trials") or {}
    seen = set(map(str, trials.get("train", ()))) | set(map(str, trials.get("validation", ())))
    return [t for t in table.trials() if t in seen]


#: trials this much longer than the longest the model was fitted and tuned on get a warning
LONGER_THAN_TRAINED = 1.5
#: what to do about it (`evaluate` and `live` say it the same way)
LONGER_FIX = "expect more false alarms late in a trial; train on trials as long as the robot carries"


def trained_trial_s(detector) -> float:
    """How long the longest trial the model was fitted and tuned on ran (0: a model saved before the record)."""
    return float((getattr(detector, "training_context_", None) or {}).get("longest_trial_s") or 0.0)


def runs_longer_than_trained(trained_s: float, seconds: float) -> bool:
    """Whether carrying for `seconds` lies well past `trained_s`, the longest trial a model's alarm policy was tuned
    on (0: unknown): on generated data a learned member's false alarms rose past it (docs/learning-from-labels.md,
    "When in a trial they come")."""
    return bool(trained_s) and seconds > LONGER_THAN_TRAINED * trained_s


def longer_problem(ran: str, trained_s: float) -> str:
    """The one sentence `evaluate`, `replay` and `live` give for `ran` ("its trials run up to 62 s") past
    `trained_s`."""
    return (f"{ran}, longer than any trial the model was fitted and tuned on ({trained_s:.1f} s): its alarm policy "
            "was never tuned on carrying that long")


def longer_than_trained(detector, table: FeatureTable, source: str = "dataset") -> str | None:
    """A warning when `table`'s trials run well past the longest the model was fitted and tuned on; None when
    they do not, or the model predates the record."""
    trained, longest = trained_trial_s(detector), longest_trial_s(table, np.ones(len(table), bool))
    if not runs_longer_than_trained(trained, longest):
        return None
    return warn(source, longer_problem(f"its trials run up to {longest:.0f} s", trained), LONGER_FIX)


#: a dataset whose normal rows' window features leave the model's training range this many times as often as its
#: validation trials' did gets a warning: on the authors' tables (models of 1, 2 or 3 tables, each judged on the
#: others, seeds 0 and 1) the 6 judged tables over it had 3.0-23.4 false alarms a minute, 5 of the 50 under it
#: 1.1-2.8 (docs/learning-from-labels.md, "A session outside the range the model learned on")
OUTSIDE_RATIO = 3.5
OUTSIDE_FIX = "expect more false alarms than its policy was tuned for: label drops here and retrain with them"


def outside_problem(outside) -> str:
    """The sentence `evaluate` gives for a `learned.OutsideRange` over `OUTSIDE_RATIO`."""
    most = ", ".join(f"{name} {share:.1%}" for name, share in list(outside.features.items())[:3])
    return (f"its window features leave the range the model learned on {outside.ratio:.1f}x as often as on its "
            f"{outside.on} trials ({outside.share:.2%} of values; most: {most})")


def outside_trained_range(detector, table: FeatureTable, source: str = "dataset"):
    """The model's `outside_range` on the trials of `table` it never trained or tuned on, counted on their rows
    not labelled a slip (the reference is the validation trials' normal rows: a slip leaves the range by design),
    warned about when over `OUTSIDE_RATIO` (`evaluate`, `score`); None for a model without a record of its range
    (the paper's, or saved before the record) or when every trial trained or tuned it."""
    unseen = ~np.isin(table.trial_id, seen_trials(detector, table))
    if not unseen.any():
        return None
    sub = table.select(unseen) if not unseen.all() else table
    outside = detector.outside_range(sub.features, sub.trial_id, counted=sub.label != 1)
    if outside is not None and outside.ratio > OUTSIDE_RATIO:
        warn(source, outside_problem(outside), OUTSIDE_FIX)
    return outside


#: ticks a session must have had online before `RangeWatch` judges it (one minute at 10 Hz), and how often it
#: judges it after that (every 5 s: the counting is per tick, the judging need not be)
WATCH_TICKS, WATCH_EVERY_TICKS = 600, 50


class RangeWatch:
    """A session's ticks online (`replay`, `live`): their window features' out-of-range counts trial by trial, and
    one sentence (`outside_problem`) to ``say`` once at least `WATCH_TICKS` ticks leave the range over
    `OUTSIDE_RATIO` (the caller adds `OUTSIDE_FIX` in its own way: a warning, a printed line)."""

    def __init__(self, detector, say: Callable[[str], None]):
        self.detector, self.say = detector, say
        self.said = False
        self._done: tuple[Any, int] = (0, 0)  # the trials before the current one: outside counts and ticks, summed
        self._trial: Any = None
        self._current: tuple[np.ndarray, int] | None = None
        self._judged = -1  # the last WATCH_EVERY_TICKS step judged

    def update(self, trial: Any, counts: tuple[np.ndarray, int] | None) -> None:
        """``counts``: `OnlineDetector.outside_counts()` of ``trial`` (any object, one per trial) so far."""
        if counts is None or self.said:
            return
        if trial is not self._trial and self._current is not None:
            self._done = (self._done[0] + self._current[0], self._done[1] + self._current[1])
        self._trial, self._current = trial, counts
        outside, ticks = self._done[0] + counts[0], self._done[1] + counts[1]
        if ticks < WATCH_TICKS or ticks // WATCH_EVERY_TICKS == self._judged:
            return
        self._judged = ticks // WATCH_EVERY_TICKS
        report = self.detector.outside_report(outside, ticks)
        if report is not None and report.ratio > OUTSIDE_RATIO:
            self.said = True
            self.say(outside_problem(report))


def evaluate_model(detector, table: FeatureTable, source: str = "dataset") -> Result:
    """The model's test figures on the unseen trials of `table` (a `Result` of every such row, split "unseen")."""
    table.for_model(detector, source)
    longer_than_trained(detector, table, source)
    seen = seen_trials(detector, table)
    if seen:
        warn(source, f"{len(seen)} trial(s) trained or tuned this model ({listed(seen)})",
             "left out: their scores are in-sample")
    keep = ~np.isin(table.trial_id, seen)
    if not keep.any():
        raise DatasetError(f"{source}: every trial of this dataset trained or tuned the model; evaluate it on "
                           "recordings it never saw (another session)")
    result = score_rows(detector, table, keep, condition="all", protocol="trial")
    outside = outside_trained_range(detector, table, source)
    result.extra["evaluation"] = {"kind": "unseen", "source": str(source), "left_out": seen,
                                  "trials": len(set(table.trial_id[keep].tolist())),
                                  "outside_range": None if outside is None else {
                                      "share": outside.share, "reference": outside.reference,
                                      "ratio": outside.ratio, "features": outside.features}}
    return result
