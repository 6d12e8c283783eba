"""Alarm policy: per-frame scores of one trial -> alarm ticks, causal, same offline and online.

One threshold crossing is not an alarm. A policy fires at tick i of a trial when

* at least ``k`` of the last ``n`` scores (ticks i-n+1 .. i, fewer at the
  start of a trial) are above ``threshold``;
* it is armed: no alarm yet in this trial, or more than ``refractory_ticks``
  ticks since the last alarm *and*, when ``rearm_below`` is set (hysteresis),
  some score since the last alarm was at or below ``rearm_below``.

An alarm is a single tick (a pulse: "the robot is told to react now"); it can
never fire on two neighbouring ticks (``refractory_ticks`` >= 1 silent ticks follow each alarm). Everything
depends on ticks <= i only, so a future frame never changes an earlier alarm,
and `AlarmStream` (push one score, get one bool) gives exactly `alarms`.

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
from collections import deque
from dataclasses import asdict, dataclass, field
from typing import Any, Iterable, Sequence

import numpy as np

from slipviz.recordings.errors import SlipvizError

TICK_S = 0.1
WINDOW_S = 0.5
POLICY_KIND = "slipviz.alarm_policy"
POLICY_VERSION = 1


class PolicyError(SlipvizError):
    """An alarm policy (or its stored dict) cannot be used: one line saying what and what to do."""


@dataclass(frozen=True)
class AlarmPolicy:
    threshold: float
    k: int = 1
    n: int = 1
    refractory_ticks: int = 1  # silent ticks after each alarm
    rearm_below: float | None = None  # hysteresis: re-arm only after a score <= this value
    tick_s: float = TICK_S

    def __post_init__(self):
        problems = []
        if not isinstance(self.k, (int, np.integer)) or not isinstance(self.n, (int, np.integer)) or not 1 <= self.k <= self.n:
            problems.append(f"k={self.k!r}, n={self.n!r} need integers 1 <= k <= n")
        if not isinstance(self.refractory_ticks, (int, np.integer)) or self.refractory_ticks < 1:
            problems.append(f"refractory_ticks={self.refractory_ticks!r} must be an integer >= 1")
        if not isinstance(self.threshold, (int, float, np.floating)) or math.isnan(float(self.threshold)):
            problems.append(f"threshold={self.threshold!r} must be a number (inf = never fire)")
        if self.rearm_below is not None and (
            not isinstance(self.rearm_below, (int, float, np.floating)) or math.isnan(float(self.rearm_below))
        ):
            problems.append(f"rearm_below={self.rearm_below!r} must be a number or None")
        if not isinstance(self.tick_s, (int, float)) or not self.tick_s > 0:
            problems.append(f"tick_s={self.tick_s!r} must be > 0")
        if problems:
            raise PolicyError("alarm policy: " + "; ".join(problems))

    # -- description / persistence ------------------------------------------------
    @property
    def refractory_s(self) -> float:
        return self.refractory_ticks * self.tick_s

    def describe(self) -> str:
        rearm = "" if self.rearm_below is None else f", re-arm <= {self.rearm_below:.4g}"
        return f"{self.k} of {self.n} over {self.threshold:.4g}, refractory {self.refractory_s:.1f} s{rearm}"

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (inf thresholds as the string "inf")."""
        body = asdict(self)
        for key in ("threshold", "rearm_below"):
            if body[key] is not None:
                value = float(body[key])
                body[key] = value if math.isfinite(value) else ("inf" if value > 0 else "-inf")
        body["k"], body["n"], body["refractory_ticks"] = int(self.k), int(self.n), int(self.refractory_ticks)
        return {"kind": POLICY_KIND, "version": POLICY_VERSION, **body}

    @classmethod
    def from_dict(cls, data: Any) -> "AlarmPolicy":
        """Inverse of to_dict; a foreign or invalid dict raises PolicyError (one line)."""
        if not isinstance(data, dict) or data.get("kind") != POLICY_KIND:
            kind = data.get("kind") if isinstance(data, dict) else type(data).__name__
            raise PolicyError(f"alarm policy: not a slipviz alarm policy (kind {kind!r}); re-tune it with the policy tuner")
        if data.get("version") != POLICY_VERSION:
            raise PolicyError(f"alarm policy: version {data.get('version')!r} is not {POLICY_VERSION}; re-tune it")
        fields = {"threshold", "k", "n", "refractory_ticks", "rearm_below", "tick_s"}
        unknown = sorted(set(data) - fields - {"kind", "version"})
        missing = sorted({"threshold", "k", "n", "refractory_ticks"} - set(data))
        if unknown or missing:
            raise PolicyError(f"alarm policy: unknown keys {unknown} / missing keys {missing}; re-tune it")
        body = {k: data[k] for k in fields if k in data}
        for key in ("threshold", "rearm_below"):
            if isinstance(body.get(key), str):
                if body[key] not in ("inf", "-inf"):
                    raise PolicyError(f"alarm policy: {key}={body[key]!r} is not a number; re-tune it")
                body[key] = float(body[key])
        if isinstance(body.get("threshold"), bool) or any(isinstance(body.get(k), bool) for k in ("k", "n", "refractory_ticks")):
            raise PolicyError("alarm policy: booleans are not numbers here; re-tune it")
        return cls(**body)

    # -- offline ----------------------------------------------------------------
    def alarms(self, scores: Any, trial_id: Any | None = None) -> np.ndarray:
        """Alarm pulses (bool) for rows in time order within each trial (trials contiguous or not)."""
        scores = np.asarray(scores, dtype=np.float64)
        if scores.ndim != 1:
            raise PolicyError(f"alarm policy: scores have shape {scores.shape}, expected one score per tick")
        groups = _Groups.of(trial_id, len(scores))
        s = scores[groups.order]
        fire = np.zeros(len(s), bool)
        if len(s):
            # over-threshold count in the last n ticks of the same trial
            csum = np.concatenate([[0], np.cumsum(s > self.threshold)])
            idx = np.arange(len(s))
            lower = np.maximum(idx + 1 - self.n, groups.start_of_row)
            candidates = np.flatnonzero(csum[idx + 1] - csum[lower] >= self.k)
            if self.rearm_below is not None:
                low = np.concatenate([[0], np.cumsum(s <= self.rearm_below)])
            last, start = -1, -1
            for i in candidates.tolist():
                row_start = groups.start_of_row[i]
                if row_start != start:  # a new trial: armed again
                    start, last = row_start, -1
                if last >= 0:
                    if i - last <= self.refractory_ticks:
                        continue
                    if self.rearm_below is not None and low[i + 1] - low[last + 1] == 0:
                        continue
                fire[i] = True
                last = i
        out = np.zeros(len(s), bool)
        out[groups.order] = fire
        return out

    def stream(self) -> "AlarmStream":
        return AlarmStream(self)


class AlarmStream:
    """Online form: ``push(score) -> bool``; ``reset()`` at the start of every trial."""

    def __init__(self, policy: AlarmPolicy):
        self.policy = policy
        self.reset()

    def reset(self) -> None:
        self._window: deque[bool] = deque(maxlen=self.policy.n)
        self._since_fire: int | None = None  # ticks since the last alarm, None before the first
        self._low_since_fire = False

    def push(self, score: float) -> bool:
        p = self.policy
        score = float(score)
        self._window.append(score > p.threshold)
        if self._since_fire is not None:
            self._since_fire += 1
            if p.rearm_below is not None and score <= p.rearm_below:
                self._low_since_fire = True
        if sum(self._window) < p.k:
            return False
        if self._since_fire is not None:
            if self._since_fire <= p.refractory_ticks:
                return False
            if p.rearm_below is not None and not self._low_since_fire:
                return False
        self._since_fire, self._low_since_fire = 0, False
        return True


class _Groups:
    """Row order that puts each trial's rows together (time order kept), and each row's trial start."""

    def __init__(self, order: np.ndarray, start_of_row: np.ndarray, bounds: np.ndarray):
        self.order, self.start_of_row, self.bounds = order, start_of_row, bounds

    @classmethod
    def of(cls, trial_id: Any | None, n: int) -> "_Groups":
        if trial_id is None:
            return cls(np.arange(n), np.zeros(n, np.int64), np.array([0, n]))
        trial_id = np.asarray(trial_id)
        if len(trial_id) != n:
            raise PolicyError(f"alarm policy: {len(trial_id)} trial ids for {n} scores; pass one per row")
        if n and (trial_id[1:] == trial_id[:-1]).sum() + len(np.unique(trial_id)) == n:  # already contiguous
            order = np.arange(n)
            key = trial_id
        else:
            _, inverse = np.unique(trial_id, return_inverse=True)
            order = np.argsort(inverse, kind="stable")
            key = inverse[order]
        bounds = np.concatenate([[0], np.flatnonzero(key[1:] != key[:-1]) + 1, [n]]) if n else np.array([0])
        start_of_row = np.repeat(bounds[:-1], np.diff(bounds))
        return cls(order, start_of_row, bounds)


def _trial_rows(trial_id: Any | None, n: int) -> list[np.ndarray]:
    groups = _Groups.of(trial_id, n)
    return [groups.order[a:b] for a, b in zip(groups.bounds[:-1], groups.bounds[1:])]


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
                f"{row['false_alarms_per_min']:7.2f} {row['detection_rate']:9.1%} {row['delay_median_s']:9.2f} "
                f"{row['delay_p90_s']:6.2f}  {row['policy']}"
            )
        return "\n".join(lines)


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
