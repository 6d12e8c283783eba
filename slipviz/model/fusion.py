"""Late fusion that never loses to its best sensor: calibrated per-modality scores, a rule chosen on validation.

Members are SlipDetectors on a subset of the modalities: by default each
modality alone, and all of them together (the paper's early fusion, kept as
the member "early"). Each member's score is calibrated on the *normal
validation rows* into a surprise, -log P(normal score >= s):

* up to the 90 % quantile u of the validation scores, the empirical tail
  probability (1 + #{v >= s}) / (n + 1), interpolated linearly between
  neighbouring validation scores (exact at each of them): continuous, so a
  row scored alone (online) and in a batch (offline), which differ by float
  rounding, get the same surprise to that rounding, validation rows included
  (a step function jumped by 1/(n + 1) there);
* above it, an exponential tail fitted to the excesses over u (on log scores
  when every score is positive), so the surprise keeps growing past the
  largest validation score instead of saturating (a saturated tail ties the
  strongest alarms of one sensor and wastes its ranking); it starts at the
  empirical value at u, so the surprise is continuous there too. Where most
  scores above u are nearly tied with it (a tree ensemble's log-odds), u
  moves to the top of that cluster, so the tail is fitted to the scores that
  really lie above it.

A surprise is on the same scale for every sensor (a tail probability), so
sums and maxima across sensors are meaningful. That holds on the trials a
member was calibrated on; on trials it never saw, a member that generalises
badly (a camera's NAP on a few trials of each object) can reach normal
surprises of 15-27 where a calibrated one stays near log(n). Out-of-fold
policy tuning measures that: a member whose out-of-fold normal surprises have
an exponential tail more than `RECALIBRATE_ABOVE` times as wide as a
calibrated surprise's (scale 1) is calibrated once more, on them
(``recalibrators_``, `out_of_fold_recalibrators`), so its normal ticks stop
setting the threshold every other member must clear. The fused score is one rule:
a single member, or the max or the sum of the surprises of a subset of
members. `fit` picks the rule with the highest AUROC on the tuning rows (the
validation trials: normal rows and their slip rows; no test row); without
slip rows to tune on (the paper's per-sample protocol gives validation only
normal rows) it falls back to ``default_rule``, by default the early-fused
member (the paper's detector), else the sum over the members. Ties go to the earlier rule
in `candidate_rules` (single members first, then sums, then maxima).

Per-member recipe chosen on validation (``recipes``): each member can be
fitted under several training recipes (NAPDetector settings, e.g. the
paper's one-step-per-epoch batch 7000 and a properly trained batch 256); the
recipe with the best tuning AUROC is kept for that member, before the rule is
chosen (without tuning rows: the first recipe). On the real tables the
barely-trained network wins for F/T and microphone (their slips are in-range
values of low density, which an autoencoder that fits the whole normal range
reconstructs well); on MNIST the trained one wins: so the choice is made by
evidence, per member, not by a fixed default.

Optional causal context (``context_lag``): a member "ft_rel" on F/T
relative to its mean over the previous ``context_lag`` ticks of the same
trial (`slipviz.features.context.relative`), which needs ``trial_id`` with
the rows, in time order. Online, each trial keeps a `context_stream()` (a
RelativeStream) fed the tick's row, and passes its output as
``relative_rows``: the same values, one row at a time. It is saved like every
other member (its parameters are in the header).

As a FrameDetector (model/contract.py): ``threshold_`` is the
``threshold_quantile`` (the paper's 90 %) of the fused validation scores,
``set_threshold`` keeps a history, the alarm policy is the one every detector
shares (model/alarming.py), and ``save`` writes one model file: each member
SlipDetector's state under ``member.<name>.``, each calibrator's sorted
validation scores under ``calibrator.<name>.sorted``, and the rule.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Executor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sklearn.metrics import roc_auc_score

from slipviz.features.context import RelativeStream, relative

from slipviz.features.modalities import PAPER_MODALITIES

from .alarming import threshold_entry
from .base import Detector
from .defaults import NAP_DEFAULTS
from .errors import ModelError
from .io import model_file_errors, read_model_file, write_model_file
from .pipeline import SlipDetector

#: excesses over u within this fraction of the largest count as tied with u (TailCalibrator.fit)
TIE_SPAN = 0.01
TAIL_QUANTILE = 0.9
FUSION_RULES = ("single", "sum", "max", "novelty")
#: the member trained on labelled drops (model/learned.py), when a fused model has one (a hybrid)
LEARNED = "learned"
#: a hybrid's share of the false-alarm rate kept for its NAP channel (the rest is the learned member's)
DEFAULT_NOVELTY_SHARE = 0.25
#: a member is recalibrated on its out-of-fold normal surprises when their tail is this many times as wide as a
#: calibrated surprise's (exponential, scale 1). Measured out of fold: the real tables' F/T, microphone, early
#: and learned members 0.75-1.29 (none over); on a generated 60-trial set with cameras those 0.79-1.39 and the
#: camera and early members 1.36-5.03; 2.0 left 8 drops of 44 there that 1.5 catches (docs/learning-from-labels.md)
RECALIBRATE_ABOVE = 1.5


@dataclass(frozen=True)
class TailCalibrator:
    """Score -> surprise = -log(tail probability under the validation normal scores)."""

    sorted_scores: np.ndarray  # validation normal scores, ascending (in the calibrated space)
    u: float
    beta: float
    p0: float
    log: bool

    @classmethod
    def fit(cls, scores: Any, tail_quantile: float = TAIL_QUANTILE, log: bool | None = None) -> "TailCalibrator":
        """``log``: the tail on log scores (None: when every score is positive, as NAP's; False for surprises,
        which are already on a log scale)."""
        raw = np.asarray(scores, dtype=np.float64)
        if raw.ndim != 1 or len(raw) < 2 or not np.isfinite(raw).all():
            raise ModelError("fusion: calibration needs at least 2 finite validation scores")
        use_log = bool((raw > 0).all()) if log is None else bool(log)
        if use_log and not (raw > 0).all():
            raise ModelError("fusion: a log-scale calibration needs positive scores")
        v = np.sort(np.log(raw) if use_log else raw)
        u = float(np.quantile(v, tail_quantile))
        excess = v[v > u] - u
        tied = TIE_SPAN * excess.max() if len(excess) else 0.0
        if len(excess) and np.mean(excess <= tied) > 0.5:
            # most rows above u sit at it (a tree ensemble's log-odds: many normal rows share nearly one value): an
            # exponential fitted to those near-zero excesses has a tiny scale, calls the largest normal score far
            # rarer than its rank says and mutes every other channel; the tail starts above the cluster instead
            u = float(v[v <= u + tied].max())
            excess = v[v > u] - u
        spread = float(np.std(v)) or 1.0
        beta = float(excess.mean()) if len(excess) and excess.mean() > 0 else spread
        p0 = float(_empirical_tail(v, np.array([u]))[0])  # the tail starts where the empirical part ends: no jump at u
        return cls(v, u, beta, p0, use_log)

    def surprise(self, scores: Any) -> np.ndarray:
        s = np.asarray(scores, dtype=np.float64)
        if self.log:
            s = np.log(np.maximum(s, np.finfo(np.float64).tiny))
        empirical = -np.log(_empirical_tail(self.sorted_scores, s))
        # above u: -log(p0 * exp(-(s - u) / beta)), written in log space: the tail probability of a far-out score
        # underflows to 0 (an infinite surprise, and a divide-by-zero warning), its logarithm does not
        tail = -np.log(self.p0) + np.maximum(s - self.u, 0.0) / self.beta
        return np.where(s > self.u, tail, empirical)

    def to_dict(self) -> dict[str, Any]:
        return {"u": self.u, "beta": self.beta, "p0": self.p0, "log": self.log, "n": len(self.sorted_scores)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], sorted_scores: np.ndarray) -> "TailCalibrator":
        """The calibrator `to_dict` described, with its sorted validation scores (ValueError when they disagree)."""
        v = np.asarray(sorted_scores, dtype=np.float64)
        if v.ndim != 1 or len(v) != int(data["n"]) or len(v) < 2 or np.any(np.diff(v) < 0):
            raise ValueError("calibration scores are not the sorted validation scores the header describes")
        beta = float(data["beta"])
        if not beta > 0:
            raise ValueError("calibration beta must be positive")
        return cls(v, float(data["u"]), beta, float(data["p0"]), bool(data["log"]))


def _empirical_tail(sorted_scores: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(1 + #{v >= s}) / (n + 1) at each validation score, linear between them; 1 below the smallest."""
    n = len(sorted_scores)
    at_least = n - np.interp(s, sorted_scores, np.arange(n, dtype=np.float64), right=float(n))
    return (1.0 + at_least) / (n + 1.0)


def out_of_fold_recalibrators(surprises: Mapping[str, Any], normal: Any, above: float | None = None,
                              ) -> dict[str, TailCalibrator]:
    """{member: a calibrator of its surprises} for each member whose out-of-fold ``surprises`` on the ``normal``
    rows have an exponential tail wider than ``above`` (a calibrated surprise's is 1): its own validation rows
    made it overconfident about trials it never saw. Members within ``above`` are left out: recalibrating a
    calibrated member only moves it by the noise of its folds."""
    above = RECALIBRATE_ABOVE if above is None else float(above)
    normal = np.asarray(normal, bool)
    out = {}
    for name, values in surprises.items():
        calibrator = TailCalibrator.fit(np.asarray(values, np.float64)[normal], log=False)
        if calibrator.beta > above:
            out[name] = calibrator
    return out


def recalibration_names(recalibrators: Mapping[str, TailCalibrator]) -> str:
    """"member (tail xB.BB), ...": the members calibrated once more and how many times as wide their out-of-fold
    tail was as a calibrated one's ("" for none)."""
    return ", ".join(f"{name} (tail x{c.beta:.2f})" for name, c in recalibrators.items())


def recalibrated(surprises: Mapping[str, Any], recalibrators: Mapping[str, TailCalibrator]) -> dict[str, np.ndarray]:
    """``surprises`` with each member in ``recalibrators`` calibrated once more by it (the others as they are)."""
    return {name: recalibrators[name].surprise(v) if name in recalibrators else np.asarray(v)
            for name, v in surprises.items()}


def candidate_rules(members: Sequence[str], sensors: Mapping[str, Sequence[str]] | None = None) -> list[str]:
    """"single:m" for each member, then "sum:a+b.." and "max:a+b.." for every subset of two or more.

    With a learned member (a hybrid): only "novelty:learned|a+b.." rules over the subsets of the NAP members
    that together see every sensor (``sensors``: member -> its modalities), so every rule keeps a NAP channel
    that a drop of a kind nobody labelled, on any sensor, can fire through. The validation trials hold only
    labelled kinds, so they cannot tell which NAP channel finds the others: a channel that sees every sensor is
    the one a choice on them cannot narrow to the labelled kinds' sensor.
    """
    if LEARNED in members:
        nap = [m for m in members if m != LEARNED]
        sensors = sensors or {m: (m,) for m in nap}
        every = {s for m in nap for s in sensors[m]}
        # widest first: where the validation trials tie, every NAP member stays a channel (the most a drop of a
        # kind they never showed can fire through)
        subsets = [c for r in range(len(nap), 0, -1) for c in itertools.combinations(nap, r)
                   if {s for m in c for s in sensors[m]} == every]
        return [f"novelty:{LEARNED}|{'+'.join(c)}" for c in subsets]
    rules = [f"single:{m}" for m in members]
    subsets = [c for r in range(2, len(members) + 1) for c in itertools.combinations(members, r)]
    rules += [f"sum:{'+'.join(c)}" for c in subsets]
    rules += [f"max:{'+'.join(c)}" for c in subsets]
    return rules


def rule_members(rule: str) -> list[str]:
    """The members a rule reads, learned first for a novelty rule."""
    kind, _, names = rule.partition(":")
    if kind == "novelty":
        learned, _, nap = names.partition("|")
        return [learned, *nap.split("+")]
    return names.split("+")


def novelty_weights(parts: Sequence[str], share: float) -> dict[str, float]:
    """A novelty rule's log weight per member (`rule_members` order): log(1 - share) for the learned one,
    log(share / |NAP members|) for each NAP member."""
    share = float(share)
    return {parts[0]: float(np.log1p(-share)), **{p: float(np.log(share / (len(parts) - 1))) for p in parts[1:]}}


def apply_rule(rule: str, surprises: Mapping[str, np.ndarray], novelty_share: float = DEFAULT_NOVELTY_SHARE) -> np.ndarray:
    """The fused score of one rule over calibrated surprises.

    "novelty:learned|a+b": an alarm level on it is a tail probability split between two channels: the learned
    member gets ``1 - novelty_share`` of it, the NAP members ``novelty_share`` shared equally, i.e.
    max(s_learned + log(1 - share), max_j s_j + log(share / |NAP members|)).
    """
    kind, _, names = rule.partition(":")
    parts = rule_members(rule) if names else []
    valid = kind in FUSION_RULES and names and all(p in surprises for p in parts) and (
        kind != "novelty" or ("|" in names and len(parts) >= 2))
    if not valid:
        raise ModelError(f"fusion: rule {rule!r} is not one of single:/sum:/max:/novelty: over {sorted(surprises)}")
    if kind == "novelty":
        weight = novelty_weights(parts, novelty_share)
        return np.stack([np.asarray(surprises[p], np.float64) + weight[p] for p in parts]).max(axis=0)
    stack = np.stack([surprises[p] for p in parts])
    if kind == "max":
        return stack.max(axis=0)
    return stack.sum(axis=0)


def firing_member(rule: str, surprises: Mapping[str, Any], novelty_share: float = DEFAULT_NOVELTY_SHARE) -> np.ndarray:
    """Per row, the member whose weighted surprise makes the fused score of ``rule`` (the channel that fired; the
    first in `rule_members` order on a tie); 0-d for one tick's scalars."""
    parts = rule_members(rule)
    weight = novelty_weights(parts, novelty_share) if rule.startswith("novelty:") else dict.fromkeys(parts, 0.0)
    weighted = np.stack([np.asarray(surprises[p], np.float64) + weight[p] for p in parts])
    return np.asarray(parts)[weighted.argmax(axis=0)]


class FusedDetector(Detector):
    """Per-modality detectors + the early-fused one, calibrated, combined by a rule chosen on validation."""

    has_members = True

    @property
    def score_name(self) -> str:
        return "hybrid score" if self.learned is not None else "fused surprise"

    def __init__(
        self,
        modalities: Sequence[str] = PAPER_MODALITIES,
        members: Mapping[str, Sequence[str]] | None = None,
        early: bool = True,
        rule: str = "auto",
        default_rule: str | None = None,
        context_lag: int | None = None,
        context_modality: str | None = None,
        recipes: Mapping[str, Mapping[str, Any]] | None = None,
        ft_mode: str = "weight",
        seed: int = 0,
        learned: Mapping[str, Any] | None = None,
        novelty_share: float = DEFAULT_NOVELTY_SHARE,
        **detector_params: Any,
    ):
        # stored as given (scikit-learn's rule: ``clone`` checks each parameter comes back as the same object);
        # `member_sets` and `recipe_sets` resolve the defaults
        self.modalities = tuple(modalities)
        self.members = members
        self.early = early
        self.rule = rule
        self.default_rule = default_rule
        self.context_lag = context_lag
        self.context_modality = context_modality  # the modality whose change over context_lag ticks is a member
        self.recipes = recipes
        self.ft_mode = ft_mode
        self.seed = seed
        # a hybrid: LearnedDetector settings (model/learned.py) of a member trained on the labelled drops
        self.learned = learned
        self.novelty_share = novelty_share
        self.detector_params = dict(detector_params)

    _FIELDS = ("modalities", "members", "early", "rule", "default_rule", "context_lag", "context_modality", "recipes",
               "ft_mode", "seed", "learned", "novelty_share")

    @property
    def member_sets(self) -> dict[str, tuple[str, ...]]:
        """Member name -> its modalities: ``members``, else each modality alone and (``early``) all of them."""
        if self.members is not None:
            return {k: tuple(v) for k, v in self.members.items()}
        sets = {m: (m,) for m in self.modalities}
        if self.early and len(self.modalities) > 1:
            sets["early"] = self.modalities
        return sets

    @property
    def recipe_sets(self) -> dict[str, dict[str, Any]]:
        """Recipe name -> NAPDetector settings tried per member (``recipes``, else the default recipe alone)."""
        return {k: dict(v) for k, v in (self.recipes or {"default": {}}).items()}

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        return {**{name: getattr(self, name) for name in self._FIELDS}, **self.detector_params}

    def set_params(self, **params: Any) -> "FusedDetector":
        """Set parameters by name (scikit-learn semantics), so ``sklearn.base.clone`` makes an unfitted copy."""
        for name, value in params.items():
            if name == "modalities":
                self.modalities = tuple(value)
            elif name in self._FIELDS:
                setattr(self, name, value)
            else:
                self.detector_params[name] = value
        return self

    @property
    def kind_(self) -> str:
        """"hybrid" when a member learns from labelled drops (the paper's NAP members beside it), else "paper"."""
        return "hybrid" if self.learned is not None else "paper"

    # -- scoring precision: the NAP members' (the learned member's trees have one precision) ----------
    def _nap_members(self) -> list[SlipDetector]:
        return [det for det in getattr(self, "detectors_", {}).values() if isinstance(det, SlipDetector)]

    @property
    def inference_dtypes(self) -> tuple[str, ...]:
        """The precisions every NAP member offers (float32 alone before `fit`)."""
        from .nap import INFERENCE_DTYPES

        members = self._nap_members()
        if not members:
            return ("float32",)
        return tuple(name for name in INFERENCE_DTYPES if all(name in m.inference_dtypes for m in members))

    def set_inference_dtype(self, name: str) -> None:
        """Every NAP member scores at ``name``; the calibrators, rule and policy stay those of `nap_precision_`."""
        super().set_inference_dtype(name)
        for member in self._nap_members():
            member.set_inference_dtype(name)
        self.detector_params["inference_dtype"] = name

    @property
    def nap_precision_(self) -> str:
        """The precision the members' NAP statistics, hence the calibrators, rule and policy, were fitted on
        (one for all: the members are built with the same ``inference_dtype``)."""
        fitted = {m.nap_precision_ for m in self._nap_members()}
        return fitted.pop() if len(fitted) == 1 else "float32"

    # -- member inputs --------------------------------------------------------
    def _member_inputs(
        self, features: Mapping[str, Any], trial_id: Any | None, relative_rows: Any | None = None,
    ) -> dict[str, dict[str, np.ndarray]]:
        inputs = self._set_inputs(features)
        if self.learned is not None:
            inputs[LEARNED] = {m: features[m] for m in self.modalities if m in features}
        if self.context_lag and self.context_modality:
            m = self.context_modality
            if relative_rows is None:
                if trial_id is None:
                    raise ModelError("fusion: context_lag needs trial_id with the rows (in time order per trial), "
                                     "or relative_rows from a context_stream()")
                relative_rows = relative(features[m], trial_id, self.context_lag)
            inputs[f"{m}_rel"] = {m: np.asarray(relative_rows)}
        return inputs

    def _set_inputs(self, features: Mapping[str, Any]) -> dict[str, dict[str, np.ndarray]]:
        """Each NAP member of `member_sets` -> its modalities' rows (no history needed)."""
        return {name: self._set_input(features, name) for name in self.member_sets}

    def _set_input(self, features: Mapping[str, Any], name: str) -> dict[str, np.ndarray]:
        """One NAP member's modalities' rows."""
        return {m: features[m] for m in self.member_sets[name] if m in features}

    def history_stream(self) -> "FusedHistory | None":
        """A fresh per-trial stream of what the members with history take (the context member's relative rows,
        the learned member's windows): push each tick's rows (modality -> 1-row array), in time order, and pass
        what it returns as keyword arguments of `member_surprises`. None when no member has history."""
        self._check_fitted()
        context = RelativeStream(int(self.context_lag)) if self.context_lag and self.context_modality else None
        learned = self.detectors_[LEARNED].history_stream() if LEARNED in self.detectors_ else None
        if context is None and learned is None:
            return None
        return FusedHistory(self.context_modality, context, learned)

    def _member_modalities(self) -> dict[str, tuple[str, ...]]:
        mods = self.member_sets
        if self.context_lag and self.context_modality:
            mods[f"{self.context_modality}_rel"] = (self.context_modality,)
        if self.learned is not None:
            mods[LEARNED] = self.modalities
        return mods

    # -- estimator --------------------------------------------------------------
    def fit(
        self,
        features: Mapping[str, Any],
        val_features: Mapping[str, Any] | None = None,
        *,
        context: Mapping[str, Any] | None = None,
        tune_features: Mapping[str, Any] | None = None,
        tune_label: Any | None = None,
        trial_id: Any | None = None,
        val_trial_id: Any | None = None,
        tune_trial_id: Any | None = None,
        labelled_features: Mapping[str, Any] | None = None,
        labelled_label: Any | None = None,
        labelled_trial_id: Any | None = None,
        drop_sources: Mapping[str, str] | None = None,
        labelled_periods: Any | None = None,
    ) -> "FusedDetector":
        """Members on the normal training rows (validation normal rows for early stopping and calibration).

        ``tune_features`` / ``tune_label``: rows of the validation trials with their slip rows (label 1), to
        choose the rule; without them (or without both classes) ``default_rule`` is used. ``context``: the
        split the rows came from, kept as ``training_context_`` (as SlipDetector). ``threshold_``: the
        ``threshold_quantile`` of the fused scores of the validation rows.

        A hybrid (``learned`` set) also needs ``labelled_features`` / ``labelled_label`` / ``labelled_trial_id``:
        the training trials' rows, normal and slip, in time order per trial: its learned member trains on them
        (``drop_sources``: where each trial's drop time came from; ``labelled_periods``: each row's recording period,
        for its ``drift_cut``). Validation trials choose the rule, never train.
        """
        if val_features is None:
            raise ModelError("fusion: fit needs val_features (normal validation rows) to calibrate each member")
        if self.learned is not None:
            if labelled_features is None or labelled_label is None or labelled_trial_id is None:
                raise ModelError("fusion: a hybrid's learned member needs labelled_features, labelled_label and "
                                 "labelled_trial_id (the training trials' rows, normal and slip)")
            if not 0 < float(self.novelty_share) < 1:
                raise ModelError(f"fusion: novelty_share {self.novelty_share!r} must lie in (0, 1)")
        self.training_context_ = dict(context or {})
        self._reset_alarm_policy()
        train_in = self._member_inputs(features, trial_id)
        val_in = self._member_inputs(val_features, val_trial_id)
        can_tune = tune_features is not None and tune_label is not None and 0 < int(np.sum(tune_label)) < len(tune_label)
        tune_in = self._member_inputs(tune_features, tune_trial_id) if can_tune else None
        self.detectors_: dict[str, SlipDetector] = {}
        self.calibrators_: dict[str, TailCalibrator] = {}
        self.recalibrators_: dict[str, TailCalibrator] = {}  # set by out-of-fold policy tuning (set_recalibration)
        self.member_recipe_: dict[str, str] = {}
        self.recipe_table_: dict[str, dict[str, float]] = {}
        for name, mods in self._member_modalities().items():
            if name == LEARNED:
                from .learned import LearnedDetector

                det = LearnedDetector(modalities=mods, ft_mode=self.ft_mode, seed=self.seed, **self.learned)
                det.fit({m: labelled_features[m] for m in mods}, labelled_label, trial_id=labelled_trial_id,
                        val_features=val_in[name], val_trial_id=val_trial_id, context=context, drop_sources=drop_sources,
                        periods=labelled_periods)
                self.member_recipe_[name], self.detectors_[name] = "learned", det
                self.calibrators_[name] = TailCalibrator.fit(det.score_samples(val_in[name], trial_id=val_trial_id))
                continue
            best = None
            recipes = self.recipe_sets
            for recipe, params in recipes.items():
                det = SlipDetector(modalities=mods, ft_mode=self.ft_mode, seed=self.seed, **{**self.detector_params, **params})
                det.fit(train_in[name], val_in[name], context=context)
                if len(recipes) == 1 or not can_tune:
                    best = (recipe, det)
                    break
                auc = float(roc_auc_score(np.asarray(tune_label).astype(int), det.score_samples(tune_in[name])))
                self.recipe_table_.setdefault(name, {})[recipe] = auc
                if best is None or auc > self.recipe_table_[name][best[0]]:
                    best = (recipe, det)
            self.member_recipe_[name], det = best
            self.detectors_[name] = det
            self.calibrators_[name] = TailCalibrator.fit(det.score_samples(val_in[name]))
        names = list(self.detectors_)
        self.rule_table_: list[tuple[str, float]] = []
        # Nothing to tune on: the paper's early fusion where it is a member (measured on the real tables, per-sample
        # protocol: summing in a useless sensor's surprise costs up to .05 AUROC), else the sum over the members.
        if self.default_rule:
            fallback = self.default_rule
        elif LEARNED in names:  # a hybrid keeps its NAP channel: the early-fused member where there is one
            nap = "early" if "early" in names else "+".join(n for n in names if n != LEARNED)
            fallback = f"novelty:{LEARNED}|{nap}"
        elif "early" in names:
            fallback = "single:early"
        else:
            fallback = f"sum:{'+'.join(names)}" if len(names) > 1 else f"single:{names[0]}"
        if self.rule != "auto":
            apply_rule(self.rule, {n: np.zeros(1) for n in names})  # validates
            self.rule_ = self.rule
        elif can_tune:
            surprises = self.member_surprises(tune_features, trial_id=tune_trial_id)
            label = np.asarray(tune_label).astype(int)
            for rule in candidate_rules(names, self._member_modalities()):
                fused = apply_rule(rule, surprises, self.novelty_share)
                self.rule_table_.append((rule, float(roc_auc_score(label, fused))))
            self.rule_ = max(self.rule_table_, key=lambda r: r[1])[0]  # first of the best: candidate order
        else:
            self.rule_ = fallback
        self.threshold_history_ = [self._validation_threshold(val_features, val_trial_id)]
        return self

    def _validation_threshold(self, val_features: Mapping[str, Any], val_trial_id: Any | None, why: str = "") -> dict:
        """Score the normal validation rows, set ``threshold_`` at their quantile; its threshold history entry."""
        self.validation_scores_ = self.score_samples(val_features, trial_id=val_trial_id)
        quantile = float(self.detector_params.get("threshold_quantile", NAP_DEFAULTS["threshold_quantile"]))
        self.threshold_ = float(np.quantile(self.validation_scores_, quantile))
        return threshold_entry(self.threshold_, f"quantile {quantile} of validation fused surprise{why}")

    def set_novelty_share(self, share: float, val_features: Mapping[str, Any], val_trial_id: Any | None = None,
                          ) -> "FusedDetector":
        """A hybrid's NAP-channel share, set after fitting (chosen by out-of-fold policy tuning): the validation
        scores and the quantile threshold are refreshed from ``val_features`` (the normal validation rows fit
        calibrated on), with a threshold history entry."""
        self._check_fitted()
        if not 0 < float(share) < 1:
            raise ModelError(f"fusion: novelty_share {share!r} must lie in (0, 1)")
        self.novelty_share = float(share)
        self.threshold_history_.append(self._validation_threshold(val_features, val_trial_id, f", NAP share {share:g}"))
        return self

    def set_recalibration(self, recalibrators: Mapping[str, TailCalibrator], val_features: Mapping[str, Any],
                          val_trial_id: Any | None = None) -> "FusedDetector":
        """Members calibrated once more on their out-of-fold surprises (`out_of_fold_recalibrators`), set by
        out-of-fold policy tuning: the validation scores and the quantile threshold are refreshed, with a
        threshold history entry naming them."""
        self._check_fitted()
        unknown = sorted(set(recalibrators) - set(self.detectors_))
        if unknown:
            raise ModelError(f"fusion: no member {', '.join(unknown)} to recalibrate")
        self.recalibrators_ = dict(recalibrators)
        names = recalibration_names(self.recalibrators_) or "none"
        self.threshold_history_.append(self._validation_threshold(val_features, val_trial_id,
                                                                  f", recalibrated out of fold: {names}"))
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "rule_"):
            raise ModelError("fusion: this detector is not fitted; call fit(...) first")

    @property
    def feature_shapes_(self) -> dict[str, tuple[int, ...]]:
        """Per-modality row shapes the members were fitted on where a modality allows several (the MFCC count)."""
        shapes: dict[str, tuple[int, ...]] = {}
        for det in getattr(self, "detectors_", {}).values():
            shapes.update(det.feature_shapes_)
        return shapes

    @property
    def image_modalities_(self) -> tuple[str, ...]:
        """The cameras some member computes something of per frame (`integrated_block`): worth doing ahead."""
        self._check_fitted()
        cameras = {m for det in self.detectors_.values() for m in det.image_modalities_}
        return tuple(m for m in self.modalities if m in cameras)

    def _scored_by_frame(self, name: str, modality_name: str) -> bool:
        """Whether a member's score is a function of one camera's frame alone (a NAP member on that camera)."""
        return name != LEARNED and tuple(self.detectors_[name].modalities) == (modality_name,)

    def integrated_block(self, modality_name: str, rows: Any) -> dict[str, np.ndarray]:
        """What the members take of one camera's frames, by member: the score of a member on that camera alone
        (n,), the integrated block (n, width) or window values of any other member on it. Online, a frame's
        block is computed once it has arrived, before the tick that uses it completes, and passed as
        ``integrated`` ({camera: block}): the tick then runs only what needs its other sensors."""
        if modality_name not in self.image_modalities_:
            raise ModelError(f"fusion: {modality_name!r} is not one of its cameras {self.image_modalities_}")
        out = {}
        for name, det in self.detectors_.items():
            if modality_name not in det.image_modalities_:
                continue
            if self._scored_by_frame(name, modality_name):
                out[name] = np.asarray(det.score_samples({modality_name: rows}), np.float64)
            else:
                out[name] = det.integrated_block(modality_name, rows)
        return out

    def member_scores(
        self, features: Mapping[str, Any], trial_id: Any | None = None, *, relative_rows: Any | None = None,
        windows: Any | None = None, integrated: Mapping[str, Mapping[str, np.ndarray]] | None = None,
        executor: Executor | None = None, history: Callable[[], Mapping[str, Any]] | None = None,
    ) -> dict[str, np.ndarray]:
        """Each member's own score (uncalibrated: NAP, or the learned member's log-odds), by member name.

        Members with history take it from ``trial_id`` (offline: whole trials in time order) or online from a
        `history_stream()`'s output for these rows: ``relative_rows`` (the context member), ``windows`` (the
        learned member), or ``history``, a call that pushes these rows into it and returns that output.
        ``integrated``: `integrated_block` of cameras' frames computed before, {camera: block}.
        ``executor``: the member with the widest input scores there while the others score on this thread, and
        ``history`` is pushed meanwhile (the online detector's ticks); each member's own computation, so the
        same scores either way.
        """
        if not hasattr(self, "detectors_"):
            raise ModelError("fusion: this detector is not fitted; call fit(...) first")
        pending = None
        if executor is not None:
            widest = self._widest_member(integrated)
            if widest is not None:
                blocks = member_blocks(integrated, widest)
                pending = widest, executor.submit(self.detectors_[widest].score_samples, self._set_input(features, widest),
                                                  integrated=blocks or None)
        if history is not None:
            pushed = history()
            relative_rows, windows = pushed.get("relative_rows", relative_rows), pushed.get("windows", windows)
        inputs = self._member_inputs(features, trial_id, relative_rows)
        out = {}
        for name, det in self.detectors_.items():
            blocks = member_blocks(integrated, name)
            frame = next((m for m in blocks if self._scored_by_frame(name, m)), None)
            if pending is not None and name == pending[0]:
                continue
            if name == LEARNED:
                out[name] = det.score_samples(inputs[name], trial_id=trial_id, windows=windows, integrated=blocks)
            elif frame is not None:  # the member's whole score, worked when the frame arrived
                out[name] = blocks[frame]
            else:
                out[name] = det.score_samples(inputs[name], integrated=blocks or None)
        if pending is not None:
            out[pending[0]] = pending[1].result()
        return {name: out[name] for name in self.detectors_}

    def _widest_member(self, integrated: Mapping[str, Mapping[str, np.ndarray]] | None) -> str | None:
        """The NAP member with the widest input that this call computes (not one scored when its frame arrived,
        not the context member, which needs the history): at batch 1 it reads most of a tick's weights."""
        names = [name for name in self.member_sets if name in self.detectors_
                 and not any(self._scored_by_frame(name, m) for m in member_blocks(integrated, name))]
        return max(names, key=lambda name: self.detectors_[name].n_features_in_, default=None)

    def member_surprises(
        self, features: Mapping[str, Any], trial_id: Any | None = None, *, relative_rows: Any | None = None,
        windows: Any | None = None, integrated: Mapping[str, Mapping[str, np.ndarray]] | None = None,
        executor: Executor | None = None, history: Callable[[], Mapping[str, Any]] | None = None,
        calibrators: Mapping[str, TailCalibrator] | None = None,
    ) -> dict[str, np.ndarray]:
        """Each member's calibrated surprise, -log P(normal validation score >= s): which sensor fired; a member
        in ``recalibrators_`` calibrated once more, on its out-of-fold surprises.
        ``calibrators``: members calibrated by these instead of this model's own (out-of-fold tuning)."""
        raw = self.member_scores(features, trial_id, relative_rows=relative_rows, windows=windows, integrated=integrated,
                                 executor=executor, history=history)
        use = {**self.calibrators_, **(calibrators or {})}
        return recalibrated({name: use[name].surprise(s) for name, s in raw.items()}, self.recalibrators_)

    def score_samples(self, features: Mapping[str, Any], kind: str | None = None, *, trial_id: Any | None = None,
                      relative_rows: Any | None = None, windows: Any | None = None,
                      integrated: Mapping[str, Mapping[str, np.ndarray]] | None = None) -> np.ndarray:
        """Fused score (higher = more anomalous) by the chosen rule; ``kind`` None or "fused" (members score NAP)."""
        self._check_fitted()
        if kind not in (None, "fused"):
            raise ModelError(f"fusion: score kind {kind!r} is not available; a fused model scores the members' "
                             "calibrated NAP (kind None); see member_scores / member_surprises")
        return self.fuse(self.member_surprises(features, trial_id, relative_rows=relative_rows, windows=windows,
                                               integrated=integrated))

    def outside_range(self, features: Mapping[str, Any], trial_id: Any, counted: Any | None = None) -> Any | None:
        """The learned member's `outside_range` (None without one: a fused model of NAP members only)."""
        self._check_fitted()
        learned = self.detectors_.get(LEARNED)
        return None if learned is None else learned.outside_range({m: features[m] for m in learned.inputs_}, trial_id,
                                                                  counted)

    def outside_report(self, outside: np.ndarray, ticks: int) -> Any | None:
        """The learned member's `outside_report` of ticks counted online (None without one)."""
        self._check_fitted()
        learned = self.detectors_.get(LEARNED)
        return None if learned is None else learned.outside_report(outside, ticks)

    def side_scores(self, features: Mapping[str, Any], trial_id: Any | None = None) -> dict[str, np.ndarray]:
        """Each member's calibrated surprise, ``surprise_<member>`` (a fused model has no SAP of its own)."""
        return {f"surprise_{name}": v for name, v in self.member_surprises(features, trial_id).items()}

    def fuse(self, surprises: Mapping[str, np.ndarray]) -> np.ndarray:
        """The fused score of `member_surprises`' output (the online detector logs both from one pass)."""
        self._check_fitted()
        return apply_rule(self.rule_, surprises, self.novelty_share)

    def channel(self, surprises: Mapping[str, float]) -> str:
        """Which member's weighted surprise makes the fused score of one tick (the channel that fired)."""
        self._check_fitted()
        return str(firing_member(self.rule_, surprises, self.novelty_share))

    def describe(self) -> dict[str, Any]:
        self._check_fitted()
        return {
            "rule": self.rule_, "member_recipe": self.member_recipe_, "recipe_table": self.recipe_table_, "members": {k: list(v) for k, v in self._member_modalities().items()},
            "rule_table": self.rule_table_,
            "calibration": {k: c.to_dict() for k, c in self.calibrators_.items()},
            "recalibration": {k: c.to_dict() for k, c in self.recalibrators_.items()},
        }

    # -- persistence ------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        """Atomically write one model file: every member's state under a prefix, the calibrators, the rule."""
        self._check_fitted()
        members, tensors = {}, {}
        for name, det in self.detectors_.items():
            members[name], member_tensors = det._state()
            members[name]["class"] = type(det).__name__
            tensors.update({f"member.{name}.{k}": v for k, v in member_tensors.items()})
            tensors[f"calibrator.{name}.sorted"] = self.calibrators_[name].sorted_scores
        for name, again in self.recalibrators_.items():
            tensors[f"recalibrator.{name}.sorted"] = again.sorted_scores
        tensors["validation_scores"] = np.asarray(self.validation_scores_, np.float64)
        header = {
            "params": self.get_params(),
            "members": members,
            "member_order": list(self.detectors_),
            "member_recipe": self.member_recipe_,
            "recipe_table": self.recipe_table_,
            "calibrators": {name: c.to_dict() for name, c in self.calibrators_.items()},
            "recalibrators": {name: c.to_dict() for name, c in self.recalibrators_.items()},
            "rule": self.rule_,
            "rule_table": [list(r) for r in self.rule_table_],
            "threshold": self.threshold_,
            "threshold_history": self.threshold_history_,
            "training_context": self.training_context_,
            "alarm_policy": self._alarm_policy_header(),
        }
        write_model_file(path, type(self).__name__, header, tensors)

    @classmethod
    def _from_file(cls, path: Path | str, header: dict[str, Any], tensors: dict[str, np.ndarray]) -> "FusedDetector":
        with model_file_errors(path):
            params = dict(header["params"])
            model = cls(**params)
            lag = model.context_lag
            if lag is not None and (type(lag) is not int or lag < 1 or model.context_modality not in model.modalities):
                raise ValueError(f"context_lag {lag!r} on {model.context_modality!r} is not a tick count on one of its modalities")
            order = list(header["member_order"])
            if sorted(order) != sorted(model._member_modalities()):
                raise ValueError("the stored members are not the detector's")
            model.detectors_, model.calibrators_ = {}, {}
            for name in order:
                restore = _member_class(header["members"][name].get("class", "SlipDetector"))._restore
                model.detectors_[name] = restore(header["members"][name], tensors, prefix=f"member.{name}.")
                model.calibrators_[name] = TailCalibrator.from_dict(header["calibrators"][name], tensors[f"calibrator.{name}.sorted"])
            # files before out-of-fold recalibration have none: their members score as they did
            stored = dict(header.get("recalibrators") or {})
            if not set(stored) <= set(order):
                raise ValueError("a recalibrated member is not one of the detector's")
            model.recalibrators_ = {name: TailCalibrator.from_dict(c, tensors[f"recalibrator.{name}.sorted"])
                                    for name, c in stored.items()}
            model.member_recipe_ = dict(header["member_recipe"])
            model.recipe_table_ = dict(header["recipe_table"])
            model.rule_table_ = [(str(r), float(a)) for r, a in header["rule_table"]]
            apply_rule(str(header["rule"]), {n: np.zeros(1) for n in order})  # validates
            model.rule_ = str(header["rule"])
            model.validation_scores_ = tensors["validation_scores"]
            model.threshold_ = float(header["threshold"])
            model.threshold_history_ = list(header["threshold_history"])
            model.training_context_ = dict(header.get("training_context") or {})
            model._restore_alarm_policy(header.get("alarm_policy"))
        return model

    @classmethod
    def load(cls, path: Path | str) -> "FusedDetector":
        header, tensors = read_model_file(path, expected_class=cls.__name__)
        return cls._from_file(path, header, tensors)


def _member_class(name: str) -> type:
    """The class of a stored member (files before hybrids store only SlipDetectors, without a name)."""
    from .learned import LearnedDetector

    classes = {"SlipDetector": SlipDetector, "LearnedDetector": LearnedDetector}
    if name not in classes:
        raise ValueError(f"member class {name!r} is unknown")
    return classes[name]


def member_blocks(integrated: Mapping[str, Mapping[str, np.ndarray]] | None, name: str) -> dict[str, np.ndarray]:
    """One member's part of `FusedDetector.integrated_block` outputs ({camera: block}), {camera: its block}."""
    return {m: blocks[name] for m, blocks in (integrated or {}).items() if name in blocks}


class FusedHistory:
    """One trial's history online for a fused model: ``push(rows)`` -> the keyword arguments of `member_surprises`."""

    def __init__(self, context_modality: str | None, context: RelativeStream | None, learned: Any | None):
        self.context_modality = context_modality
        self.context = context
        self.learned = learned

    def fork(self) -> "FusedHistory":
        """A copy of the trial's history so far that goes on on its own (a tick scored ahead pushes into a fork)."""
        return FusedHistory(self.context_modality, self.context.fork() if self.context is not None else None,
                            self.learned.fork() if self.learned is not None else None)

    def outside_counts(self) -> tuple[np.ndarray, int] | None:
        """The learned member's `TrialWindows.outside_counts` (None without a learned member)."""
        return None if self.learned is None else self.learned.outside_counts()

    def push(self, rows: Mapping[str, Any], integrated: Mapping[str, Mapping[str, np.ndarray]] | None = None) -> dict[str, np.ndarray]:
        """``integrated``: the fused model's `integrated_block` of this tick's frames (the learned member's part
        of them feeds its windows)."""
        out = {}
        if self.context is not None:
            out["relative_rows"] = self.context.push(rows[self.context_modality])
        if self.learned is not None:
            out.update(self.learned.push(rows, integrated=member_blocks(integrated, LEARNED)))
        return out
