"""LearnedDetector: a slip scorer trained on the labelled drops of the training trials.

The paper's detector never sees a slip; the engineers who use slipviz label
hundreds. This scorer learns from them: each tick becomes the causal window
features of every modality that declares a window in the modality table
(features/windows.py: the value now, its changes over 0.1-0.5 s, its spread,
its distance from the last 1 s and from the trial's median so far; cameras
through the channel means of their seeded integration branch), and gradient-boosted trees
(scikit-learn's HistGradientBoostingClassifier) are fitted on the training
trials' rows, label 1 in the slip window. The score is the trees' log-odds.

Why trees: measured against a small temporal network in torch on the same
windows and splits (README, "Learning from labels"), the trees ranked as well
or better on the real tables, train in seconds without a tuned schedule, need
no input scaling, and score a tick in well under a millisecond.

The fitted trees are stored as plain arrays (`TreeEnsemble`) in the safetensors
model file, scored by numpy: no pickle, and a file does not depend on
scikit-learn's private classes. `fit` checks that the arrays give the
classifier's own decision function.

Rows of a trial must come in time order. Offline, ``trial_id`` says where each
trial's windows start; online, each trial keeps a `history_stream()` fed every
tick's rows, and passes its output as ``windows``: the same values.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from slipviz.features.modalities import FT_MODES, MODALITIES, PAPER_MODALITIES, modality, ordered
from slipviz.features.windows import (DEFAULT_MEDIAN_TICKS, DEFAULT_WINDOW_TICKS, WindowStream, feature_names,
                                     features_per_value, min_window_ticks, trial_window_features)

from .alarming import threshold_entry
from .base import Detector
from .errors import ModelError
from .io import model_file_errors, read_model_file, write_model_file

#: the one line a training set without a labelled drop gets
NO_LABEL_MESSAGE = ("no labelled drop in the training trials: a learned detector learns from slip windows; label "
                    "drops (`slipviz label set`, `label review`, `label auto`) or train with --detector paper")


@dataclass(frozen=True)
class TreeEnsemble:
    """Additive regression trees as flat arrays: score = baseline + the value of the leaf each tree sends a row to.

    All trees share one node table; ``roots[i]`` is tree i's first node. At a split node a row goes ``left``
    when ``x[feature] <= threshold`` (a missing value goes where ``missing_left`` says), else ``right``.
    """

    feature: np.ndarray  # int64 (nodes,)
    threshold: np.ndarray  # float64 (nodes,)
    left: np.ndarray  # int64 (nodes,): global node index
    right: np.ndarray  # int64 (nodes,)
    missing_left: np.ndarray  # bool (nodes,)
    is_leaf: np.ndarray  # bool (nodes,)
    value: np.ndarray  # float64 (nodes,)
    roots: np.ndarray  # int64 (trees,)
    baseline: float
    depth: int  # the deepest leaf: how many steps a row takes at most

    @classmethod
    def from_classifier(cls, classifier: Any) -> "TreeEnsemble":
        """The trees of a fitted binary HistGradientBoostingClassifier (numerical features only)."""
        if getattr(classifier, "n_trees_per_iteration_", 1) != 1:
            raise ModelError("learned: only a binary classifier's trees can be stored")
        tables, roots, offset = [], [], 0
        for (predictor,) in classifier._predictors:
            nodes = predictor.nodes
            if nodes["is_categorical"].any():
                raise ModelError("learned: categorical splits cannot be stored")
            roots.append(offset)
            tables.append((nodes, offset))
            offset += len(nodes)
        cat = lambda f: np.concatenate([n[f] for n, _ in tables])  # noqa: E731
        shift = np.concatenate([np.full(len(n), off, np.int64) for n, off in tables])
        leaf = cat("is_leaf").astype(bool)
        # leaves point at themselves, so a row that has reached its leaf stays there
        index = np.arange(offset, dtype=np.int64)
        left = np.where(leaf, index, cat("left").astype(np.int64) + shift)
        right = np.where(leaf, index, cat("right").astype(np.int64) + shift)
        return cls(
            feature=np.where(leaf, 0, cat("feature_idx")).astype(np.int64), threshold=cat("num_threshold").astype(np.float64),
            left=left, right=right, missing_left=cat("missing_go_to_left").astype(bool), is_leaf=leaf,
            value=np.where(leaf, cat("value"), 0.0).astype(np.float64), roots=np.asarray(roots, np.int64),
            baseline=float(np.ravel(classifier._baseline_prediction)[0]), depth=int(cat("depth").max()),
        )

    def decision_function(self, X: np.ndarray) -> np.ndarray:
        """float64 (n,) raw scores (log-odds) of float rows X (n, features)."""
        X = np.asarray(X, dtype=np.float64)
        node = np.broadcast_to(self.roots, (len(X), len(self.roots))).copy()
        rows = np.arange(len(X))[:, None]
        for _ in range(self.depth):
            x = X[rows, self.feature[node]]
            go_left = np.where(np.isnan(x), self.missing_left[node], x <= self.threshold[node])
            node = np.where(go_left, self.left[node], self.right[node])
        return self.baseline + self.value[node].sum(axis=1)

    def tensors(self, prefix: str) -> dict[str, np.ndarray]:
        return {f"{prefix}{name}": np.ascontiguousarray(getattr(self, name)) for name in
                ("feature", "threshold", "left", "right", "missing_left", "is_leaf", "value", "roots")}

    @classmethod
    def from_tensors(cls, tensors: Mapping[str, np.ndarray], prefix: str, baseline: float, depth: int) -> "TreeEnsemble":
        """The ensemble `tensors` wrote; ValueError when the arrays do not make trees."""
        t = {name: np.asarray(tensors[f"{prefix}{name}"]) for name in
             ("feature", "threshold", "left", "right", "missing_left", "is_leaf", "value", "roots")}
        n = len(t["feature"])
        if any(len(v) != n for k, v in t.items() if k != "roots") or n == 0:
            raise ValueError("tree arrays of different lengths")
        for name in ("left", "right", "roots"):
            if t[name].dtype.kind not in "iu" or len(t[name]) == 0 or t[name].min() < 0 or t[name].max() >= n:
                raise ValueError(f"tree array {name} points outside the node table")
        if not 0 <= int(depth) <= 64 or not np.isfinite(t["value"]).all():
            raise ValueError("tree depth or leaf values out of range")
        return cls(feature=t["feature"].astype(np.int64), threshold=t["threshold"].astype(np.float64),
                   left=t["left"].astype(np.int64), right=t["right"].astype(np.int64),
                   missing_left=t["missing_left"].astype(bool), is_leaf=t["is_leaf"].astype(bool),
                   value=t["value"].astype(np.float64), roots=t["roots"].astype(np.int64),
                   baseline=float(baseline), depth=int(depth))


def learnable(modalities: Sequence[str]) -> tuple[str, ...]:
    """The modalities a learned scorer takes (those whose spec declares a window), in the table's order."""
    return tuple(m for m in ordered(modalities) if modality(m).window is not None)


#: `LearnedDetector.drift_cut`'s default (docs/learning-from-labels.md, "Features that drift between recording
#: periods"): on real sessions held out, more drops within the budget; on trials of the sessions it trained on, fewer
DEFAULT_DRIFT_CUT = 0.05
#: how many seeded reassignments of the trials to periods say what share of a feature's variance chance gives
CHANCE_SHUFFLES = 19


#: a window feature's range on the training trials' normal rows: these quantiles of it (`LearnedDetector.outside_range`)
NORMAL_RANGE_QUANTILES = (0.001, 0.999)
#: the features `OutsideRange` names, most often outside first
OUTSIDE_NAMED = 6
#: the smallest reference share a ratio is taken against: half of what rows like the training ones give by
#: construction (0.2 %), so a few validation rows that all fall inside do not make every later share look large
OUTSIDE_REFERENCE_FLOOR = (1 - (NORMAL_RANGE_QUANTILES[1] - NORMAL_RANGE_QUANTILES[0])) / 2


@dataclass(frozen=True)
class OutsideRange:
    """How often a dataset's window features leave the range of the training trials' normal rows, counted on the
    features the trees split on (what a model trained on one session meets on the next)."""

    share: float  # of (tick, feature) cells outside the range
    reference: float  # the same share on the validation trials' normal rows, when the model was fitted
    features: dict[str, float]  # the features most often outside, and how often, largest first
    on: str = "validation"  # the trials the reference was counted on ("training" for a model fitted without others)

    @property
    def ratio(self) -> float:
        """How many times as often as on the validation trials (`OUTSIDE_REFERENCE_FLOOR` at least)."""
        return self.share / max(self.reference, OUTSIDE_REFERENCE_FLOOR)


def check_drift_cut(cut: Any, name: str = "learned settings: drift_cut") -> None:
    """A ModelError unless ``cut`` is a share in [0, 1) (``name`` says where it was given: a setting, an option)."""
    if isinstance(cut, bool) or not isinstance(cut, (int, float)) or not 0 <= float(cut) < 1:
        raise ModelError(f"{name} {cut!r} must be a share in [0, 1) of a feature's variance between recording periods "
                         "(0 keeps every feature)")


def drifting_columns(normal: np.ndarray, trial_id: np.ndarray, periods: np.ndarray | None, cut: float,
                     seed: int = 0, shuffles: int = CHANCE_SHUFFLES) -> np.ndarray:
    """Columns of ``normal`` (window features of normal rows) whose share of variance between the ``periods``'
    means (eta^2) is over ``cut`` and over chance: over every one of ``shuffles`` seeded reassignments of the
    trials to periods of the same sizes (a set of few trials tells its periods apart by which objects they
    hold). None (an empty array) without periods, with one period or with ``cut`` 0."""
    if periods is None or not cut or len(np.unique(periods)) < 2:
        return np.zeros(0, dtype=np.int64)
    values = np.nan_to_num(np.asarray(normal, np.float64))
    variance = values.var(axis=0)
    trials, row_trial = np.unique(np.asarray(trial_id).astype(str), return_inverse=True)
    trial_period = np.zeros(len(trials), dtype=np.int64)
    trial_period[row_trial] = np.asarray(periods)
    sums = np.zeros((len(trials), values.shape[1]))
    np.add.at(sums, row_trial, values)
    counts = np.bincount(row_trial, minlength=len(trials)).astype(np.float64)
    mean = values.mean(axis=0)

    def between(assignment: np.ndarray) -> np.ndarray:
        n = np.bincount(assignment, weights=counts)
        means = np.stack([sums[assignment == k].sum(axis=0) for k in range(len(n))]) / np.maximum(n, 1)[:, None]
        return (n[:, None] / len(values) * np.square(means - mean)).sum(axis=0)

    rng = np.random.default_rng(seed)
    chance = np.max([between(rng.permutation(trial_period)) for _ in range(shuffles)], axis=0)
    observed = between(trial_period)
    share = np.divide(observed, variance, out=np.zeros_like(observed), where=variance > 0)
    return np.flatnonzero((share > cut) & (observed > chance))


class LearnedDetector(Detector):
    """Gradient-boosted trees on causal windows of every modality, trained on the labelled slip windows.

    Parameters
    ----------
    modalities : sequence of str
        Modality names; those whose spec declares no window (the gripper: a label leak on generated trials)
        are left out of the scorer.
    ft_mode : {"weight", "wrench"}
    seed : int
        Seeds the trees and the camera branches.
    window_ticks : int
        Ticks of history each window holds (10 = 1 s).
    median_ticks : int
        The trial median each value is also taken from reaches back this many ticks (600 = 60 s); 0: no
        median feature (models saved before it load so).
    max_iter, learning_rate, max_leaf_nodes, min_samples_leaf, l2_regularization
        HistGradientBoostingClassifier's settings (no early stopping: its internal split would cut trials).
    max_features : float
        The share of the window features each split may choose among, drawn with ``seed`` (1.0: every feature
        at every split). 0.5 was measured against 1.0 and not kept (docs/learning-from-labels.md, "Half the
        features at each split"): about one point more on the real tables, within their noise, and the demo's
        hybrid misses 2 of its 5 drops.
    drift_cut : float
        A window feature whose level on the training trials' normal rows is told apart by their recording period
        (``fit``'s ``periods``) more than this (the share of its variance between the periods' means, eta^2) is
        left out of the trees: it follows the microphone, the room or a sensor's drift, not the drop, and a
        later session meets it elsewhere. 0: every feature kept (models saved before it). Without ``periods``
        (fewer than 100 training trials: `evaluation.split.recording_periods`) nothing is left out.
    threshold_quantile : float
        ``threshold_`` = this quantile of the validation (else training) normal rows' scores, as the paper's.
    """

    def __init__(
        self,
        modalities: Sequence[str] = PAPER_MODALITIES,
        ft_mode: str = "weight",
        seed: int = 0,
        window_ticks: int = DEFAULT_WINDOW_TICKS,
        median_ticks: int = DEFAULT_MEDIAN_TICKS,
        max_iter: int = 200,
        learning_rate: float = 0.05,
        max_leaf_nodes: int = 31,
        min_samples_leaf: int = 20,
        l2_regularization: float = 0.0,
        max_features: float = 1.0,
        drift_cut: float = DEFAULT_DRIFT_CUT,
        threshold_quantile: float = 0.9,
    ):
        self.modalities = tuple(modalities)
        self.ft_mode = ft_mode
        self.seed = seed
        self.window_ticks = window_ticks
        self.median_ticks = median_ticks
        self.max_iter = max_iter
        self.learning_rate = learning_rate
        self.max_leaf_nodes = max_leaf_nodes
        self.min_samples_leaf = min_samples_leaf
        self.l2_regularization = l2_regularization
        self.max_features = max_features
        self.drift_cut = drift_cut
        self.threshold_quantile = threshold_quantile

    _PARAMS = ("modalities", "ft_mode", "seed", "window_ticks", "median_ticks", "max_iter", "learning_rate", "max_leaf_nodes",
               "min_samples_leaf", "l2_regularization", "max_features", "drift_cut", "threshold_quantile")

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        return {name: getattr(self, name) for name in self._PARAMS}

    def set_params(self, **params: Any) -> "LearnedDetector":
        for name, value in params.items():
            if name not in self._PARAMS:
                raise ModelError(f"learned settings: unknown parameter {name!r}; see LearnedDetector's parameters")
            setattr(self, name, tuple(value) if name == "modalities" else value)
        return self

    kind_ = "learned"
    score_name = "learned score"

    def __repr__(self) -> str:
        return (f"LearnedDetector(modalities={self.modalities!r}, seed={self.seed!r}, "
                f"window_ticks={self.window_ticks!r}, median_ticks={self.median_ticks!r})")

    # -- settings and inputs --------------------------------------------------------
    def _validate_params(self) -> None:
        try:
            names = ordered(self.modalities)
        except Exception as exc:
            raise ModelError(f"learned settings: {exc}") from None
        if not names or len(names) != len(self.modalities):
            raise ModelError(f"learned settings: modalities must be distinct names, got {self.modalities}")
        if not learnable(names):
            raise ModelError(f"learned settings: none of {', '.join(names)} declares a window in the modality table; "
                             "a learned detector needs a sensor it may learn from (F/T, microphone, a camera)")
        if self.ft_mode not in FT_MODES:
            raise ModelError(f"learned settings: ft_mode must be one of {FT_MODES}, got {self.ft_mode!r}")
        ticks = self.window_ticks
        if isinstance(ticks, bool) or not isinstance(ticks, int) or not min_window_ticks() <= ticks <= 600:
            raise ModelError(f"learned settings: window_ticks {ticks!r} must be a tick count in "
                             f"{min_window_ticks()}..600 (10 = the last 1 s)")
        ticks = self.median_ticks
        if isinstance(ticks, bool) or not isinstance(ticks, int) or not 0 <= ticks <= 36000:
            raise ModelError(f"learned settings: median_ticks {ticks!r} must be a tick count in 0..36000 "
                             "(600 = the trial's last 60 s, 0 = no median feature)")
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1 and 0 < float(self.learning_rate) <= 1):
            raise ModelError("learned settings: max_iter must be >= 1 and learning_rate in (0, 1]")
        share = self.max_features
        if isinstance(share, bool) or not isinstance(share, (int, float)) or not 0 < float(share) <= 1:
            raise ModelError(f"learned settings: max_features {share!r} must be a share in (0, 1] of the window "
                             "features each split may choose among (1 = all)")
        check_drift_cut(self.drift_cut)
        if not 0 < float(self.threshold_quantile) < 1:
            raise ModelError(f"learned settings: threshold_quantile {self.threshold_quantile!r} must lie in (0, 1)")

    @property
    def inputs_(self) -> tuple[str, ...]:
        """The modalities the scorer reads (those with a window)."""
        return learnable(self.modalities)

    def _values(self, features: Mapping[str, Any], name: str,
                given: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Per modality, the (n, d) float64 values its window takes (the row, or a camera's branch channel means);
        ``given``: cameras' values computed before (`integrated_block`), taken as they are."""
        if not isinstance(features, Mapping):
            raise ModelError(f"model input: {name} must be a dict of modality arrays, got {type(features).__name__}")
        given = given or {}
        out: dict[str, np.ndarray] = {}
        n_rows = None
        for m in self.inputs_:
            if m not in features:
                raise ModelError(f"model input: {name} has no {m!r} (keys: {sorted(features)}); "
                                 f"compute it or fit with modalities without it")
            rows = self._checked_rows(features[m], m, name)
            if n_rows is not None and len(rows) != n_rows:
                raise ModelError(f"model input: {name} modalities have different row counts ({n_rows} vs {len(rows)})")
            n_rows = len(rows)
            if m in given:
                out[m] = np.asarray(given[m], np.float64)
                if out[m].shape != (n_rows, self._value_width(m)):
                    raise ModelError(f"model input: the window values given for {m!r} have shape {out[m].shape}, "
                                     f"expected ({n_rows}, {self._value_width(m)})")
            elif modality(m).window == "branch":
                out[m] = self._branch_means(m, rows)
            else:
                out[m] = rows.reshape(len(rows), -1).astype(np.float64)
        if not n_rows:
            raise ModelError(f"model input: {name} has no rows")
        return out

    def _checked_rows(self, raw: Any, m: str, name: str) -> np.ndarray:
        """One modality's rows as float32 (cameras' uint8 scaled to [0, 1]), their shape and values checked."""
        raw = np.asarray(raw)
        rows = raw.astype(np.float32) / 255.0 if raw.dtype == np.uint8 else np.asarray(raw, np.float32)
        expected = tuple(self.feature_shapes_.get(m, modality(m).row_shape(self.ft_mode)))
        if rows.ndim < 1 or rows.shape[1:] != expected:
            raise ModelError(f"model input: {name}[{m!r}] has shape {rows.shape}, expected (n, "
                             f"{', '.join(map(str, expected))}); check the feature extraction")
        if not np.isfinite(rows).all():
            raise ModelError(f"model input: {name}[{m!r}] contains NaN or infinite values; clean or drop those rows")
        return rows

    @property
    def image_modalities_(self) -> tuple[str, ...]:
        """The cameras whose window values (branch channel means) the online detector may compute per frame."""
        self._check_fitted()
        return tuple(m for m in self.inputs_ if modality(m).window == "branch")

    def integrated_block(self, modality_name: str, rows: Any) -> np.ndarray:
        """(n, channels) float64: what a camera's window takes of its frames (its branch's channel means),
        computed online once a frame has arrived and passed to `history_stream().push` as ``integrated``."""
        self._check_fitted()
        if modality_name not in self.image_modalities_:
            raise ModelError(f"learned: {modality_name!r} is not one of its cameras {self.image_modalities_}")
        return self._branch_means(modality_name, self._checked_rows(rows, modality_name, "frame"))

    def _branch_means(self, name: str, rows: np.ndarray) -> np.ndarray:
        """(n, channels) float64: a camera frame's integration branch, averaged over its 8x8 grid."""
        import torch

        with torch.inference_mode():
            block = self.branches_.branch_output(name, torch.from_numpy(np.clip(rows, 0.0, 1.0)))
        return block.reshape(len(rows), self.branches_.branch_specs[self.branches_.modalities.index(name)].channels, -1) \
            .mean(dim=2).numpy().astype(np.float64)

    def windows(self, features: Mapping[str, Any], trial_id: Any, name: str = "features",
                given: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """The scorer's input rows offline: (n, F) float64 window features of whole trials (time order per trial)."""
        values = self._values(features, name, given)
        n = len(next(iter(values.values())))
        if trial_id is None or len(np.asarray(trial_id)) != n:
            raise ModelError(f"model input: a learned detector needs trial_id with the rows of {name} (one per row, "
                             "rows in time order per trial): its windows are each trial's last ticks")
        return np.concatenate([trial_window_features(v, trial_id, self.window_ticks, self.median_ticks)
                               for v in values.values()], axis=1)

    def history_stream(self) -> "TrialWindows":
        """A fresh per-trial stream: push each tick's rows (modality -> 1-row array, time order) and pass what it
        returns as keyword arguments of `score_samples` (``windows``)."""
        self._check_fitted()
        return TrialWindows(self)

    @property
    def feature_names_(self) -> list[str]:
        self._check_fitted()
        return self._window_feature_names()

    def _window_feature_names(self) -> list[str]:
        return [n for m, w in self.value_widths_.items() for n in feature_names(m, w, self.median_ticks)]

    # -- estimator --------------------------------------------------------------
    def fit(
        self,
        features: Mapping[str, Any],
        y: Any,
        *,
        trial_id: Any,
        val_features: Mapping[str, Any] | None = None,
        val_trial_id: Any | None = None,
        context: Mapping[str, Any] | None = None,
        drop_sources: Mapping[str, str] | None = None,
        periods: Any | None = None,
    ) -> "LearnedDetector":
        """Fit on the training trials' rows, normal (label 0) and slip (label 1), in time order per trial.

        ``val_features`` / ``val_trial_id``: normal validation rows, for ``threshold_``. ``drop_sources``: trial ->
        where its drop time came from (label store, `label auto`, authors' table), kept in ``training_summary_``.
        ``periods``: per row, the recording period of its trial (`evaluation.split.recording_periods`), for
        ``drift_cut``. A ModelError (`NO_LABEL_MESSAGE`) when no training row is a slip.
        """
        from sklearn.ensemble import HistGradientBoostingClassifier

        self._validate_params()
        y = np.asarray(y).astype(np.int8).ravel()
        trial_id = np.asarray(trial_id).astype(str)
        if not (y == 1).any():
            raise ModelError(NO_LABEL_MESSAGE)
        if (y == 1).all():
            raise ModelError("learned: every training row is a slip; the training trials need their normal rows too")
        self.training_context_ = dict(context or {})
        self._reset_alarm_policy()
        self._fit_shapes(features)
        X = self.windows(features, trial_id)
        if len(y) != len(X):
            raise ModelError(f"learned: {len(y)} labels for {len(X)} rows")
        periods = None if periods is None else np.asarray(periods)
        if periods is not None and len(periods) != len(y):
            raise ModelError(f"learned: {len(periods)} recording periods for {len(y)} rows (one per row)")
        drifting = drifting_columns(X[y == 0], trial_id[y == 0], None if periods is None else periods[y == 0],
                                    float(self.drift_cut), seed=self.seed)
        windows = X
        if len(drifting):
            X = X.copy()
            X[:, drifting] = 0.0  # a constant column: no tree splits on it, so scoring needs no mask
        names = self._window_feature_names()
        self.drifting_features_ = [names[i] for i in drifting]
        classifier = HistGradientBoostingClassifier(
            max_iter=self.max_iter, learning_rate=self.learning_rate, max_leaf_nodes=self.max_leaf_nodes,
            min_samples_leaf=self.min_samples_leaf, l2_regularization=self.l2_regularization,
            max_features=float(self.max_features), early_stopping=False, random_state=self.seed,
        )
        # one OpenMP thread: on a busy 2-core robot PC (or CI) scikit-learn's thread team spun for minutes where
        # one thread fits in seconds, and the trees are the same either way
        from threadpoolctl import threadpool_limits

        with threadpool_limits(limits=1, user_api="openmp"):
            classifier.fit(X, y)
        self._set_trees(TreeEnsemble.from_classifier(classifier))
        reference = classifier.decision_function(X[:256])
        if not np.allclose(self.trees_.decision_function(X[:256]), reference, rtol=1e-9, atol=1e-9):
            raise ModelError("learned: the stored trees do not reproduce the classifier (scikit-learn changed its "
                             "tree layout); report this with your scikit-learn version")
        slip_trials = sorted(set(trial_id[y == 1].tolist()))
        sources = {t: str((drop_sources or {}).get(t, "unknown")) for t in slip_trials}
        self.training_summary_ = {
            "n_rows": int(len(y)), "n_slip_rows": int(y.sum()), "n_trials": int(len(set(trial_id.tolist()))),
            "n_drops": len(slip_trials), "drop_sources": dict(sorted(Counter(sources.values()).items())),
            "n_features": int(X.shape[1]), "inputs": list(self.inputs_),
            "drifting_features": list(self.drifting_features_),
        }
        self.normal_range_ = np.quantile(windows[y == 0], NORMAL_RANGE_QUANTILES, axis=0)
        if val_features is not None:
            val_windows = self.windows(val_features, val_trial_id)
            normal = self.trees_.decision_function(val_windows)
            where = "validation"
        else:
            val_windows = windows[y == 0]
            normal = self.trees_.decision_function(X[y == 0])
            where = "training"
        self.outside_reference_on_ = where  # the trials whose normal rows give the reference share
        cells = self._outside_cells(val_windows)
        self.outside_reference_ = float(cells.mean()) if cells.size else 0.0  # no rows, or trees that never split
        self.threshold_ = float(np.quantile(normal, float(self.threshold_quantile)))
        self.threshold_history_ = [threshold_entry(self.threshold_, f"quantile {self.threshold_quantile} of {where} learned scores")]
        return self

    def _fit_shapes(self, features: Mapping[str, Any]) -> None:
        """The per-row shapes of flexible modalities (MFCC count), the camera branches, the value widths."""
        shapes: dict[str, tuple[int, ...]] = {}
        for name in self.inputs_:
            spec = MODALITIES[name]
            if spec.flexible_width is not None and name in features:
                width = tuple(np.shape(features[name])[1:])
                if len(width) != 1 or width[0] not in spec.flexible_width:
                    raise ModelError(f"model input: features[{name!r}] has {width} values per row, expected "
                                     f"{spec.flexible_width.start}..{spec.flexible_width.stop - 1}")
                shapes[name] = width
        self.feature_shapes_ = shapes
        self.branches_ = self._camera_branches()
        self.value_widths_ = {m: self._value_width(m) for m in self.inputs_}

    def _camera_branches(self):
        """The seeded integration branches of the cameras the scorer windows (None without a camera)."""
        from .pipeline import integration_network

        cameras = [m for m in self.inputs_ if modality(m).window == "branch"]
        return integration_network(cameras, self.ft_mode, self.seed) if cameras else None

    def _value_width(self, name: str) -> int:
        if modality(name).window == "branch":
            return int(self.branches_.branch_specs[self.branches_.modalities.index(name)].channels)
        return int(np.prod(self.feature_shapes_.get(name, modality(name).row_shape(self.ft_mode))))

    def _check_fitted(self) -> None:
        if not hasattr(self, "trees_"):
            raise ModelError("learned: this detector is not fitted; call fit(...) or load a model file first")

    def score_samples(self, features: Mapping[str, Any] | None = None, kind: str | None = None, *,
                      trial_id: Any | None = None, windows: Any | None = None,
                      integrated: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Slip score of each row (the trees' log-odds): float64 (n,), higher = more likely a slip.

        Offline: ``features`` with ``trial_id`` (whole trials in time order). Online: ``windows``, the rows a
        `history_stream()` returned for these ticks (``features`` then unused; the frames' ``integrated`` values
        went into those windows).
        """
        self._check_fitted()
        if kind not in (None, "learned"):
            raise ModelError(f"learned: score kind {kind!r} is not available; a learned detector scores its trees' "
                             "log-odds (kind None)")
        X = np.asarray(windows, np.float64) if windows is not None else self.windows(features, trial_id, given=integrated)
        return self.trees_.decision_function(X)

    def outside_range(self, features: Mapping[str, Any], trial_id: Any, counted: Any | None = None) -> OutsideRange | None:
        """How often these rows' window features (whole trials, time order per trial) leave the training trials'
        normal range (`NORMAL_RANGE_QUANTILES`), against the validation trials' normal rows; ``counted``: the rows
        to count (a boolean mask, e.g. the normal ones: a slip leaves the range by design), the windows still
        over whole trials. None for a model saved without a range."""
        self._check_fitted()
        if self.normal_range_ is None:
            return None
        windows = self.windows(features, trial_id)
        return self._outside(windows if counted is None else windows[np.asarray(counted, bool)], self.outside_reference_)

    def outside_report(self, outside: np.ndarray, ticks: int) -> OutsideRange | None:
        """`outside_range` of ticks counted online (`TrialWindows.outside_counts`, summed over trials): per feature
        the trees split on, how many of ``ticks`` were outside; None for a model saved without a range."""
        self._check_fitted()
        if self.normal_range_ is None:
            return None
        return self._report(np.asarray(outside, np.float64) / max(int(ticks), 1), self.outside_reference_)

    def _set_trees(self, trees: TreeEnsemble) -> None:
        self.trees_ = trees
        # the window features the trees split on: the columns the training range is counted over (found once, an
        # online tick counts its values against them)
        self.split_on_ = np.unique(trees.feature[~trees.is_leaf])

    def _outside_cells(self, windows: np.ndarray) -> np.ndarray:
        """(n, features split on) bool: which window values lie outside the training normal range (a missing
        value, NaN, outside neither bound)."""
        split_on = self.split_on_
        low, high = self.normal_range_[:, split_on]
        values = np.asarray(windows, np.float64)[:, split_on]
        return (values < low) | (values > high)

    def _outside(self, windows: np.ndarray, reference: float) -> OutsideRange:
        cells = self._outside_cells(windows)
        return self._report(cells.mean(axis=0) if len(cells) else np.zeros(cells.shape[1]), reference)

    def _report(self, per_feature: np.ndarray, reference: float) -> OutsideRange:
        """The `OutsideRange` of each split-on feature's share of values outside."""
        split_on, names = self.split_on_, self._window_feature_names()
        most = [i for i in np.argsort(-per_feature, kind="stable")[:OUTSIDE_NAMED] if per_feature[i] > 0]
        return OutsideRange(float(per_feature.mean()) if len(per_feature) else 0.0, float(reference),
                            {names[split_on[i]]: float(per_feature[i]) for i in most}, self.outside_reference_on_)

    # -- persistence ------------------------------------------------------------
    def _state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        self._check_fitted()
        header = {
            "params": self.get_params(),
            "feature_shapes": {k: list(v) for k, v in self.feature_shapes_.items()},
            "value_widths": dict(self.value_widths_),
            "trees": {"baseline": self.trees_.baseline, "depth": self.trees_.depth},
            "threshold": self.threshold_,
            "threshold_history": self.threshold_history_,
            "training_summary": self.training_summary_,
            "training_context": self.training_context_,
            "alarm_policy": self._alarm_policy_header(),
        }
        tensors = self.trees_.tensors("trees.")
        if self.normal_range_ is not None:
            tensors["normal_range"] = np.ascontiguousarray(self.normal_range_)
            header["outside_reference"] = self.outside_reference_
            header["outside_reference_on"] = self.outside_reference_on_
        if self.branches_ is not None:
            tensors.update({f"branches.{k}": v.numpy() for k, v in self.branches_.state_dict().items()})
        return header, tensors

    @classmethod
    def _restore(cls, header: dict[str, Any], tensors: dict[str, np.ndarray], prefix: str = "") -> "LearnedDetector":
        import torch

        # a model saved before the median feature has no median_ticks: it was trained without one (one saved
        # before max_features, with every feature at every split: the default)
        model = cls(**{"median_ticks": 0, "drift_cut": 0.0, **header["params"]})
        model._validate_params()
        model.feature_shapes_ = {k: tuple(int(x) for x in v) for k, v in (header.get("feature_shapes") or {}).items()}
        model.branches_ = model._camera_branches()
        if model.branches_ is not None:
            start = prefix + "branches."
            model.branches_.load_state_dict({k[len(start):]: torch.from_numpy(v.copy()) for k, v in tensors.items()
                                             if k.startswith(start)})
        model.value_widths_ = {m: model._value_width(m) for m in model.inputs_}
        if {k: int(v) for k, v in header["value_widths"].items()} != model.value_widths_:
            raise ValueError("the stored window widths are not the detector's")
        trees = header["trees"]
        model._set_trees(TreeEnsemble.from_tensors(tensors, prefix + "trees.", trees["baseline"], trees["depth"]))
        n_features = sum(model.value_widths_.values()) * features_per_value(model.median_ticks)
        if int(model.trees_.feature.max()) >= n_features:
            raise ValueError("a tree splits on a window feature the detector does not compute")
        model.threshold_ = float(header["threshold"])
        model.threshold_history_ = list(header["threshold_history"])
        model.training_summary_ = dict(header["training_summary"])
        model.drifting_features_ = list(model.training_summary_.get("drifting_features", []))  # none before drift_cut
        model.training_context_ = dict(header.get("training_context") or {})
        # models saved before the record of their training range have none: `outside_range` says nothing
        model.normal_range_ = None
        model.outside_reference_, model.outside_reference_on_ = 0.0, "validation"
        if prefix + "normal_range" in tensors:
            model.normal_range_ = np.asarray(tensors[prefix + "normal_range"], np.float64)
            if model.normal_range_.shape != (len(NORMAL_RANGE_QUANTILES), n_features):
                raise ValueError("the stored training range does not match the window features")
            model.outside_reference_ = float(header["outside_reference"])
            model.outside_reference_on_ = str(header.get("outside_reference_on", "validation"))
        model._restore_alarm_policy(header.get("alarm_policy"))
        return model

    def save(self, path: Path | str) -> None:
        """Atomically write one model file (safetensors: no pickle)."""
        header, tensors = self._state()
        write_model_file(path, type(self).__name__, header, tensors)

    @classmethod
    def _from_file(cls, path: Path | str, header: dict[str, Any], tensors: dict[str, np.ndarray]) -> "LearnedDetector":
        with model_file_errors(path):
            return cls._restore(header, tensors)

    @classmethod
    def load(cls, path: Path | str) -> "LearnedDetector":
        header, tensors = read_model_file(path, expected_class=cls.__name__)
        return cls._from_file(path, header, tensors)


class TrialWindows:
    """One trial's window state online: ``push(rows) -> {"windows": (1, F)}``, rows = one tick's inputs by modality."""

    def __init__(self, detector: LearnedDetector):
        self.detector = detector
        self.streams = {m: WindowStream(detector.window_ticks, detector.median_ticks) for m in detector.inputs_}
        self._reset_counts()

    def _reset_counts(self) -> None:
        # per feature the trees split on, the ticks whose value was outside the training normal range (None: a model
        # saved without one)
        ranged = self.detector.normal_range_ is not None
        self._outside = np.zeros(len(self.detector.split_on_), np.int64) if ranged else None
        self._ticks = 0

    def fork(self) -> "TrialWindows":
        """A copy of the trial's windows so far that goes on on its own (a tick scored ahead pushes into a fork)."""
        other = TrialWindows.__new__(TrialWindows)
        other.detector = self.detector
        other.streams = {m: stream.fork() for m, stream in self.streams.items()}
        other._outside = None if self._outside is None else self._outside.copy()
        other._ticks = self._ticks
        return other

    def push(self, rows: Mapping[str, Any], integrated: Mapping[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """``integrated``: cameras' `integrated_block` of this tick's frames, computed when they arrived."""
        values = self.detector._values(rows, "tick", given=integrated)
        windows = np.concatenate([self.streams[m].push(values[m]) for m in self.streams], axis=1)
        if self._outside is not None:
            self._outside += self.detector._outside_cells(windows)[0]
            self._ticks += 1
        return {"windows": windows}

    def outside_counts(self) -> tuple[np.ndarray, int] | None:
        """This trial's ticks so far and, per feature the trees split on, how many were outside the training normal
        range (`LearnedDetector.outside_report` reads them); None for a model saved without a range."""
        return None if self._outside is None else (self._outside.copy(), self._ticks)

    def reset(self) -> None:
        for stream in self.streams.values():
            stream.reset()
        self._reset_counts()
