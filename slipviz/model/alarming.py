"""What every frame detector shares above its scores: the threshold's history and the alarm policy.

`threshold_entry` is the one record a threshold leaves in ``threshold_history_``;
`AlarmPolicyMixin` gives a detector with ``score_samples``, ``threshold_`` and
``_check_fitted`` the alarm policy (set, stored, restored, applied) the same way
for every class, so offline and online alarms follow one rule.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from .errors import ModelError
from .policy import AlarmPolicy


def threshold_entry(value: float, source: str) -> dict[str, Any]:
    """One ``threshold_history_`` record: the value (finite, else ModelError), where it came from, when."""
    value = float(value)
    if not math.isfinite(value):
        raise ModelError(f"model: threshold {value} is not a finite number")
    return {"value": value, "source": source, "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


class AlarmPolicyMixin:
    """``alarm_policy_`` / ``set_alarm_policy`` / ``policy`` / ``alarms`` and how they are stored in a model header."""

    alarm_policy_: AlarmPolicy | None = None  # None: every tick over the threshold is an alarm (the paper)
    alarm_policy_source_: str = ""

    def _reset_alarm_policy(self) -> None:
        self.alarm_policy_, self.alarm_policy_source_ = None, ""

    def set_alarm_policy(self, policy: AlarmPolicy | None, source: str = "manual") -> None:
        """When frame scores become alarms (model/policy.py); None: each tick over ``threshold_`` (the paper)."""
        self._check_fitted()
        if policy is not None and not isinstance(policy, AlarmPolicy):
            raise ModelError(f"model: {type(policy).__name__} is not an AlarmPolicy")
        self.alarm_policy_, self.alarm_policy_source_ = policy, source if policy is not None else ""

    @property
    def policy(self) -> AlarmPolicy:
        """The alarm rule in force: the stored policy, else 1 of 1 over the threshold."""
        return self.alarm_policy_ if self.alarm_policy_ is not None else AlarmPolicy(float(self.threshold_))

    @property
    def alarm_level_(self) -> float:
        """The score level alarms are raised over: the stored policy's threshold (the line a viewer draws), else
        ``threshold_``; a policy that never fires (inf) leaves ``threshold_`` to draw."""
        level = float(self.policy.threshold)
        return level if math.isfinite(level) else float(self.threshold_)

    def alarms(self, features: Mapping[str, Any], trial_id: Any | None = None) -> np.ndarray:
        """Alarm pulses (bool, one per row; rows in time order within each trial of ``trial_id``)."""
        scores = self._alarm_scores(features, trial_id)
        if self.alarm_policy_ is None:
            return scores > self.threshold_
        return self.alarm_policy_.alarms(scores, trial_id)

    def _alarm_scores(self, features: Mapping[str, Any], trial_id: Any | None) -> np.ndarray:
        """The frame scores `alarms` applies the policy to (a detector whose scores need the trial ids overrides it)."""
        return self.score_samples(features)

    def _alarm_policy_header(self) -> dict[str, Any] | None:
        if self.alarm_policy_ is None:
            return None
        return {"policy": self.alarm_policy_.to_dict(), "source": self.alarm_policy_source_}

    def _restore_alarm_policy(self, stored: Any) -> None:
        """From `_alarm_policy_header`'s dict (or a bare policy dict of older files); PolicyError when unusable."""
        self.alarm_policy_ = None if stored is None else AlarmPolicy.from_dict(stored.get("policy") if isinstance(stored, dict) else stored)
        self.alarm_policy_source_ = str(stored.get("source", "")) if isinstance(stored, dict) else ""
