"""Train / validation / test splits.

`by_trial` (the default) keeps every trial whole in one split, stratified by
condition, object and pattern: neighbouring frames of a trial are nearly
identical, so splitting per sample (the `paper` protocol, kept to reproduce the
published numbers) puts near-copies of test rows into training.

Both return boolean row masks. The autoencoder trains on normal rows only, the
threshold comes from normal validation rows; the test split holds everything
else the protocol gives it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

PROTOCOLS = ("trial", "paper")
#: the parts of a split, as a model's training context names them
PARTS = ("train", "validation", "test")


@dataclass(frozen=True)
class Split:
    train: np.ndarray  # bool masks over the table's rows
    val: np.ndarray
    test: np.ndarray
    protocol: str
    seed: int

    def describe(self, label: np.ndarray) -> dict:
        return {
            name: {"rows": int(m.sum()), "abnormal": int(label[m].sum())}
            for name, m in (("train", self.train), ("val", self.val), ("test", self.test))
        }

    def trials(self, trial_id: np.ndarray) -> dict[str, list[str]]:
        """The trial ids with rows in each part (PARTS); the paper protocol puts most trials in all three."""
        return {name: sorted(set(map(str, trial_id[m]))) for name, m in zip(PARTS, (self.train, self.val, self.test))}


def trial_role(context: Mapping, trial_id: str) -> str | None:
    """What training did with a trial, from a model's ``training_context_``: "train" (some of its normal rows
    fitted the model, so it scores in-sample), "validation", "test", or None (not in the split the model stored,
    or a model file from before it stored trials)."""
    return _part_of((context or {}).get("trials") or {}).get(str(trial_id))


def _part_of(trials: Mapping) -> dict[str, str]:
    """Trial id -> the first part of PARTS that holds it (the paper protocol puts a trial in several)."""
    part_of: dict[str, str] = {}
    for part in PARTS:
        for t in trials.get(part, ()):
            part_of.setdefault(str(t), part)
    return part_of


def from_trials(table, trials: Mapping, seed: int) -> Split:
    """The whole-trial split a model stored as trial ids per part (`Split.trials`); a trial it never saw is test."""
    part_of = _part_of(trials)
    role = np.array([part_of.get(str(t), "test") for t in table.trial_id], dtype=object)
    normal = table.label == 0
    return Split(train=(role == "train") & normal, val=(role == "validation") & normal, test=role == "test",
                 protocol="trial", seed=seed)


_GOLDEN = 0.6180339887498949


def _assign_fractions(n: int, fractions: tuple[float, float, float], offset: float) -> np.ndarray:
    """0/1/2 for n items in proportions `fractions`, spread evenly along the order.

    Item i goes by frac(offset + i * golden ratio), a low-discrepancy sequence:
    every run of consecutive items (one stratum, or neighbouring strata) gets
    close to the right proportions, not just the whole list.
    """
    edges = np.cumsum(fractions)[:2] / sum(fractions)
    position = (offset + np.arange(n) * _GOLDEN) % 1.0
    return np.searchsorted(edges, position, side="right")


def by_trial(
    trial_id: np.ndarray,
    strata: np.ndarray,
    label: np.ndarray,
    fractions: tuple[float, float, float] = (0.6, 0.2, 0.2),
    seed: int = 0,
) -> Split:
    """Whole trials to train / val / test, stratified by `strata` (one key per row).

    Trials are shuffled within each stratum, strata are laid end to end, and
    the trials are dealt out along that order with a low-discrepancy sequence,
    so small strata (one or two trials each) still add up to the right
    proportions per object, per pattern and overall.
    """
    rng = np.random.default_rng(seed)
    trials, first = np.unique(trial_id, return_index=True)
    trial_strata = strata[first]
    order: list[str] = []
    for key in sorted(set(trial_strata.tolist())):
        members = trials[trial_strata == key]
        order.extend(rng.permutation(members).tolist())
    which = _assign_fractions(len(order), fractions, offset=rng.random())
    split_of = dict(zip(order, which.tolist()))
    row_split = np.array([split_of[t] for t in trial_id]) if len(trial_id) else np.zeros(0, int)
    normal = label == 0
    return Split(
        train=(row_split == 0) & normal,
        val=(row_split == 1) & normal,
        test=row_split == 2,
        protocol="trial",
        seed=seed,
    )


def per_sample(label: np.ndarray, fractions: tuple[float, float, float] = (0.6, 0.2, 0.2), seed: int = 0) -> Split:
    """The paper's protocol: normal rows shuffled 60/20/20, the test split also gets every abnormal row."""
    rng = np.random.default_rng(seed)
    normal = np.flatnonzero(label == 0)
    shuffled = rng.permutation(normal)
    cuts = (np.cumsum(fractions)[:2] / sum(fractions) * len(shuffled)).astype(int)
    parts = np.split(shuffled, cuts)
    masks = [np.zeros(len(label), bool) for _ in range(3)]
    for mask, rows in zip(masks, parts):
        mask[rows] = True
    masks[2] |= label == 1
    return Split(train=masks[0], val=masks[1], test=masks[2], protocol="paper", seed=seed)


def trial_strata(table) -> np.ndarray:
    """One stratum key per row: condition first, then object and pattern.

    `by_trial` deals trials out along the sorted keys, so the leading factor is the one every split is sure to
    see in proportion. Condition leads because it moves the normal scores most (standing, moving, disturbance):
    with object first, a small set could hand the validation trials only standing ones (the demo's seed 0 did),
    and the alarm policy tuned on them fired dozens of times a minute on the moving test trials.
    """
    return np.array([f"{c}|{o}|{p}" for o, p, c in zip(table.object, table.pattern, table.condition)])


#: `recording_periods`: the training trials are cut into this many periods of recording time, each of at least
#: `MIN_TRIALS_PER_PERIOD` trials (fewer trials: no periods, so nothing is screened for drift). 25, i.e. 100
#: training trials: on the authors' tables one table's 72 (18 a period) screened cost its own test drops and
#: carried no better to the other tables, two tables' 146 (36 a period) carried better (docs/learning-from-labels.md,
#: "How many trials the drift screen needs")
N_PERIODS, MIN_TRIALS_PER_PERIOD = 4, 25


def recording_periods(trial_id, stamp_ns, n_periods: int = N_PERIODS,
                      min_trials: int = MIN_TRIALS_PER_PERIOD) -> np.ndarray | None:
    """Per row, which of ``n_periods`` consecutive periods of recording its trial belongs to (0 = earliest), or None
    when there are fewer than ``n_periods * min_trials`` trials.

    Trials are ordered by their first stamp, ties by where they come in the table (the authors' tables restart
    the clock each trial and list trials in the order they were recorded), and dealt out in equal runs. What a
    learned detector screens with it: a feature whose normal level tells the periods apart follows the
    microphone, the room or the sensor's drift, not the drop, and does not carry over to a later session.
    """
    trial_id = np.asarray(trial_id).astype(str)
    first: dict[str, tuple[int, int]] = {}
    for row, (trial, stamp) in enumerate(zip(trial_id, np.asarray(stamp_ns))):
        first.setdefault(trial, (int(stamp), row))
    if len(first) < n_periods * min_trials:
        return None
    order = sorted(first, key=first.__getitem__)
    period = {trial: i * n_periods // len(order) for i, trial in enumerate(order)}
    return np.array([period[t] for t in trial_id], dtype=np.int16)


def make_split(table, protocol: str = "trial", seed: int = 0) -> Split:
    """Split a FeatureTable by the named protocol."""
    if protocol == "trial":
        return by_trial(table.trial_id, trial_strata(table), table.label, seed=seed)
    if protocol == "paper":
        return per_sample(table.label, seed=seed)
    from slipviz.errors import SlipvizError

    raise SlipvizError(f"unknown split protocol {protocol!r}; use one of {', '.join(PROTOCOLS)}")
