"""Tuning and counting alarm policies on validation trials (the rule itself: slipviz/model/policy.py).

Counting, one documented way (the same as ``metrics.trial_events`` on these
pulses): a *false alarm* is an alarm on a tick of normal operation, i.e.
before the drop (t_drop_s < 0, or the whole trial when it has no drop), per
minute of normal operation (the number of such ticks x 0.1 s). A drop is
*detected* when an alarm fires within the slip window, 0 <= t_drop_s <=
``window_s`` (0.5 s); the delay is that alarm's t_drop_s.

`tune` picks the policy on validation trials only: among a grid it keeps those
within the false-alarm budget (default 1 per minute) and takes the one with
the most drops detected (ties: fewer false alarms, shorter median delay,
simpler, higher threshold). The policy that never fires is always in the
grid, so the budget is met on the tuning trials by construction.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from slipviz.features.sync import ABNORMAL_WINDOW_NS
from slipviz.model.policy import POLICY_KIND, POLICY_VERSION, TICK_S, AlarmPolicy, AlarmStream, PolicyError, _trial_rows

WINDOW_S = ABNORMAL_WINDOW_NS / 1e9  # the slip window: a drop counts as detected by an alarm within it
__all__ = ["AlarmPolicy", "AlarmStream", "PolicyError", "POLICY_KIND", "POLICY_VERSION", "TICK_S", "WINDOW_S",
           "EventCounts", "Episodes", "Tuned", "evaluate", "tune", "detection_at_budget", "candidate_thresholds"]


# ---------------------------------------------------------------- events


@dataclass(frozen=True)
class EventCounts:
    drops: int  # trials with a slip window
    detected: int  # alarm within [drop, drop + window_s]
    false_alarms: int  # alarms before the drop
    normal_min: float  # minutes of normal operation counted over
    delays_s: tuple[float, ...] = field(default=(), repr=False)

    @property
    def detection_rate(self) -> float:
        return self.detected / self.drops if self.drops else float("nan")

    @property
    def false_alarms_per_min(self) -> float:
        return self.false_alarms / self.normal_min if self.normal_min else float("nan")

    @property
    def delay_median_s(self) -> float:
        return float(np.median(self.delays_s)) if self.delays_s else float("nan")

    @property
    def delay_p90_s(self) -> float:
        return float(np.quantile(self.delays_s, 0.9)) if self.delays_s else float("nan")

    def as_dict(self) -> dict[str, float]:
        return {
            "drops": self.drops, "detected": self.detected, "detection_rate": self.detection_rate,
            "false_alarms": self.false_alarms, "normal_min": self.normal_min,
            "false_alarms_per_min": self.false_alarms_per_min,
            "delay_median_s": self.delay_median_s, "delay_p90_s": self.delay_p90_s,
        }


class Episodes:
    """Rows of several trials (time order within each) prepared once for fast event counting."""

    def __init__(self, trial_id: Any, t_drop_s: Any, window_s: float = WINDOW_S, tick_s: float = TICK_S):
        self.trial_id = np.asarray(trial_id)
        self.t_drop_s = np.asarray(t_drop_s, dtype=np.float64)
        self.rows = list(_trial_rows(self.trial_id, len(self.trial_id)))
        self.window_s = window_s
        has_drop = np.isfinite(self.t_drop_s)
        self.normal = ~(self.t_drop_s >= 0)  # before the drop, or no drop at all
        self.in_window = has_drop & (self.t_drop_s >= -1e-9) & (self.t_drop_s <= window_s + 1e-9)
        self.normal_min = float(self.normal.sum() * tick_s / 60.0)
        self.trial_index = np.empty(len(self.trial_id), np.int64)
        for j, rows in enumerate(self.rows):
            self.trial_index[rows] = j
        self.drop_trials = np.zeros(len(self.rows), bool)
        np.logical_or.at(self.drop_trials, self.trial_index[self.in_window], True)

    def count(self, alarm: np.ndarray) -> EventCounts:
        alarm = np.asarray(alarm, bool)
        hits = alarm & self.in_window
        first = np.full(len(self.rows), np.inf)
        np.minimum.at(first, self.trial_index[hits], self.t_drop_s[hits])
        detected = np.isfinite(first) & self.drop_trials
        return EventCounts(
            drops=int(self.drop_trials.sum()), detected=int(detected.sum()),
            false_alarms=int((alarm & self.normal).sum()), normal_min=self.normal_min,
            delays_s=tuple(float(d) for d in first[detected]),
        )


def evaluate(policy: AlarmPolicy, scores: Any, trial_id: Any, t_drop_s: Any, window_s: float = WINDOW_S) -> EventCounts:
    episodes = Episodes(trial_id, t_drop_s, window_s, policy.tick_s)
    return episodes.count(policy.alarms(scores, trial_id))


# ---------------------------------------------------------------- tuning

#: (k, n) pairs and refractory times (s) searched by default.
DEFAULT_KN: tuple[tuple[int, int], ...] = ((1, 1), (2, 2), (2, 3), (3, 3), (3, 4), (3, 5))
DEFAULT_REFRACTORY_S: tuple[float, ...] = (0.1, 1.0, 3.0)


@dataclass(frozen=True)
class Tuned:
    policy: AlarmPolicy
    counts: EventCounts
    table: list[dict[str, Any]]  # the trade-off: best detection reachable per false-alarm rate
    budget_per_min: float

    def format_table(self) -> str:
        lines = [f"{'FA/min':>7s} {'detected':>9s} {'median s':>9s} {'p90 s':>6s}  policy"]
        for row in self.table:
            lines.append(
                f"{row['false_alarms_per_min']:7.2f} {row['detection_rate']:9.1%} {_seconds(row['delay_median_s'], 9)} "
                f"{_seconds(row['delay_p90_s'], 6)}  {row['policy']}"
            )
        return "\n".join(lines)


def _seconds(value: float, width: int) -> str:
    """A delay in a table column; "-" where nothing was detected (no delay), not "nan"."""
    return f"{value:{width}.2f}" if math.isfinite(value) else f"{'-':>{width}s}"


def candidate_thresholds(normal_scores: np.ndarray, slip_scores: np.ndarray | None = None, n: int = 40) -> np.ndarray:
    """Thresholds worth trying: upper quantiles of the normal scores, the slip scores just below them, inf."""
    normal_scores = np.asarray(normal_scores, float)
    values = [np.quantile(normal_scores, np.linspace(0.5, 1.0, n))]
    if slip_scores is not None and len(slip_scores):
        slip = np.unique(np.asarray(slip_scores, float))
        if len(slip) > n:
            slip = slip[np.linspace(0, len(slip) - 1, n).round().astype(int)]
        values.append(np.nextafter(slip, -np.inf))  # alarm = score > t: just below a slip score
    values.append([np.inf])
    t = np.unique(np.concatenate(values))
    return t[t >= np.quantile(normal_scores, 0.5)]


def tune(
    scores: Any,
    trial_id: Any,
    t_drop_s: Any,
    budget_per_min: float = 1.0,
    kn: Sequence[tuple[int, int]] = DEFAULT_KN,
    refractory_s: Sequence[float] = DEFAULT_REFRACTORY_S,
    hysteresis: bool = True,
    thresholds: Sequence[float] | None = None,
    window_s: float = WINDOW_S,
    tick_s: float = TICK_S,
) -> Tuned:
    """Grid search on tuning (validation) trials; see the module doc for the choice rule."""
    scores = np.asarray(scores, dtype=np.float64)
    episodes = Episodes(trial_id, t_drop_s, window_s, tick_s)
    if thresholds is None:
        thresholds = candidate_thresholds(scores[episodes.normal], scores[episodes.in_window])
    thresholds = np.asarray(thresholds, float)
    normal_scores = scores[episodes.normal]
    # hysteresis levels as quantiles of the normal scores: re-arm once the score is back in the bulk
    rearm_levels: list[float | None] = [None]
    if hysteresis and len(normal_scores):
        rearm_levels += [float(np.quantile(normal_scores, 0.5))]
    rows: list[tuple[tuple, AlarmPolicy, EventCounts]] = []
    for k, n in kn:
        for refr in refractory_s:
            ticks = max(1, int(round(refr / tick_s)))
            for rearm in rearm_levels:
                for t in thresholds:
                    if rearm is not None and rearm > t:
                        continue
                    policy = AlarmPolicy(float(t), k, n, ticks, rearm, tick_s)
                    counts = episodes.count(policy.alarms(scores, trial_id))
                    rows.append((_rank(counts, policy), policy, counts))
    feasible = [r for r in rows if not counts_over(r[2], budget_per_min)]
    best = min(feasible, key=lambda r: r[0])  # the never-firing policy (inf) is always feasible
    return Tuned(best[1], best[2], _tradeoff(rows), budget_per_min)


def counts_over(counts: EventCounts, budget_per_min: float) -> bool:
    if counts.normal_min == 0:
        return False
    return counts.false_alarms > budget_per_min * counts.normal_min + 1e-9


def _rank(counts: EventCounts, policy: AlarmPolicy) -> tuple:
    delay = counts.delay_median_s if counts.delays_s else math.inf
    return (-counts.detected, counts.false_alarms, delay, policy.n, policy.k, -policy.refractory_ticks,
            policy.rearm_below is not None, -policy.threshold)


def _tradeoff(rows, levels: Sequence[float] = (0.0, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, math.inf)) -> list[dict[str, Any]]:
    """Best policy at each false-alarm budget: detection reachable vs false alarms per minute."""
    table = []
    for level in levels:
        feasible = [r for r in rows if not counts_over(r[2], level)] if math.isfinite(level) else rows
        if not feasible:
            continue
        _, policy, counts = min(feasible, key=lambda r: r[0])
        entry = {"budget_per_min": level, **counts.as_dict(), "policy": policy.describe(), "params": policy.to_dict()}
        if table and table[-1]["policy"] == entry["policy"]:
            continue
        table.append(entry)
    return table


def detection_at_budget(scores: Any, trial_id: Any, t_drop_s: Any, budget_per_min: float = 1.0, **kwargs) -> EventCounts:
    """Oracle figure (tuned on the same rows): the best detection reachable within the budget; for reports."""
    return tune(scores, trial_id, t_drop_s, budget_per_min, **kwargs).counts
