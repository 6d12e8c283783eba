"""What a hybrid's NAP channel did on the scores its alarm policy was tuned on, and what its share cost.

A hybrid keeps ``novelty_share`` of the false-alarm budget for its NAP members so that a drop of a kind nobody
labelled still alarms. Whether that channel earns its share on an engineer's own data is not visible from the
test figures: on the authors' real F/T + microphone tables it raised none of the labelled drops on its own
(docs/learning-from-labels.md), and its normal ticks pushed the policy's threshold up. `account` says so
from the tuning scores: the drops the policy catches and the false alarms it raises, each by the channel whose
weighted surprise made the alarm tick, and the drops a policy tuned the same way would catch at `LOW_SHARE`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, Callable, Mapping

import numpy as np

from slipviz.evaluation.policy import Episodes, Tuned
from slipviz.model.fusion import LEARNED, apply_rule, firing_member

#: the share the account compares with: on the real tables it gives what the learned detector alone gives
LOW_SHARE = 0.02


@dataclass(frozen=True)
class NapChannelAccount:
    share: float
    where: str  # what the policy was tuned on ("out-of-fold scores", "validation trials")
    drops: int
    caught: int
    caught_by_nap: int  # of `caught`: the first alarm in the drop's window made by a NAP member
    false_alarms: int
    false_alarms_by_nap: int
    low_share: float
    caught_at_low_share: int
    false_alarms_at_low_share: int

    def line(self) -> str:
        said = (f"NAP channel (share {self.share:g}) on the {self.where}: it raised {self.caught_by_nap} of the "
                f"{self.caught} drops the policy catches (of {self.drops}) and {self.false_alarms_by_nap} of its "
                f"{self.false_alarms} false alarms")
        if self.share <= self.low_share:
            return said
        said += (f"; at share {self.low_share:g} the policy would catch {self.caught_at_low_share} with "
                 f"{self.false_alarms_at_low_share} false alarms")
        if self.caught_by_nap == 0 and self.caught_at_low_share > self.caught:
            said += (f". It guards drop kinds nobody labelled; if every kind of drop is labelled, "
                     f"--novelty-share {self.low_share:g} catches more of these")
        return said

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def false_alarms_by_member(rule: str, share: float, surprises: Mapping[str, np.ndarray], alarm: np.ndarray,
                           episodes: Episodes) -> dict[str, int]:
    """A fused model's false alarms (alarm onsets of normal operation) by the member whose weighted surprise made
    the alarm tick, most first: which sensor a session's false alarms come from, and so what to do about them."""
    fired = firing_member(rule, surprises, share)
    names, counts = np.unique(fired[np.asarray(alarm, bool) & episodes.normal], return_counts=True)
    return {name: int(n) for n, name in sorted(zip(counts.tolist(), names.tolist()), reverse=True)}


def account(rule: str, share: float, surprises: Mapping[str, np.ndarray], trial_id: Any, t_drop_s: Any,
            tuned: Tuned, retune: Callable[[np.ndarray], Tuned], where: str) -> NapChannelAccount:
    """The account of a hybrid (``rule`` a novelty rule at ``share``) over its member ``surprises`` on the tuning
    rows, whose policy is ``tuned``; ``retune(scores)`` tunes a policy the same way on other fused scores."""
    by_nap = firing_member(rule, surprises, share) != LEARNED
    episodes = Episodes(trial_id, t_drop_s)
    alarm = tuned.policy.alarms(apply_rule(rule, surprises, share), trial_id).astype(bool)
    counts = episodes.count(alarm)
    hits = alarm & episodes.in_window
    # the first alarm in each caught drop's window: whose was it
    caught_by_nap = sum(int(by_nap[rows[hits[rows]][0]]) for rows in episodes.rows if hits[rows].any())
    low = retune(apply_rule(rule, surprises, LOW_SHARE)).counts
    return NapChannelAccount(
        share=float(share), where=where, drops=counts.drops, caught=counts.detected, caught_by_nap=caught_by_nap,
        false_alarms=counts.false_alarms, false_alarms_by_nap=int((alarm & episodes.normal & by_nap).sum()),
        low_share=LOW_SHARE, caught_at_low_share=low.detected, false_alarms_at_low_share=low.false_alarms)
