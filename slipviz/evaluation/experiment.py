"""Train and evaluate detectors on a FeatureTable: one run, or the ablation grid.

A run = a split of the table (by trial, or the paper's per-sample protocol),
a SlipDetector fitted on the normal training rows with the normal validation
rows for early stopping and the threshold, and the test rows scored. With
``TrainConfig.fusion = "late"`` the detector is a FusedDetector (one member
per sensor plus the early-fused one, calibrated on the validation normal
rows), whose rule is chosen on the validation trials' rows, normal and slip. Nothing
of the test rows reaches the fit: min-max scaling, NAP statistics and the
threshold all come from training / validation rows.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from slipviz.engine import one_thread
from slipviz.errors import warn
from slipviz.evaluation.nap_channel import account as nap_account, false_alarms_by_member
from slipviz.evaluation.report import SENSOR_SETS, TABLE_FUSION, Result, result_filename, save_result
from slipviz.evaluation.scores import side_scores
from slipviz.evaluation.split import PROTOCOLS, Split, make_split, recording_periods
from slipviz.features.dataset import DatasetError, FeatureTable
from slipviz.features.modalities import PAPER_MODALITIES
from slipviz.model.defaults import DEFAULT_RECIPE, NAP_DEFAULTS, RECIPES
from slipviz.model.errors import ModelError
from slipviz.model.fusion import (LEARNED, FusedDetector, apply_rule, out_of_fold_recalibrators, recalibrated,
                                  recalibration_names)
from slipviz.model.pipeline import SlipDetector
from slipviz.model.policy import TICK_S


_DEFAULTS = NAP_DEFAULTS  # written once, in model/defaults.py
#: "early": the paper's one detector on every sensor; "late": model/fusion.py's FusedDetector
FUSIONS = ("early", "late")
#: `train --detector`: "paper" (the unsupervised NAP, as the paper; `fusion` says early or late), "learned" (trees on
#: causal windows trained on the training trials' labelled drops, model/learned.py), "hybrid" (the late-fused NAP
#: members + the learned one, a rule that keeps a NAP channel chosen on the validation trials)
DETECTORS = ("paper", "learned", "hybrid")
#: fewer test trials than this and the test metrics get a warning
MIN_TEST_TRIALS = 5
#: the out-of-fold alarm policy of learned and hybrid detectors (TrainConfig.policy_folds None): its folds, and
#: the training and validation trials it needs (measured: docs/learning-from-labels.md, "Out-of-fold policy")
AUTO_POLICY_FOLDS = 4
MIN_FOLD_TRIALS = 40
#: the smaller NAP-channel shares a hybrid's out-of-fold policy tuning may choose beside `TrainConfig.novelty_share`
#: by default: none. 0.15 helped the pooled real tables but let a drop of a kind nobody labelled through in 5 of 12
#: tuning draws of tests/test_learned.py's check under scikit-learn 1.9 (docs/learning-from-labels.md, "The NAP
#: channel's share, chosen out of fold"); `TrainConfig.smaller_novelty_shares` offers it again
SMALLER_NOVELTY_SHARES: tuple[float, ...] = ()


@dataclass
class TrainConfig:
    """Everything that shapes a training run; all of it is stored with the model.

    ``recipe`` names a set of NAPDetector settings (model/defaults.py RECIPES: "default", "paper"); every
    field left None takes the recipe's value, a field given overrides it.
    """

    seed: int = 0
    protocol: str = "trial"
    recipe: str = DEFAULT_RECIPE
    max_epochs: int | None = None
    patience: int | None = None
    batch_size: int | None = None
    lr: float | None = None
    bottleneck: int | float | None = None  # None: the recipe's (use extra={"bottleneck": None} for the automatic rule)
    hidden_layer_sizes: tuple[int, ...] | None = None
    threshold_quantile: float = _DEFAULTS["threshold_quantile"]
    #: alarm policy tuned on the validation trials to at most this many false alarms per minute (None: the paper's
    #: rule, every tick over the threshold); only with whole-trial splits
    max_false_alarms_per_min: float | None = 1.0
    #: "early" (the paper's detector on all sensors) or "late" (per-sensor members + the early one, a rule chosen on validation)
    fusion: str = "early"
    #: late fusion only: a member on F/T relative to its mean over the previous this many ticks (5 = 0.5 s), kept
    #: by the rule when validation says it helps; needs whole trials (protocol "trial")
    context_lag: int | None = None
    extra: dict = field(default_factory=dict)  # further SlipDetector keyword arguments
    #: DETECTORS: what learns from what (a learned or hybrid detector needs labelled drops in the training trials)
    detector: str = "paper"
    #: LearnedDetector settings of a learned or hybrid detector (window_ticks, max_iter, ...)
    learned: dict = field(default_factory=dict)
    #: a hybrid's share of the false-alarm rate kept for its NAP channel
    novelty_share: float = 0.25
    #: how the alarm policy's false alarms are counted on the validation trials (evaluation/policy.py ESTIMATES):
    #: None = "empirical" for the paper's detector (as before), "tail" with a margin for those that learn from
    #: labels (their validation drops fit them well, so the empirical rule sat at the edge of the drops' scores)
    policy_estimate: str | None = None
    #: with the tail estimate: the policy aims at this fraction of the false-alarm budget on validation
    policy_margin: float = 0.5
    #: > 1: the alarm policy is tuned on out-of-fold scores of every training and validation trial (each scored by
    #: a model of the same settings fitted without it), not on the validation trials alone: about 4x the minutes
    #: of normal operation, for this many extra fits (`out_of_fold_scores`); 0: validation trials alone; None
    #: (auto): `AUTO_POLICY_FOLDS` for a detector that learns from labels when the training and validation trials
    #: number at least `MIN_FOLD_TRIALS` and the training trials are at least as many as the validation trials,
    #: else 0 (`policy_folds_for`)
    policy_folds: int | None = None
    #: a hybrid tuned out of fold: the NAP channel's share is chosen on the out-of-fold scores among
    #: ``novelty_share`` and the ``smaller_novelty_shares`` below it (most out-of-fold drops at the policy, ties to
    #: the larger share); False: ``novelty_share`` as given
    choose_novelty_share: bool = True
    smaller_novelty_shares: tuple[float, ...] = SMALLER_NOVELTY_SHARES

    def novelty_shares(self) -> tuple[float, ...]:
        """The NAP-channel shares out-of-fold tuning chooses among, largest first."""
        if not self.choose_novelty_share:
            return (float(self.novelty_share),)
        return (float(self.novelty_share), *(s for s in self.smaller_novelty_shares if s < float(self.novelty_share)))

    def __post_init__(self):
        if self.detector not in DETECTORS:
            raise ModelError(f"training: --detector {self.detector!r} is not one of {', '.join(DETECTORS)}")
        if self.detector != "paper" and self.protocol != "trial":
            raise ModelError(f"--detector {self.detector}: it learns from the training trials' drops, and the paper's "
                             "per-sample split puts every drop in the test set; use --protocol trial")
        if self.detector == "learned" and (self.fusion != "early" or self.context_lag):
            raise ModelError("--detector learned is one scorer over every sensor; for NAP members beside it use "
                             "--detector hybrid")
        if self.detector == "hybrid":
            self.fusion = "late"  # a hybrid is late fusion with a learned member
        if not 0 < float(self.novelty_share) < 1:
            raise ModelError(f"--novelty-share {self.novelty_share!r} must lie in (0, 1) (0.25: a quarter of the "
                             "false alarms the policy allows go to the NAP channel)")
        folds = self.policy_folds
        if folds is not None and (isinstance(folds, bool) or not isinstance(folds, int) or folds < 0 or folds == 1):
            raise ModelError(f"--policy-folds {folds!r}: give 0 (the validation trials alone) or a number of folds >= 2")
        if folds and self.protocol != "trial":
            raise ModelError(f"--policy-folds {folds}: out-of-fold scores need whole trials; use --protocol trial")
        if self.fusion not in FUSIONS:
            raise ModelError(f"training: fusion {self.fusion!r} is not one of {', '.join(FUSIONS)}")
        lag = self.context_lag
        if lag is not None:
            if not (isinstance(lag, int) and not isinstance(lag, bool) and lag >= 1):
                raise ModelError(f"--context-lag {lag!r}: give a number of ticks >= 1 (5 = the last 0.5 s)")
            if self.fusion != "late":
                raise ModelError(f"--context-lag {lag}: the context member is part of late fusion; add --fusion late")
            if self.protocol != "trial":
                raise ModelError(f"--context-lag {lag}: it needs whole trials (a row's last ticks); use --protocol trial")
        if self.recipe not in RECIPES:
            raise ModelError(f"training: recipe {self.recipe!r} is not one of {', '.join(RECIPES)}")
        if self.hidden_layer_sizes is not None:
            self.hidden_layer_sizes = tuple(int(w) for w in self.hidden_layer_sizes)

    def policy_folds_for(self, n_train: int, n_val: int) -> int:
        """The folds the alarm policy is tuned with on a split of ``n_train`` training and ``n_val`` validation
        trials: ``policy_folds`` when given, else (auto) `AUTO_POLICY_FOLDS` for learned and hybrid detectors
        on at least `MIN_FOLD_TRIALS` trials of which at least half train, else 0 (the validation trials alone).

        Each fold model is fitted on ~56 % of *all* these trials (training and validation), so its scores stand
        for the final model's only when the final model trains on about as many: with fewer trials in all (the
        demo's 17: 0/5 drops instead of 5/5) or few training trials beside many validation ones (5 labelled
        training trials and ~96 validation trials: fold models learned from ~55) the fold models are much
        stronger or weaker than the final one and the policy tuned on them does not suit it (the learning
        curve at k = 5 / 10 / 20: 40 / 38 / 70 % of drops out of fold against 65 / 75 / 83 % on validation,
        docs/learning-from-labels.md). The paper's detector keeps its old rule."""
        if self.policy_folds is not None:
            return int(self.policy_folds)
        enough = n_train + n_val >= MIN_FOLD_TRIALS and n_train >= n_val
        return AUTO_POLICY_FOLDS if self.detector != "paper" and enough else 0

    def policy_tuning(self) -> tuple[str, float]:
        """(estimate, margin) the alarm policy is tuned with (`policy_estimate`)."""
        estimate = self.policy_estimate or ("empirical" if self.detector == "paper" else "tail")
        return estimate, (1.0 if estimate == "empirical" else float(self.policy_margin))

    def detector_kwargs(self) -> dict:
        """The recipe's settings, then every field given, then ``extra``."""
        given = {name: getattr(self, name) for name in
                 ("max_epochs", "patience", "batch_size", "lr", "bottleneck", "hidden_layer_sizes")
                 if getattr(self, name) is not None}
        return {**RECIPES[self.recipe], **given, "seed": self.seed, "threshold_quantile": self.threshold_quantile,
                **self.extra}


def training_summary(detector: SlipDetector | FusedDetector) -> dict:
    """What training did: rows, epochs, gradient steps, the kept epoch, and a warning when it is the first or the last.

    A FusedDetector: each member's summary under "members", epochs / steps / seconds summed over them, the
    kept epoch and the warnings per member, and the fusion rule.
    """
    import math

    from slipviz.model.learned import LearnedDetector

    if isinstance(detector, LearnedDetector):
        learned = detector.training_summary_
        return {
            "n_train": learned["n_rows"], "n_val": 0, "epochs": 0, "steps_per_epoch": 0, "steps": 0, "best_epoch": "-",
            "best_val_loss": float("nan"), "seconds": 0.0, "input_dim": learned["n_features"], "warning": "",
            "whitening": "", "learned": learned, "learned_line": learned_line(learned),
        }
    if isinstance(detector, FusedDetector):
        members = {name: training_summary(det) for name, det in detector.detectors_.items()}
        nap_members = {name: m for name, m in members.items() if "learned" not in m}
        first = next(iter(nap_members.values()))
        return {
            "n_train": first["n_train"], "n_val": first["n_val"],
            "epochs": sum(m["epochs"] for m in nap_members.values()),
            "steps_per_epoch": max(m["steps_per_epoch"] for m in nap_members.values()),
            "steps": sum(m["steps"] for m in nap_members.values()),
            "best_epoch": ", ".join(f"{name} {m['best_epoch']}" for name, m in nap_members.items()),
            "best_val_loss": float("nan"),
            "seconds": sum(m["seconds"] for m in nap_members.values()),
            "input_dim": max(m["input_dim"] for m in members.values()),
            "warning": "; ".join(f"{name}: {m['warning']}" for name, m in members.items() if m["warning"]),
            "whitening": "; ".join(f"{name}: {m['whitening']}" for name, m in nap_members.items()),
            "rule": detector.rule_,
            **({"recalibration": recalibration_line(detector)} if detector.recalibrators_ else {}),
            "members": members,
            **({"learned": members["learned"]["learned"], "learned_line": members["learned"]["learned_line"]}
               if "learned" in members else {}),
        }
    ae = detector.detector_
    steps_per_epoch = math.ceil(ae.n_train_ / min(ae.batch_size, ae.n_train_)) if ae.n_train_ else 0
    summary = {
        "n_train": ae.n_train_,
        "n_val": ae.n_val_,
        "epochs": ae.n_epochs_,
        "steps_per_epoch": steps_per_epoch,
        "steps": steps_per_epoch * ae.n_epochs_,
        "best_epoch": ae.best_epoch_ + 1,  # counted from 1, as "N epoch(s)" and the progress bar count (0: the initial network)
        "best_val_loss": float(min(ae.val_loss_)) if ae.val_loss_ else float("nan"),
        "seconds": ae.training_seconds_,
        "input_dim": detector.n_features_in_,
        "warning": "",
        "nap_shrinkage": ae.nap_shrinkage_,
        "whitening": whitening_line(ae),
    }
    if ae.best_epoch_ < 0:
        summary["warning"] = ("the kept network is the initial, untrained one (no epoch lowered the validation loss): "
                              "try a smaller --lr or another --recipe")
    elif ae.best_epoch_ == 0:
        summary["warning"] = (f"the kept epoch is the first ({steps_per_epoch} gradient step(s) per epoch): the autoencoder "
                              "barely trained; a smaller --batch-size gives more steps")
    elif ae.best_epoch_ == ae.n_epochs_ - 1 and ae.n_epochs_ == ae.max_epochs:
        summary["warning"] = "the kept epoch is the last: validation loss was still falling; more epochs may help"
    return summary


def recalibration_line(detector: FusedDetector) -> str:
    """Which members out-of-fold tuning calibrated once more, and how far off their first calibration was."""
    return (f"recalibrated out of fold: {recalibration_names(detector.recalibrators_)}: on trials they never saw "
            "their normal surprises were that many times as wide-tailed as calibrated ones, so they no longer set "
            "the threshold of every channel")


def learned_line(summary: dict) -> str:
    """"learned from N labelled drops in K trials (sources)": what a model trained on labels learned from."""
    sources = summary.get("drop_sources") or {}
    said = ", ".join(f"{SOURCE_WORDS.get(k, k)} {v}" for k, v in sources.items())
    drifting = summary.get("drifting_features") or []
    named = ", ".join(drifting[:6]) + (f" and {len(drifting) - 6} more" if len(drifting) > 6 else "")
    return (f"learned from {summary['n_drops']} labelled drop(s) in {summary['n_trials']} training trial(s)"
            + (f" (drop times: {said})" if said else "")
            + (f"; left out {len(drifting)} window feature(s) whose level drifts between the training trials' "
               f"recording periods: {named}" if drifting else ""))


#: DROP_SOURCES in words: a drop time set by a detector (`label auto`, the reader) is no engineer's label
SOURCE_WORDS = {"manual": "set by hand", "authors_csv": "the authors' table", "gripper_command": "auto: gripper command",
                "hand_motor_joint": "auto: gripper joint", "ft_weight": "auto: F/T weight", "unknown": "unknown source"}


def whitening_line(ae) -> str:
    """The NAP whitening's shrinkage in words, with why "auto" chose it."""
    if ae.nap_shrinkage_ == 0 and ae.nap_held_out_ratio_ is None:
        return "NAP shrinkage 0 (the paper's)"
    text = f"NAP shrinkage {ae.nap_shrinkage_:g}" + (" (the paper's NAP)" if ae.nap_shrinkage_ == 0 else "")
    if ae.nap_held_out_ratio_ is not None:
        text += f", auto: held-out normal rows score {ae.nap_held_out_ratio_:.2f}x the training rows (median)"
    return text


def default_modalities(table: FeatureTable) -> tuple[str, ...]:
    """The paper's four sensors where the table has them, else everything it has."""
    paper = tuple(m for m in PAPER_MODALITIES if m in table.modalities)
    return paper or table.modalities


def longest_trial_s(table: FeatureTable, rows: np.ndarray) -> float:
    """The longest trial among `rows`, first tick to last plus one tick, in seconds (0 with no row)."""
    if not rows.any():
        return 0.0
    _, trial = np.unique(table.trial_id[rows], return_inverse=True)
    t = np.asarray(table.t_s[rows], np.float64)
    first, last = np.full(trial.max() + 1, np.inf), np.full(trial.max() + 1, -np.inf)
    np.minimum.at(first, trial, t)
    np.maximum.at(last, trial, t)
    return float((last - first).max() + TICK_S)


def fit_detector(
    table: FeatureTable,
    split: Split,
    config: TrainConfig,
    modalities: Sequence[str] | None = None,
    verbose=False,
    condition: str = "all",
) -> SlipDetector:
    """The detector of `config` fitted on the split's normal training rows (validation for early stopping).

    On one thread, as every task of the scale engine runs: a matrix product's rounding depends on how many
    threads share it, and training compounds it (on the synth-4 demo set the model scored test AUROC .723
    fitted on 2 threads, .706 on 1), so `train`, `ablate` and the demo fit the same model from the same data on any machine.
    """
    with one_thread():
        return _fit_detector(table, split, config, modalities, verbose, condition)


def check_context_sensors(config: TrainConfig, modalities: Sequence[str]) -> None:
    """A context lag needs F/T among the sensors: its member is F/T relative to its recent past."""
    if config.context_lag and "ft" not in modalities:
        raise ModelError(f"--context-lag {config.context_lag}: the context member is F/T relative to its recent past; "
                         f"the sensors {', '.join(modalities)} have no F/T (add ft to --modalities)")


def _fit_detector(table, split, config, modalities, verbose, condition):
    modalities = tuple(modalities or default_modalities(table))
    check_context_sensors(config, modalities)
    sub = table.with_modalities(modalities)
    if split.train.sum() < 2 or split.val.sum() < 1:
        raise DatasetError(
            f"too few rows to train (train {int(split.train.sum())}, validation {int(split.val.sum())}); "
            "add recordings or use fewer exclusions"
        )
    train = {m: v[split.train] for m, v in sub.features.items()}
    val = {m: v[split.val] for m, v in sub.features.items()}
    # what the split was, so `slipviz threshold` can rebuild it from the model file alone
    context = {"protocol": split.protocol, "seed": split.seed, "condition": condition,
               "trials": split.trials(table.trial_id),  # the viewer marks a trial the model was fitted on
               # how long the trials it was fitted and tuned on ran: its alarm policy knows no carrying longer
               # (`unseen.longer_than_trained` says so where the model meets longer trials)
               "longest_trial_s": longest_trial_s(table, split.train | split.val)}
    labelled_in = {}
    if config.detector != "paper":
        # every row of the training trials, normal and slip (never a validation or test row): what a detector
        # that learns from labels trains on (a copy the paper's detector does not need)
        labelled = np.isin(sub.trial_id, context["trials"]["train"]) & ~split.val & ~split.test
        labelled_in = {"features": {m: v[labelled] for m, v in sub.features.items()}, "label": sub.label[labelled],
                       "trial_id": sub.trial_id[labelled],
                       "periods": recording_periods(sub.trial_id[labelled], sub.stamp_ns[labelled])}
    if config.detector == "learned":
        from slipviz.model.learned import LearnedDetector

        detector = LearnedDetector(modalities, ft_mode=table.ft_mode, seed=config.seed, **config.learned,
                                   threshold_quantile=config.threshold_quantile)
        return detector.fit(labelled_in["features"], labelled_in["label"], trial_id=labelled_in["trial_id"],
                            val_features=val, val_trial_id=sub.trial_id[split.val], context=context,
                            drop_sources=sub.drop_sources, periods=labelled_in["periods"])
    if config.fusion == "late":
        from slipviz.evaluation.threshold import tuning_and_test_masks

        tuning, _ = tuning_and_test_masks(sub, split)  # the validation trials' rows, normal and slip; never a test row
        hybrid = {}
        if config.detector == "hybrid":
            hybrid = {"learned": dict(config.learned), "novelty_share": config.novelty_share}
        detector = FusedDetector(modalities, ft_mode=table.ft_mode, verbose=verbose, context_lag=config.context_lag,
                                 context_modality="ft" if config.context_lag else None, **hybrid,
                                 **config.detector_kwargs())
        return detector.fit(train, val, context=context, tune_features={m: v[tuning] for m, v in sub.features.items()},
                            tune_label=sub.label[tuning], trial_id=sub.trial_id[split.train],
                            val_trial_id=sub.trial_id[split.val], tune_trial_id=sub.trial_id[tuning],
                            **{f"labelled_{k}": v for k, v in labelled_in.items()}, drop_sources=sub.drop_sources)
    detector = SlipDetector(modalities=modalities, ft_mode=table.ft_mode, verbose=verbose, **config.detector_kwargs())
    detector.fit(train, val, context=context)
    return detector


def tune_policy(detector: SlipDetector, table: FeatureTable, split: Split, budget_per_min: float,
                estimate: str = "empirical", margin: float = 1.0, folds: int = 0, config: "TrainConfig | None" = None):
    """Tune the alarm policy on the validation trials (normal rows and their slip windows) and store it in the
    detector; ``estimate`` / ``margin``: how candidate policies' false alarms are counted (`policy.tune`).
    ``folds`` > 1 (with the ``config`` the detector was trained with): on `out_of_fold_scores` of every
    training and validation trial instead."""
    from slipviz.evaluation.policy import tune
    from slipviz.evaluation.threshold import tuning_and_test_masks

    sub = table.with_modalities(detector.modalities)
    hybrid = is_hybrid(detector)
    surprises = None  # a hybrid's member surprises on the tuning rows, for its NAP channel's account
    if folds and folds > 1:
        if config is None:
            raise ModelError("alarm policy: out-of-fold tuning refits the detector; give the config it was trained with")
        shares = config.novelty_shares() if hybrid else ()
        if len(shares) > 1:
            return _tune_hybrid_out_of_fold(detector, sub, split, budget_per_min, estimate, margin, folds, config, shares)
        rows, scores = out_of_fold_scores(sub, split, config, detector, folds, members=hybrid)
        where = f"out-of-fold scores of {len(np.unique(sub.trial_id[rows]))} training and validation trials ({folds} folds)"
        if hybrid:  # each fold model fuses by this rule and share: the same scores as its own fuse
            surprises, recalibrated = recalibrate_out_of_fold(detector, scores, sub, rows, split)
            scores = apply_rule(detector.rule_, surprises, detector.novelty_share)
            where += recalibrated
    else:
        rows, _ = tuning_and_test_masks(sub, split)
        tuning = {m: v[rows] for m, v in sub.features.items()}
        with one_thread():  # the same scores as `slipviz score` (its tasks run on one thread)
            if hybrid:
                surprises = detector.member_surprises(tuning, sub.trial_id[rows])
                scores = detector.fuse(surprises)
            else:
                scores = detector.score_samples(tuning, trial_id=sub.trial_id[rows])
        where = "validation trials"
    retune = partial(tune, trial_id=sub.trial_id[rows], t_drop_s=sub.t_drop_s[rows], budget_per_min=budget_per_min,
                     estimate=estimate, margin=margin)
    tuned = retune(scores)
    if surprises is not None:
        tuned = replace(tuned, nap_channel=nap_account(detector.rule_, detector.novelty_share, surprises,
                                                       sub.trial_id[rows], sub.t_drop_s[rows], tuned, retune, where))
    how = "" if estimate == "empirical" else f", {margin:g} x the budget by the tail estimate of the normal scores"
    detector.set_alarm_policy(tuned.policy, f"tuned on {where} for <= {budget_per_min:g} false alarms/min{how}")
    return tuned


def is_hybrid(detector) -> bool:
    """A fused model with a learned member fused by a novelty rule (its NAP channel has a share)."""
    return detector.has_members and detector.rule_.startswith("novelty:")


def _tune_hybrid_out_of_fold(detector, sub, split, budget_per_min, estimate, margin, folds, config, shares):
    """A hybrid's policy on out-of-fold scores, its NAP channel's share chosen there too: for each share the fold
    models' member surprises are fused by ``detector``'s rule and a policy tuned; the share whose policy detects
    the most out-of-fold drops is kept (ties: the larger share, the stronger NAP channel), set in ``detector``
    (its validation scores and quantile threshold refreshed) with that policy. The rule is still the one the
    validation trials chose; only the split of the false-alarm budget between the channels moves."""
    from slipviz.evaluation.policy import tune

    rows, surprises = out_of_fold_scores(sub, split, config, detector, folds, members=True)
    surprises, recalibrated = recalibrate_out_of_fold(detector, surprises, sub, rows, split)
    tid, tdrop = sub.trial_id[rows], sub.t_drop_s[rows]
    retune = partial(tune, trial_id=tid, t_drop_s=tdrop, budget_per_min=budget_per_min, estimate=estimate, margin=margin)
    tried = []
    for share in shares:
        tuned = retune(apply_rule(detector.rule_, surprises, share))
        tried.append((tuned.counts.detection_rate, share, tuned))
    _, share, tuned = max(tried, key=lambda r: (r[0], r[1]))  # first of the best: the larger share
    val = {m: v[split.val] for m, v in sub.features.items()}
    with one_thread():
        detector.set_novelty_share(share, val, sub.trial_id[split.val])
    scored = f"out-of-fold scores of {len(np.unique(tid))} training and validation trials ({folds} folds){recalibrated}"
    tuned = replace(tuned, nap_channel=nap_account(detector.rule_, share, surprises, tid, tdrop, tuned, retune, scored))
    where = f"{scored}, NAP share {share:g} of " + "/".join(f"{s:g}: {d:.1%}" for d, s, _ in tried) + " drops"
    how = "" if estimate == "empirical" else f", {margin:g} x the budget by the tail estimate of the normal scores"
    detector.set_alarm_policy(tuned.policy, f"tuned on {where} for <= {budget_per_min:g} false alarms/min{how}")
    return tuned


def recalibrate_out_of_fold(detector: FusedDetector, surprises: dict[str, np.ndarray], sub: FeatureTable,
                            rows: np.ndarray, split: Split) -> tuple[dict[str, np.ndarray], str]:
    """A hybrid's members whose out-of-fold normal surprises are far wider-tailed than calibrated ones
    (`out_of_fold_recalibrators`) calibrated once more on them, in ``detector`` (its validation scores
    refreshed): (the out-of-fold surprises so recalibrated, a note for the policy's record, "" when none)."""
    from slipviz.evaluation.policy import Episodes

    again = out_of_fold_recalibrators(surprises, Episodes(sub.trial_id[rows], sub.t_drop_s[rows]).normal)
    if not again and not detector.recalibrators_:
        return surprises, ""
    with one_thread():
        detector.set_recalibration(again, {m: v[split.val] for m, v in sub.features.items()}, sub.trial_id[split.val])
    if not again:
        return surprises, ""
    return recalibrated(surprises, again), f", {recalibration_names(again)} recalibrated on them"


def tune_policy_for(detector: SlipDetector, table: FeatureTable, split: Split, config: "TrainConfig"):
    """`tune_policy` as `train` tunes it: the config's budget, estimate, margin and (auto) folds."""
    parts = split.trials(table.trial_id)
    return tune_policy(detector, table, split, config.max_false_alarms_per_min, *config.policy_tuning(),
                       folds=config.policy_folds_for(len(parts["train"]), len(parts["validation"])), config=config)


def seen_trials(split: Split, table: FeatureTable) -> list[str]:
    """The trials a split trains or validates on (those out-of-fold tuning deals into folds)."""
    parts = split.trials(table.trial_id)
    return sorted(set(parts["train"]) | set(parts["validation"]))


def out_of_fold_scores(table: FeatureTable, split: Split, config: "TrainConfig", detector, folds: int,
                       members: bool = False) -> tuple[np.ndarray, np.ndarray | dict[str, np.ndarray]]:
    """(rows, scores): every row (normal and slip window) of the split's training and validation trials, each
    trial scored by a model of ``config`` fitted without it, in table order. Never a test row.

    The trials are dealt into ``folds`` folds along the split's strata (condition first). For each fold, the
    other trials are split 75 / 25 into training and validation by trial and a detector is fitted on them as
    `fit_detector` fits one (a hybrid keeps ``detector``'s rule), then scores the fold's trials. Scores of
    different fold models are comparable because a NAP member's is calibrated on its own model's validation rows
    and a learned member's log-odds by ``detector``'s calibrator (`fold_surprises`), and the learned detector's
    are the same kind of log-odds; the policy tuned on
    them is applied to ``detector``'s scores. ``members`` (a fused model): each member's calibrated surprise
    instead of the fused score, {member: scores}.
    """
    from slipviz.evaluation.split import by_trial, trial_strata

    seen = np.isin(table.trial_id, seen_trials(split, table)) & ~split.test
    rows = seen & ((table.label == 0) | (table.label == 1))
    strata = trial_strata(table)
    # fold of each trial: dealt round-robin along a seeded order within the strata, so each fold sees every condition
    rng = np.random.default_rng(config.seed + 7919)
    trials, first = np.unique(table.trial_id[seen], return_index=True)
    keys = strata[seen][first]
    order = [t for key in sorted(set(keys.tolist())) for t in rng.permutation(trials[keys == key]).tolist()]
    fold_of = {t: i % folds for i, t in enumerate(order)}
    fold = np.array([fold_of.get(t, -1) for t in table.trial_id])
    fixed = dict(config.extra)
    if detector.has_members:  # a fused model: its folds keep the rule the validation trials chose
        fixed["rule"] = detector.rule_
    fold_config = TrainConfig(**{**config.__dict__, "extra": fixed, "policy_folds": 0})
    scores = np.full(len(table), np.nan)
    parts: dict[str, np.ndarray] = {}
    for f in range(folds):
        held = rows & (fold == f)
        if not held.any():
            continue
        rest = seen & (fold != f) & (fold >= 0)
        inner = by_trial(table.trial_id[rest], strata[rest], table.label[rest], fractions=(0.75, 0.25, 0.0),
                         seed=config.seed + f)
        train, val = np.zeros(len(table), bool), np.zeros(len(table), bool)
        train[rest], val[rest] = inner.train, inner.val
        fold_split = Split(train=train, val=val, test=np.zeros(len(table), bool), protocol="trial", seed=config.seed)
        model = fit_detector(table, fold_split, fold_config, detector.modalities)
        held_rows = {m: v[held] for m, v in table.features.items()}
        with one_thread():
            if not detector.has_members:
                scores[held] = model.score_samples(held_rows, trial_id=table.trial_id[held])
                continue
            surprises = fold_surprises(model, detector, held_rows, table.trial_id[held])
            if members:
                for name, v in surprises.items():
                    parts.setdefault(name, np.full(len(table), np.nan))[held] = v
            else:
                scores[held] = model.fuse(surprises)
    if members:
        return rows, {name: v[rows] for name, v in parts.items()}
    return rows, scores[rows]


def fold_surprises(model: FusedDetector, detector: FusedDetector, features, trial_id) -> dict[str, np.ndarray]:
    """A fold model's member surprises for out-of-fold tuning: each NAP member's by the fold model's own calibrator
    (NAP scores of different networks are not comparable), the learned member's log-odds by ``detector``'s (trees
    fitted on the same kind of rows give comparable log-odds; a fold's calibrator, fitted on the ~15 % of trials
    it holds for validation, moves them by its own noise: measured on the real tables, docs/learning-from-labels.md)."""
    final = {name: c for name, c in detector.calibrators_.items() if name == LEARNED}
    return model.member_surprises(features, trial_id, calibrators=final)


def score_rows(detector: SlipDetector, table: FeatureTable, mask: np.ndarray, condition: str, protocol: str,
               extra_scores: bool = True) -> Result:
    sub = table.with_modalities(detector.modalities).select(mask)
    extra = {}
    with one_thread():  # the same scores as `slipviz score` (its tasks run on one thread)
        score = detector.score_samples(sub.features, trial_id=sub.trial_id)
        if extra_scores:
            extra["scores"] = side_scores(detector, sub.features, sub.trial_id)
    history = detector.threshold_history_
    extra["threshold_source"] = history[-1]["source"] if history else "unknown"
    if detector.alarm_policy_ is not None:
        extra["policy"] = {"rule": detector.alarm_policy_.to_dict(), "describe": detector.alarm_policy_.describe(),
                           "source": detector.alarm_policy_source_}
        if detector.has_members and extra_scores and protocol == "trial":
            from slipviz.evaluation.policy import Episodes

            surprises = {k.removeprefix("surprise_"): v for k, v in extra["scores"].items() if k.startswith("surprise_")}
            extra["policy"]["false_alarms_by"] = false_alarms_by_member(
                detector.rule_, detector.novelty_share, surprises, detector.alarm_policy_.alarms(score, sub.trial_id),
                Episodes(sub.trial_id, sub.t_drop_s))
    return Result(
        modalities=tuple(detector.modalities),
        condition=condition,
        protocol=protocol,
        threshold=float(detector.threshold_),
        score=score,
        label=sub.label,
        trial_id=sub.trial_id,
        object=sub.object,
        pattern=sub.pattern,
        row_condition=sub.condition,
        t_drop_s=sub.t_drop_s,
        extra=extra,
    )


def run(
    table: FeatureTable,
    config: TrainConfig,
    modalities: Sequence[str] | None = None,
    condition: str = "all",
    verbose: bool = False,
) -> tuple[SlipDetector, Result, Split]:
    """Split, fit, score the test rows: one model."""
    if condition != "all":
        table = table.select(table.condition == condition)
        if len(table) == 0:
            raise DatasetError(f"no rows of condition {condition!r} in this dataset")
    if modalities:
        table.with_modalities(modalities)  # a modality the dataset lacks: said before the split warns of anything
    check_context_sensors(config, tuple(modalities or default_modalities(table)))  # so is a context lag without F/T
    split = make_split(table, config.protocol, config.seed)
    empty = [name for name, mask in (("training", split.train), ("validation", split.val), ("test", split.test))
             if not mask.any()]
    if empty:
        where = f"condition {condition!r}" if condition != "all" else "this dataset"
        raise DatasetError(f"{where} has {len(table.trials())} trial(s): too few for a {', '.join(empty)} set; "
                           "a model needs trials for training, validation and test (add recordings)")
    test_trials = len(set(table.trial_id[split.test].tolist()))
    if test_trials < MIN_TEST_TRIALS:
        warn("split", f"the test set holds {test_trials} trial(s) ({int(split.test.sum())} rows): its metrics are not reliable",
             f"use at least {MIN_TEST_TRIALS * 5} recordings for figures you report")
    detector = fit_detector(table, split, config, modalities, verbose=verbose, condition=condition)
    tuned = None
    if config.max_false_alarms_per_min is not None and split.protocol == "trial":
        tuned = tune_policy_for(detector, table, split, config)
    result = score_rows(detector, table, split.test, condition, config.protocol)
    if tuned is not None:
        result.extra["policy_tuning"] = {"validation": tuned.counts.as_dict(), "tradeoff": tuned.table}
        if tuned.nap_channel is not None:
            result.extra["nap_channel"] = tuned.nap_channel.as_dict() | {"line": tuned.nap_channel.line()}
    result.extra["split"] = split.describe(table.label)
    result.extra["training"] = training_summary(detector)
    result.extra["fusion"] = config.fusion
    return detector, result, split


#: trials a split by trial needs: one each for training, validation and test
MIN_SPLIT_TRIALS = 3


def ablation_plan(
    table: FeatureTable,
    sensor_sets: Sequence[str] | None = None,
    conditions: Sequence[str] | None = None,
    protocols: Sequence[str] = ("trial", "paper"),
) -> tuple[list[str], list[str], list[str]]:
    """(sensor sets, conditions, protocols) an ablation of `table` runs; one-line errors before any training.

    Default sensor sets: every set of the modality table the dataset's modalities allow.
    """
    bad = [p for p in protocols if p not in PROTOCOLS]
    if bad or not protocols:
        raise DatasetError(f"unknown split protocol {(bad or [''])[0]!r}; use one of {', '.join(PROTOCOLS)}")
    known = sorted(set(table.condition.tolist()))
    conds = list(conditions or known)
    unknown = [c for c in conds if c != "all" and c not in known]
    if unknown:
        raise DatasetError(f"no rows of condition {unknown[0]!r} in this dataset; it has {', '.join(known)} (or 'all')")
    if "trial" in protocols:  # a split by trial needs a trial each for training, validation and test
        trials = {c: len(set(table.trial_id.tolist() if c == "all" else table.trial_id[table.condition == c].tolist()))
                  for c in conds}
        few = [c for c in conds if trials[c] < MIN_SPLIT_TRIALS]
        if few and len(few) == len(conds):
            raise DatasetError(f"condition {few[0]!r} has {trials[few[0]]} trial(s): too few to split by trial "
                               f"(at least {MIN_SPLIT_TRIALS}); add recordings, or --protocols paper")
        for c in few:
            warn("ablation", f"condition {c!r} has {trials[c]} trial(s), too few to split by trial: its models are skipped",
                 "the other conditions go on")
        conds = [c for c in conds if c not in few]
    allowed = {name: mods for name, mods in SENSOR_SETS.items() if set(mods) <= set(table.modalities)}
    if sensor_sets is None:
        # F/T+mic is the fusion of datasets without cameras (the authors' tables); beside "multimodal" only on request
        sets = [name for name in allowed if not (name == TABLE_FUSION and "multimodal" in allowed)]
        if not sets:
            raise DatasetError(
                f"the dataset's modalities ({', '.join(table.modalities)}) make none of the sensor sets "
                f"{', '.join(SENSOR_SETS)}; build it with those sensors"
            )
    else:
        sets = list(sensor_sets)
        lacking = [name for name in sets if name not in allowed]
        if lacking:
            raise DatasetError(f"the dataset lacks the modalities of {', '.join(lacking)} (it has {', '.join(table.modalities)})")
    return sets, conds, list(protocols)


#: what `ablate(fusions=...)` accepts: each fusion trains its own row; "late" applies to sets of several sensors
ABLATION_FUSIONS = {"early": ("early",), "late": ("late",), "both": ("early", "late")}


def ablation_jobs(config: TrainConfig, sets: Sequence[str], conds: Sequence[str], protos: Sequence[str],
                  fusions: str = "early") -> list[tuple[TrainConfig, str, str]]:
    """(config, sensor set, condition) of every model: protocol x condition x set x fusion.

    A single sensor has nothing to fuse: under "late" its detector is the early one (trained once, under
    "both" too), so the late rows are the sets of several sensors (multimodal, ft+mic).
    """
    if fusions not in ABLATION_FUSIONS:
        raise ModelError(f"ablation: fusion {fusions!r} is not one of {', '.join(ABLATION_FUSIONS)}")
    jobs = []
    for protocol in protos:
        for condition in conds:
            for name in sets:
                wanted = ABLATION_FUSIONS[fusions] if len(SENSOR_SETS[name]) > 1 else ("early",)
                jobs += [(TrainConfig(**{**config.__dict__, "protocol": protocol, "fusion": f}), name, condition)
                         for f in wanted]
    return jobs


def _ablation_model(table: FeatureTable, job: tuple) -> Result | str:
    """One model of the ablation (a worker's task): its Result, or why it was skipped."""
    config, name, condition = job
    try:
        _, result, _ = run(table, config, SENSOR_SETS[name], condition)
    except DatasetError as exc:
        return str(exc)
    return result


def ablate(
    table: FeatureTable,
    config: TrainConfig,
    sensor_sets: Sequence[str] | None = None,
    conditions: Sequence[str] | None = None,
    protocols: Sequence[str] = ("trial", "paper"),
    on_progress: Callable[[str, int], None] | None = None,
    on_result: Callable[[Result], None] | None = None,
    engine=None,
    fusions: str = "early",
) -> list[Result]:
    """One model per sensor set x condition x protocol (the paper's Table II grid); on_result gets each as it is done.

    ``fusions``: "early" (the paper's one detector per set), "late" (model/fusion.py's FusedDetector for the
    sets of several sensors) or "both", side by side in the report (`ablation_jobs`).

    The models train as parallel tasks of `engine` (default: one after the
    other, here), each seeded as it would be alone and on one torch thread, so
    the results equal a serial run's, in the same order. A model that cannot be
    trained (too few rows of its condition) is skipped with a warning naming it;
    the others go on. `on_progress(name, total)` after each.
    """
    from slipviz.engine import SERIAL, run_tasks, shared

    sets, conds, protos = ablation_plan(table, sensor_sets, conditions, protocols)
    jobs = ablation_jobs(config, sets, conds, protos, fusions)
    label = lambda job: f"{job[0].protocol}/{job[2]}/{job[1]}" + ("/late" if job[0].fusion == "late" else "")  # noqa: E731

    def arrive(i: int, outcome: Result | str) -> None:
        if isinstance(outcome, str):
            warn("ablation", f"model {label(jobs[i])} skipped: {outcome}", "the other models go on")
        elif on_result:
            on_result(outcome)
        if on_progress:
            on_progress(label(jobs[i]), len(jobs))

    outcomes = run_tasks(_ablation_model, jobs, engine or SERIAL, setup=shared(table), on_result=arrive)
    results = [r for r in outcomes if not isinstance(r, str)]
    if not results:
        raise DatasetError("no model of the ablation could be trained; see the warnings above")
    return results


def ablate_to(out_dir: Path | str, table: FeatureTable, config: TrainConfig, **options) -> list[Result]:
    """`ablate`, each result saved under out_dir as soon as it exists (a later failure loses nothing finished)."""
    from slipviz.atomic import check_output_folder

    out_dir = check_output_folder(out_dir, "results")
    ablation_plan(table, options.get("sensor_sets"), options.get("conditions"), options.get("protocols", ("trial", "paper")))
    out_dir.mkdir(parents=True, exist_ok=True)
    return ablate(table, config, on_result=lambda r: save_result(r, out_dir / result_filename(r)), **options)
