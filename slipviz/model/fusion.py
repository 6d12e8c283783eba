"""Late fusion that never loses to its best sensor: calibrated per-modality scores, a rule chosen on validation.

Members are SlipDetectors on a subset of the modalities: by default each
modality alone, and all of them together (the paper's early fusion, kept as
the member "early"). Each member's score is calibrated on the *normal
validation rows* into a surprise, -log P(normal score >= s):

* up to the 90 % quantile u of the validation scores, the empirical tail
  probability (1 + #{v >= s}) / (n + 1);
* above it, an exponential tail fitted to the excesses over u (on log scores
  when every score is positive), so the surprise keeps growing past the
  largest validation score instead of saturating (a saturated tail ties the
  strongest alarms of one sensor and wastes its ranking).

A surprise is on the same scale for every sensor (a tail probability), so
sums and maxima across sensors are meaningful. The fused score is one rule:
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
the rows, in time order.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sklearn.metrics import roc_auc_score

from slipviz.features.context import relative

from slipviz.features.modalities import PAPER_MODALITIES

from .errors import ModelError
from .pipeline import SlipDetector

TAIL_QUANTILE = 0.9
FUSION_RULES = ("single", "sum", "max")


@dataclass(frozen=True)
class TailCalibrator:
    """Score -> surprise = -log(tail probability under the validation normal scores)."""

    sorted_scores: np.ndarray  # validation normal scores, ascending (in the calibrated space)
    u: float
    beta: float
    p0: float
    log: bool

    @classmethod
    def fit(cls, scores: Any, tail_quantile: float = TAIL_QUANTILE) -> "TailCalibrator":
        raw = np.asarray(scores, dtype=np.float64)
        if raw.ndim != 1 or len(raw) < 2 or not np.isfinite(raw).all():
            raise ModelError("fusion: calibration needs at least 2 finite validation scores")
        use_log = bool((raw > 0).all())
        v = np.sort(np.log(raw) if use_log else raw)
        u = float(np.quantile(v, tail_quantile))
        excess = v[v > u] - u
        spread = float(np.std(v)) or 1.0
        beta = float(excess.mean()) if len(excess) and excess.mean() > 0 else spread
        p0 = (1.0 + float((v > u).sum())) / (len(v) + 1.0)
        return cls(v, u, beta, p0, use_log)

    def surprise(self, scores: Any) -> np.ndarray:
        s = np.asarray(scores, dtype=np.float64)
        if self.log:
            s = np.log(np.maximum(s, np.finfo(np.float64).tiny))
        n = len(self.sorted_scores)
        at_least = n - np.searchsorted(self.sorted_scores, s, side="left")
        p = (1.0 + at_least) / (n + 1.0)
        tail = self.p0 * np.exp(-(s - self.u) / self.beta)
        p = np.where(s > self.u, np.minimum(tail, self.p0), p)
        return -np.log(p)

    def to_dict(self) -> dict[str, Any]:
        return {"u": self.u, "beta": self.beta, "p0": self.p0, "log": self.log, "n": len(self.sorted_scores)}


def candidate_rules(members: Sequence[str]) -> list[str]:
    """"single:m" for each member, then "sum:a+b.." and "max:a+b.." for every subset of two or more."""
    rules = [f"single:{m}" for m in members]
    subsets = [c for r in range(2, len(members) + 1) for c in itertools.combinations(members, r)]
    rules += [f"sum:{'+'.join(c)}" for c in subsets]
    rules += [f"max:{'+'.join(c)}" for c in subsets]
    return rules


def apply_rule(rule: str, surprises: Mapping[str, np.ndarray]) -> np.ndarray:
    kind, _, names = rule.partition(":")
    parts = names.split("+")
    if kind not in FUSION_RULES or not names or any(p not in surprises for p in parts):
        raise ModelError(f"fusion: rule {rule!r} is not one of single:/sum:/max: over {sorted(surprises)}")
    stack = np.stack([surprises[p] for p in parts])
    if kind == "max":
        return stack.max(axis=0)
    return stack.sum(axis=0)


class FusedDetector:
    """Per-modality detectors + the early-fused one, calibrated, combined by a rule chosen on validation."""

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
        **detector_params: Any,
    ):
        self.modalities = tuple(modalities)
        if members is None:
            members = {m: (m,) for m in self.modalities}
            if early and len(self.modalities) > 1:
                members["early"] = self.modalities
        self.members = {k: tuple(v) for k, v in members.items()}
        self.rule = rule
        self.default_rule = default_rule
        self.context_lag = context_lag
        self.context_modality = context_modality  # the modality whose change over context_lag ticks is a member
        self.recipes = {k: dict(v) for k, v in (recipes or {"default": {}}).items()}
        self.ft_mode = ft_mode
        self.seed = seed
        self.detector_params = dict(detector_params)

    def get_params(self) -> dict[str, Any]:
        return {
            "modalities": list(self.modalities), "members": {k: list(v) for k, v in self.members.items()},
            "rule": self.rule, "default_rule": self.default_rule, "context_lag": self.context_lag,
            "context_modality": self.context_modality,
            "recipes": self.recipes, "ft_mode": self.ft_mode, "seed": self.seed, **self.detector_params,
        }

    # -- member inputs --------------------------------------------------------
    def _member_inputs(self, features: Mapping[str, Any], trial_id: Any | None) -> dict[str, dict[str, np.ndarray]]:
        inputs = {name: {m: features[m] for m in mods if m in features} for name, mods in self.members.items()}
        if self.context_lag and self.context_modality:
            if trial_id is None:
                raise ModelError("fusion: context_lag needs trial_id with the rows (in time order per trial)")
            m = self.context_modality
            inputs[f"{m}_rel"] = {m: relative(features[m], trial_id, self.context_lag)}
        return inputs

    def _member_modalities(self) -> dict[str, tuple[str, ...]]:
        mods = dict(self.members)
        if self.context_lag and self.context_modality:
            mods[f"{self.context_modality}_rel"] = (self.context_modality,)
        return mods

    # -- estimator --------------------------------------------------------------
    def fit(
        self,
        features: Mapping[str, Any],
        val_features: Mapping[str, Any],
        tune_features: Mapping[str, Any] | None = None,
        tune_label: Any | None = None,
        trial_id: Any | None = None,
        val_trial_id: Any | None = None,
        tune_trial_id: Any | None = None,
    ) -> "FusedDetector":
        """Members on the normal training rows (validation normal rows for early stopping and calibration).

        ``tune_features`` / ``tune_label``: rows of the validation trials with their slip rows (label 1), to
        choose the rule; without them (or without both classes) ``default_rule`` is used.
        """
        train_in = self._member_inputs(features, trial_id)
        val_in = self._member_inputs(val_features, val_trial_id)
        can_tune = tune_features is not None and tune_label is not None and 0 < int(np.sum(tune_label)) < len(tune_label)
        tune_in = self._member_inputs(tune_features, tune_trial_id) if can_tune else None
        self.detectors_: dict[str, SlipDetector] = {}
        self.calibrators_: dict[str, TailCalibrator] = {}
        self.member_recipe_: dict[str, str] = {}
        self.recipe_table_: dict[str, dict[str, float]] = {}
        for name, mods in self._member_modalities().items():
            best = None
            for recipe, params in self.recipes.items():
                det = SlipDetector(modalities=mods, ft_mode=self.ft_mode, seed=self.seed, **{**self.detector_params, **params})
                det.fit(train_in[name], val_in[name])
                if len(self.recipes) == 1 or not can_tune:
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
        elif "early" in names:
            fallback = "single:early"
        else:
            fallback = f"sum:{'+'.join(names)}" if len(names) > 1 else f"single:{names[0]}"
        if self.rule != "auto":
            apply_rule(self.rule, {n: np.zeros(1) for n in names})  # validates
            self.rule_ = self.rule
        elif can_tune:
            surprises = self.surprises(tune_features, tune_trial_id)
            label = np.asarray(tune_label).astype(int)
            for rule in candidate_rules(names):
                self.rule_table_.append((rule, float(roc_auc_score(label, apply_rule(rule, surprises)))))
            self.rule_ = max(self.rule_table_, key=lambda r: r[1])[0]  # first of the best: candidate order
        else:
            self.rule_ = fallback
        self.validation_scores_ = self.score_samples(val_features, val_trial_id)
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "rule_"):
            raise ModelError("fusion: this detector is not fitted; call fit(...) first")

    def member_scores(self, features: Mapping[str, Any], trial_id: Any | None = None) -> dict[str, np.ndarray]:
        if not hasattr(self, "detectors_"):
            raise ModelError("fusion: this detector is not fitted; call fit(...) first")
        inputs = self._member_inputs(features, trial_id)
        return {name: det.score_samples(inputs[name]) for name, det in self.detectors_.items()}

    def surprises(self, features: Mapping[str, Any], trial_id: Any | None = None) -> dict[str, np.ndarray]:
        raw = self.member_scores(features, trial_id)
        return {name: self.calibrators_[name].surprise(s) for name, s in raw.items()}

    def score_samples(self, features: Mapping[str, Any], trial_id: Any | None = None) -> np.ndarray:
        """Fused score (higher = more anomalous) by the chosen rule."""
        self._check_fitted()
        return apply_rule(self.rule_, self.surprises(features, trial_id))

    def describe(self) -> dict[str, Any]:
        self._check_fitted()
        return {
            "rule": self.rule_, "member_recipe": self.member_recipe_, "recipe_table": self.recipe_table_, "members": {k: list(v) for k, v in self._member_modalities().items()},
            "rule_table": self.rule_table_,
            "calibration": {k: c.to_dict() for k, c in self.calibrators_.items()},
        }
