"""Threshold analysis: what a detector's alarm threshold costs and buys, and choosing a new one.

Rows (explicit, because the answer depends on them):

- the split is the training split again: `make_split(table, protocol, seed)`
  with the model's seed (stored in its parameters) and the protocol given,
  default "trial" (the model file does not record it);
- **tuning rows** = the validation split: its normal rows, plus, with the
  trial split, the labelled slip rows of the validation trials (the trial
  split keeps slip rows out of every mask, so they belong to no fit). The
  paper's per-sample split puts every slip row in test, so there validation
  has normal rows only: quantile and false-positive-rate choices still work,
  precision / recall / F1 / delay of the candidates cannot be known, and
  best-F1 tuning is refused;
- **test rows** = the test split, used only to report the chosen threshold,
  never to choose it.

Candidates: quantiles 0.5 .. 0.999 of the validation normal scores, the
model's current threshold and the chosen one, each with frame precision,
recall and F1, false alarms per minute of normal operation and the median
detection delay (slipviz.evaluation.metrics: event level per trial).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from slipviz.evaluation.metrics import event_summary, trial_events
from slipviz.evaluation.split import PROTOCOLS, Split, from_trials, make_split
from slipviz.features.dataset import FeatureTable, atomic_write_bytes
from slipviz.engine import one_thread
from slipviz.errors import SlipvizError

QUANTILES: tuple[float, ...] = (0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.975, 0.99, 0.995, 0.999)
METHODS = ("quantile", "fpr", "best_f1")
CURVE_POINTS = 80


class ThresholdError(SlipvizError):
    """A threshold request that cannot be answered (bad quantile, no slip rows, no threshold)."""


@dataclass(frozen=True)
class Candidate:
    """One threshold and what it gives on one set of rows."""

    threshold: float
    quantile: float  # fraction of the validation normal scores at or below it
    name: str  # "q0.9", "current", "chosen", "test"
    precision: float
    recall: float
    f1: float
    frame_fpr: float  # normal rows over the threshold
    false_alarms_per_min: float
    delay_median_s: float
    detected: int
    trials: int  # trials with slip rows


@dataclass(frozen=True)
class Rows:
    """Which rows a set of numbers came from."""

    name: str
    normal: int
    slip: int
    trials: int
    description: str


@dataclass
class ThresholdAnalysis:
    method: str  # how the chosen threshold was picked, in words
    split: str  # e.g. "trial split, seed 0"
    current: Candidate
    chosen: Candidate
    candidates: list[Candidate]  # sorted by threshold
    curve: list[Candidate]  # a dense sweep, for the plot
    tuning: Rows
    test: Candidate | None = None  # the chosen threshold on the test rows
    test_current: Candidate | None = None
    test_rows: Rows | None = None
    warnings: list[str] = field(default_factory=list)
    split_matches: bool = True  # the rebuilt split has as many validation rows as the model was validated on
    policy: object | None = None  # evaluation.policy.Tuned: the alarm policy tuned for a false-alarm budget
    policy_test: object | None = None  # its EventCounts on the test trials (reported only)

    @property
    def source(self) -> str:
        """What `SlipDetector.set_threshold` records as the new threshold's origin."""
        return f"slipviz threshold: {self.method} ({self.split})"


# ---------------------------------------------------------------- rows


@dataclass(frozen=True)
class _Scored:
    score: np.ndarray
    label: np.ndarray
    trial_id: np.ndarray
    t_drop_s: np.ndarray

    def select(self, mask: np.ndarray) -> "_Scored":
        return _Scored(self.score[mask], self.label[mask], self.trial_id[mask], self.t_drop_s[mask])


def tuning_and_test_masks(table: FeatureTable, split: Split) -> tuple[np.ndarray, np.ndarray]:
    """(tuning, test) row masks; see the module doc. Rows stay in table order (time order per trial)."""
    val_trials = np.unique(table.trial_id[split.val])
    slip_of_val_trials = (table.label == 1) & np.isin(table.trial_id, val_trials) & ~split.test & ~split.train
    return split.val | slip_of_val_trials, split.test.copy()


def _rows(name: str, scored: _Scored, description: str) -> Rows:
    return Rows(name, int((scored.label == 0).sum()), int((scored.label == 1).sum()),
                len(np.unique(scored.trial_id)), description)


# ---------------------------------------------------------------- metrics


def evaluate(scored: _Scored, threshold: float, normal_scores: np.ndarray, name: str, events: bool = True) -> Candidate:
    """Frame and event metrics of one threshold on some rows (alarm = score > threshold)."""
    alarm = scored.score > threshold
    slip = scored.label == 1
    tp = int((alarm & slip).sum())
    fp = int((alarm & ~slip).sum())
    fn = int((~alarm & slip).sum())
    nan = float("nan")
    precision = tp / (tp + fp) if tp + fp else 0.0
    recall = tp / (tp + fn) if tp + fn else nan
    f1 = 2 * tp / (2 * tp + fp + fn) if slip.any() else nan
    n_normal = int((~slip).sum())
    fa_min = delay = nan
    detected = trials = 0
    if events:
        summary = event_summary(trial_events(scored.trial_id, scored.t_drop_s, scored.label, alarm))
        fa_min, delay = summary["false_alarms_per_min"], summary["delay_median_s"]
        detected, trials = summary["detected"], summary["trials"]
    quantile = float(np.mean(normal_scores <= threshold)) if len(normal_scores) else nan
    return Candidate(
        threshold=float(threshold), quantile=quantile, name=name,
        precision=float(precision) if slip.any() else nan, recall=float(recall), f1=float(f1),
        frame_fpr=fp / n_normal if n_normal else nan,
        false_alarms_per_min=float(fa_min), delay_median_s=float(delay), detected=int(detected), trials=int(trials),
    )


def best_f1_threshold(score: np.ndarray, label: np.ndarray) -> float:
    """The threshold with the highest frame F1 (alarm = score > threshold); ties go to the higher one."""
    slip = np.sort(score[label == 1])
    normal = np.sort(score[label == 0])
    values = np.unique(score)
    # every distinct score, and just below the lowest (everything alarms)
    thresholds = np.concatenate([[np.nextafter(values[0], -np.inf)], values])
    tp = len(slip) - np.searchsorted(slip, thresholds, side="right")
    fp = len(normal) - np.searchsorted(normal, thresholds, side="right")
    fn = len(slip) - tp
    f1 = 2 * tp / np.maximum(2 * tp + fp + fn, 1)
    best = np.flatnonzero(f1 == f1.max())[-1]
    return float(thresholds[best])


def fpr_threshold(normal_scores: np.ndarray, fpr: float) -> float:
    """The lowest threshold with at most `fpr` of the normal scores above it (an interpolated quantile can exceed it)."""
    ordered = np.sort(normal_scores)
    allowed = int(math.floor(fpr * len(ordered) + 1e-9))
    return float(ordered[len(ordered) - allowed - 1])


# ---------------------------------------------------------------- the analysis


def model_split(table: FeatureTable, detector, protocol: str | None = None, seed: int | None = None) -> tuple[Split, list[str]]:
    """The training split again: the given protocol and seed, else those stored in the model (default trial, 0).

    A whole-trial split of a model that stored its trials (since slipviz stores them) is those trials exactly;
    otherwise the split is rebuilt from protocol and seed, which matches only on the dataset it was trained on."""
    notes = []
    context = detector.training_context_ or {}
    protocol = protocol or context.get("protocol") or "trial"
    if seed is None and "seed" in context:
        seed = context["seed"]
    if protocol not in PROTOCOLS:
        raise ThresholdError(f"unknown split protocol {protocol!r}; use one of {', '.join(PROTOCOLS)}")
    seed = int(detector.seed if seed is None else seed)
    stored = context.get("trials")
    own = bool(stored) and protocol == context.get("protocol") and seed == context.get("seed")
    absent = _absent_validation_trials(table, stored) if own else []
    if absent:
        # by id, not by count: another dataset's validation rows can count the same by chance
        notes.append(_absent_note(absent, len(stored.get("validation", ()))))
    if protocol == "trial" and own and not absent:
        # the model's own trials, not a split rebuilt from the seed: exact on a dataset that gained or lost trials
        # since (a rebuilt split deals every trial out again); a trial it never saw is a test trial. Without all
        # of its validation trials the dataset is another one: rebuilt below, and the check there says so
        split = from_trials(table, stored, seed)
    else:
        split = make_split(table, protocol, seed)
    n_val = getattr(getattr(detector, "detector_", None), "n_val_", None)
    if n_val is not None and int(split.val.sum()) != int(n_val):
        notes.append(
            f"the {protocol} split with seed {seed} has {int(split.val.sum())} validation rows but the model was "
            f"validated on {n_val}: it was trained on another dataset, split or condition (pass --protocol, --seed, --condition)"
        )
    return split, notes


def _absent_validation_trials(table: FeatureTable, stored: Mapping) -> list[str]:
    """The trials a model was validated on (its stored split) that `table` lacks."""
    present = set(map(str, table.trial_id))
    return [str(t) for t in stored.get("validation", ()) if str(t) not in present]


def _absent_note(absent: Sequence[str], total: int) -> str:
    shown = ", ".join(absent[:3]) + (", ..." if len(absent) > 3 else "")
    how_many = "none" if len(absent) == total else f"{total - len(absent)}"
    return (f"{how_many} of the {total} trials the model was validated on are in this dataset ({shown} missing): "
            "it was trained on another dataset")


def analyse(
    detector,
    table: FeatureTable,
    *,
    quantile: float | None = None,
    fpr: float | None = None,
    best_f1_on: str | None = None,
    protocol: str | None = None,
    seed: int | None = None,
    condition: str | None = None,
    quantiles: Sequence[float] = QUANTILES,
    max_false_alarms_per_min: float | None = None,
    source: str = "dataset",
) -> ThresholdAnalysis:
    """Candidates and one chosen threshold; exactly one of quantile / fpr / best_f1_on picks it. `source` names the
    dataset in the one line a table the model cannot read gives."""
    if max_false_alarms_per_min is not None:
        if not (max_false_alarms_per_min >= 0 and math.isfinite(max_false_alarms_per_min)):
            raise ThresholdError(f"--max-false-alarms-per-min {max_false_alarms_per_min} must be a number >= 0 (e.g. 1)")
        if quantile is None and fpr is None and best_f1_on is None:
            quantile = float(getattr(detector, "threshold_quantile", None) or 0.9)  # the plain threshold's table stays the paper's
    chosen_by = [name for name, value in (("--quantile", quantile), ("--fpr", fpr), ("--best-f1-on", best_f1_on)) if value is not None]
    if len(chosen_by) != 1:
        raise ThresholdError("choose the threshold one way: --quantile Q, --fpr F or --best-f1-on validation "
                             "(or tune an alarm policy: --max-false-alarms-per-min F)")
    if quantile is not None and not (0.0 < quantile < 1.0):
        raise ThresholdError(f"quantile {quantile} must lie strictly between 0 and 1 (0.9 is the paper's)")
    if fpr is not None and not (0.0 < fpr < 1.0):
        raise ThresholdError(f"false-positive rate {fpr} must lie strictly between 0 and 1 (e.g. 0.05)")
    if best_f1_on is not None and best_f1_on != "validation":
        raise ThresholdError(f"--best-f1-on {best_f1_on!r}: only 'validation' is allowed (tuning on test rows would "
                             "make the reported test metrics optimistic)")
    current = float(detector.threshold_)
    if not math.isfinite(current):
        raise ThresholdError("the model has no threshold; train it with `slipviz train` (it sets one) first")
    if condition is None:
        condition = (detector.training_context_ or {}).get("condition")
    if condition not in (None, "all"):
        table = table.select(table.condition == condition)
        if len(table) == 0:
            raise ThresholdError(f"no rows of condition {condition!r} in this dataset")
    split, warnings = model_split(table, detector, protocol, seed)
    split_matches = not warnings
    sub = table.for_model(detector, source)
    tuning_mask, test_mask = tuning_and_test_masks(sub, split)
    if not tuning_mask.any() or not split.val.any():
        raise ThresholdError("the split leaves no validation rows in this dataset; add trials or check --protocol")
    rows = tuning_mask | test_mask
    scores = np.full(len(sub), np.nan)
    with one_thread():  # the scores training tuned the policy on (experiment.tune_policy)
        scores[rows] = detector.score_samples({m: v[rows] for m, v in sub.features.items()}, trial_id=sub.trial_id[rows])
    scored = _Scored(scores, sub.label, sub.trial_id, sub.t_drop_s)
    tuning = scored.select(tuning_mask)
    normal = np.sort(tuning.score[tuning.label == 0])
    whole_trials = split.protocol == "trial"
    if not whole_trials:
        warnings.append("the paper split scatters each trial's rows over train, validation and test: "
                        "event metrics (false alarms per minute, delay) are left out")

    if quantile is not None:
        value, method = float(np.quantile(normal, quantile)), f"quantile {quantile:g} of the validation normal scores"
    elif fpr is not None:
        value, method = fpr_threshold(normal, fpr), f"frame false-positive rate <= {fpr:g} on validation normal rows"
    else:
        if not (tuning.label == 1).any():
            raise ThresholdError(f"the {split.protocol} split has no slip rows in validation (the paper split puts them all "
                                 "in test); use --quantile or --fpr, or the trial split")
        value, method = best_f1_threshold(tuning.score, tuning.label), "best frame F1 on the validation rows"

    def at(threshold: float, name: str, on: _Scored = tuning) -> Candidate:
        return evaluate(on, threshold, normal, name, events=whole_trials)

    candidates = [at(float(np.quantile(normal, q)), f"q{q:g}") for q in quantiles]
    candidates += [at(current, "current"), at(value, "chosen")]
    candidates.sort(key=lambda c: (c.threshold, c.name))
    sweep = np.unique(np.quantile(normal, np.linspace(min(quantiles), max(quantiles), CURVE_POINTS)))
    curve = [at(float(t), "curve") for t in np.union1d(sweep, [value, current])]
    description = "validation normal rows" + (" + the slip rows of the validation trials" if (tuning.label == 1).any() else
                                              " only (no slip rows: precision, recall and F1 unknown)")
    analysis = ThresholdAnalysis(
        method=method, split=f"{split.protocol} split, seed {split.seed}",
        current=at(current, "current"), chosen=at(value, "chosen"),
        candidates=candidates, curve=curve, tuning=_rows("validation", tuning, description), warnings=warnings,
        split_matches=split_matches,
    )
    if max_false_alarms_per_min is not None:
        if not whole_trials:
            raise ThresholdError("an alarm policy needs whole trials: tune it on a model trained with the trial split")
        from slipviz.evaluation.policy import evaluate as policy_events, tune

        analysis.policy = tune(tuning.score, tuning.trial_id, tuning.t_drop_s, budget_per_min=max_false_alarms_per_min)
        if test_mask.any():
            test = scored.select(test_mask)
            analysis.policy_test = policy_events(analysis.policy.policy, test.score, test.trial_id, test.t_drop_s)
    if test_mask.any():
        test = scored.select(test_mask)
        analysis.test = evaluate(test, value, normal, "test", events=whole_trials)
        analysis.test_current = evaluate(test, current, normal, "test", events=whole_trials)
        analysis.test_rows = _rows("test", test, "the test split (reported only, never used to choose)")
    return analysis


def check_apply(analysis: ThresholdAnalysis, model_path: Path | str, force: bool = False) -> None:
    """ThresholdError (one line, with the reason) when the analysis may not be applied to the model; call it
    before printing the analysis, so a refused --apply is the only thing said."""
    if not analysis.split_matches and not force:
        reason = analysis.warnings[0] if analysis.warnings else "this dataset's split is not the model's"
        raise ThresholdError(
            f"{model_path}: not applied: {reason.rstrip('.')}; pass the model's own dataset, "
            "--protocol / --seed / --condition, or --force"
        )


def apply(detector, analysis: ThresholdAnalysis, model_path: Path | str, force: bool = False) -> None:
    """Set the chosen threshold (the previous one stays in threshold_history_) and save the model atomically.

    Refused (ThresholdError, nothing written) when the dataset's split is not
    the model's: a threshold tuned on other rows would be off by orders of
    magnitude. `force` applies it anyway.
    """
    check_apply(analysis, model_path, force)
    if analysis.policy is not None:
        detector.set_alarm_policy(analysis.policy.policy, f"slipviz threshold: tuned for <= "
                                  f"{analysis.policy.budget_per_min:g} false alarms/min on validation ({analysis.split})")
    else:
        detector.set_threshold(analysis.chosen.threshold, source=analysis.source)
    detector.save(model_path)


# ---------------------------------------------------------------- the plot


def plot(analysis: ThresholdAnalysis, path: Path | str) -> Path:
    """PNG: precision / recall / F1 and false alarms per minute against the threshold (atomic write)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    curve = analysis.curve
    x = np.array([c.threshold for c in curve])
    fig, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(7, 5.5), constrained_layout=True)
    for attr, colour in (("precision", "#1E88E5"), ("recall", "#43A047"), ("f1", "#8E24AA")):
        top.plot(x, [getattr(c, attr) for c in curve], label=attr if attr != "f1" else "F1", color=colour)
    top.set_ylim(-0.02, 1.02)
    top.set_ylabel("frame metric")
    top.set_title(f"threshold vs metrics on {analysis.tuning.description}\n({analysis.split})", fontsize=9)
    bottom.plot(x, [c.false_alarms_per_min for c in curve], color="#E53935", label="false alarms / min")
    bottom.plot(x, [c.frame_fpr * 100 for c in curve], color="#FB8C00", linestyle=":", label="frame FPR [%]")
    bottom.set_ylabel("per minute / %")
    bottom.set_xlabel("NAP threshold")
    if x.min() > 0 and x.max() / x.min() > 20:
        bottom.set_xscale("log")
    for ax in (top, bottom):
        ax.axvline(analysis.current.threshold, color="#607D8B", linestyle="--", label="current")
        ax.axvline(analysis.chosen.threshold, color="#B71C1C", label="chosen")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
    return path
