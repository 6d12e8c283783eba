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

Stored in the model file beside the threshold; tuned on validation trials
by slipviz.evaluation.policy.tune (which also says how alarms are counted).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from slipviz.errors import SlipvizError
from slipviz.features.sync import TICK_NS

TICK_S = TICK_NS / 1e9
POLICY_KIND = "slipviz.alarm_policy"
POLICY_VERSION = 1
#: what a policy with an infinite threshold is: the tuner's choice when every threshold that fires breaks the budget
NEVER_FIRES = "never fires (no threshold met the false-alarm budget on the validation trials)"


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

    @property
    def never_fires(self) -> bool:
        """No score is over an infinite threshold: this policy raises no alarm at all."""
        return self.threshold == math.inf

    def describe(self) -> str:
        if self.never_fires:  # "1 of 1 over inf" reads like a rule; it is no detector
            return NEVER_FIRES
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
