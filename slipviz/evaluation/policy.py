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
    #: a hybrid's: what its NAP channel did on these scores (evaluation/nap_channel.py NapChannelAccount)
    nap_channel: Any = None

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
    estimate: str = "empirical",
    margin: float = 1.0,
) -> Tuned:
    """Grid search on tuning (validation) trials; see the module doc for the choice rule.

    ``estimate="tail"``: a candidate's false-alarm rate is the larger of its onsets on the tuning trials and its
    family's `TailRate`, and it must stay within ``margin * budget_per_min``; each family (k, n, refractory,
    re-arm) then keeps its *lowest* such threshold (the most sensitive it may be), and the families are ranked
    as below. A few minutes of validation cannot show a rate of one per minute: the tail says where the
    normal scores are heading past their largest, and the margin leaves room for trials that were not seen.
    """
    if estimate not in ESTIMATES:
        raise PolicyError(f"alarm policy: estimate {estimate!r} is not one of {', '.join(ESTIMATES)}")
    if estimate == "tail":
        return _tune_tail(np.asarray(scores, dtype=np.float64), trial_id, t_drop_s, budget_per_min, kn, refractory_s,
                          hysteresis, thresholds, window_s, tick_s, margin)
    scores = np.asarray(scores, dtype=np.float64)
    episodes = Episodes(trial_id, t_drop_s, window_s, tick_s)
    if thresholds is None:
        thresholds = candidate_thresholds(scores[episodes.normal], scores[episodes.in_window])
    thresholds = np.asarray(thresholds, float)
    rows: list[tuple[tuple, AlarmPolicy, EventCounts]] = []
    for k, n, ticks, rearm in _families(kn, refractory_s, _rearm_levels(scores[episodes.normal], hysteresis), tick_s):
        for t in thresholds:
            if rearm is not None and rearm > t:
                continue
            policy = AlarmPolicy(float(t), k, n, ticks, rearm, tick_s)
            counts = episodes.count(policy.alarms(scores, trial_id))
            rows.append((_rank(counts, policy), policy, counts))
    feasible = [r for r in rows if not counts_over(r[2], budget_per_min)]
    best = min(feasible, key=lambda r: r[0])  # the never-firing policy (inf) is always feasible
    return Tuned(best[1], best[2], _tradeoff(rows), budget_per_min)


#: how `tune` counts a candidate's false alarms: "empirical" (the onsets on the tuning trials) or "tail" (the
#: larger of those and a tail estimate of the normal scores, which still counts where the tuning trials ran out)
ESTIMATES = ("empirical", "tail")
#: the tail the estimate is fitted to: the normal scores above this quantile
TAIL_FROM = 0.9


def window_statistic(scores: np.ndarray, trial_id: Any, k: int, n: int) -> np.ndarray:
    """Per tick, the k-th largest of the last n scores of its trial (-inf before k ticks): a k-of-n policy without
    refractory time fires at a threshold t exactly where this exceeds t."""
    out = np.full(len(scores), -np.inf)
    for rows in _trial_rows(trial_id, len(scores)):
        v = scores[rows]
        padded = np.concatenate([np.full(n - 1, -np.inf), v])
        windows = np.lib.stride_tricks.sliding_window_view(padded, n)
        out[rows] = np.sort(windows, axis=1)[:, -k]
    return out


@dataclass(frozen=True)
class TailRate:
    """False alarms per minute of one policy family (k, n, refractory) at any threshold, from a tail fit.

    The family's window statistic on the normal ticks is fitted above its 90 % quantile u by an exponential
    (its mean excess beta), so P(statistic > t) = 0.1 exp(-(t - u) / beta) keeps falling past the largest
    normal score instead of reaching 0 there; alarm onsets are that times the normal ticks times the onsets per
    exceeding tick measured at u (runs of exceeding ticks make one alarm).
    """

    u: float
    beta: float
    onsets_per_exceedance: float
    normal_ticks: int
    normal_min: float

    def per_min(self, threshold: float) -> float:
        if not math.isfinite(threshold) or self.normal_min == 0:
            return 0.0 if threshold == math.inf else math.inf
        tail = (1 - TAIL_FROM) * math.exp(-max(threshold - self.u, 0.0) / self.beta)
        return self.onsets_per_exceedance * self.normal_ticks * tail / self.normal_min


def tail_rate(statistic: np.ndarray, normal: np.ndarray, onsets_at_u: int, normal_min: float) -> TailRate | None:
    """The `TailRate` of one family from its window statistic (None without enough finite normal values)."""
    values = statistic[normal & np.isfinite(statistic)]
    if len(values) < 20:
        return None
    u = float(np.quantile(values, TAIL_FROM))
    excess = values[values > u] - u
    beta = float(excess.mean()) if len(excess) and excess.mean() > 0 else float(np.std(values)) or 1.0
    exceeding = int((values > u).sum())
    ratio = min(1.0, onsets_at_u / exceeding) if exceeding else 1.0
    return TailRate(u, beta, ratio, int(normal.sum()), normal_min)


def _family_rate(scores, trial_id, statistic: np.ndarray, episodes: Episodes, family: AlarmPolicy) -> TailRate | None:
    """`tail_rate` of one family; its onsets per exceeding tick are counted at the tail's start u."""
    finite = episodes.normal & np.isfinite(statistic)
    if finite.sum() < 20:
        return None
    u = float(np.quantile(statistic[finite], TAIL_FROM))
    at_u = AlarmPolicy(u, family.k, family.n, family.refractory_ticks, family.rearm_below, family.tick_s)
    return tail_rate(statistic, episodes.normal, episodes.count(at_u.alarms(scores, trial_id)).false_alarms,
                     episodes.normal_min)


def _tune_tail(scores, trial_id, t_drop_s, budget_per_min, kn, refractory_s, hysteresis, thresholds, window_s, tick_s,
               margin) -> Tuned:
    episodes = Episodes(trial_id, t_drop_s, window_s, tick_s)
    normal_scores = scores[episodes.normal]
    if thresholds is None:
        thresholds = candidate_thresholds(normal_scores, scores[episodes.in_window], n=80)
        # past the largest normal score too: where the tail, not the tuning trials, says when to stop
        if len(normal_scores):
            spread = float(np.std(normal_scores)) or 1.0
            thresholds = np.unique(np.concatenate([thresholds, normal_scores.max() + spread * np.linspace(0.05, 5, 40)]))
    thresholds = np.sort(np.asarray(thresholds, float))
    allowed = budget_per_min * margin
    rows: list[tuple[tuple, AlarmPolicy, EventCounts]] = []
    chosen: list[tuple[tuple, AlarmPolicy, EventCounts]] = []
    statistics: dict[tuple[int, int], np.ndarray] = {}  # one window statistic per (k, n)
    for k, n, ticks, rearm in _families(kn, refractory_s, _rearm_levels(normal_scores, hysteresis), tick_s):
        if (k, n) not in statistics:
            statistics[(k, n)] = window_statistic(scores, trial_id, k, n)
        rate = _family_rate(scores, trial_id, statistics[(k, n)], episodes,
                            AlarmPolicy(0.0, k, n, ticks, rearm, tick_s))
        family = []
        for t in thresholds:
            if rearm is not None and rearm > t:
                continue
            policy = AlarmPolicy(float(t), k, n, ticks, rearm, tick_s)
            counts = episodes.count(policy.alarms(scores, trial_id))
            estimated = max(counts.false_alarms_per_min if counts.normal_min else 0.0,
                            rate.per_min(float(t)) if rate else 0.0)
            rows.append((_rank(counts, policy), policy, counts))
            if estimated <= allowed + 1e-12:
                family.append((_rank(counts, policy), policy, counts))
        if family:
            chosen.append(min(family, key=lambda r: r[1].threshold))  # the lowest the estimate allows
    if not chosen:
        never = AlarmPolicy(math.inf, 1, 1, 1, None, tick_s)
        counts = episodes.count(never.alarms(scores, trial_id))
        chosen = [(_rank(counts, never), never, counts)]
    best = min(chosen, key=lambda r: (r[0][0], r[0][2], r[0][3], r[0][4]))  # most detected, shortest delay, simplest
    return Tuned(best[1], best[2], _tradeoff(rows), budget_per_min)


def _rearm_levels(normal_scores: np.ndarray, hysteresis: bool) -> list[float | None]:
    """No re-arm level, and with hysteresis the median normal score: re-arm once the score is back in the bulk."""
    return [None] + ([float(np.quantile(normal_scores, 0.5))] if hysteresis and len(normal_scores) else [])


def _families(kn, refractory_s, rearm_levels, tick_s):
    """(k, n, refractory ticks, re-arm level) of every policy family of the grid, in the grid's order."""
    for k, n in kn:
        for refr in refractory_s:
            for rearm in rearm_levels:
                yield k, n, max(1, int(round(refr / tick_s))), rearm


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
