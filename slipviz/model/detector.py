"""NAPDetector: the paper's autoencoder + RaPP score as a scikit-learn-style estimator.

Works on any (n, d) float array. Training: Adam on the summed squared error
of each batch (the authors' loss; Adam is insensitive to the scale), losses
reported as mean squared error summed over features, per sample. The epoch
with the lowest validation loss is kept; training stops after ``patience``
epochs without improvement. NAP statistics come from the training rows, the
threshold is a quantile of the validation scores. Both are computed with the
forward pass that scores (``inference_dtype``): a reduced precision is then
the detector's own, not float32 statistics applied to rounded differences.
"""

from __future__ import annotations

import copy
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from sklearn.base import BaseEstimator

from .alarming import threshold_entry
from .autoencoder import Autoencoder, choose_widths, fold_batchnorm, recalibrate_batchnorm
from .defaults import NAP_DEFAULTS, is_shrinkage
from .errors import ModelError
from .io import model_file_errors, read_model_file, write_model_file
from .weight_only import KERNELS, WEIGHT_ONLY
from .nap import (
    INFERENCE_DTYPES,
    SCORE_KINDS,
    FusedScorer,
    NAPStatistics,
    block_bounds,
    choose_shrinkage,
    difference_matrix,
    fit_nap,
    scored_difference_matrix,
    pack_factor,
    unpack_factor,
    whitening_factor,
)

#: Rows per scoring batch: 1024 beat 256 and 4096 on 2 cores (fp32, bench_detector.py).
SCORE_BATCH = 1024


def as_matrix(X: Any, name: str = "X", n_features: int | None = None) -> np.ndarray:
    """Validated float32 (n, d) copy-free view of X; ModelError otherwise."""
    try:
        array = np.asarray(X, dtype=np.float32)
    except (TypeError, ValueError):
        raise ModelError(f"model input: {name} is not a numeric array; pass an (n, d) float array") from None
    if array.ndim != 2 or array.shape[0] == 0:
        raise ModelError(f"model input: {name} has shape {array.shape}, expected (n, d) with n >= 1; reshape it")
    if n_features is not None and array.shape[1] != n_features:
        raise ModelError(
            f"model input: {name} has {array.shape[1]} features but the model was fitted on {n_features}; "
            "use the same feature layout as in training"
        )
    if not np.isfinite(array).all():
        raise ModelError(f"model input: {name} contains NaN or infinite values; clean or drop those rows")
    return np.ascontiguousarray(array)


class NAPDetector(BaseEstimator):
    """Autoencoder + RaPP anomaly scores on any (n, d) float array.

    scikit-learn / PyOD style: every setting is an ``__init__`` parameter
    (``get_params`` / ``set_params`` / ``sklearn.base.clone`` work, declared
    once by this signature), fitted state ends in ``_``.

    Parameters
    ----------
    bottleneck : int, float or None
        Width of the innermost layer: an int as it is (default and the paper: 100,
        which *expands* inputs of 100 features or fewer; measured better than
        shrinking for F/T on the real tables, see model/defaults.py), None = shrink
        from the input, min(100, n_features // 8) (autoencoder.auto_bottleneck),
        a float in (0, 1) = that fraction of the input.
    n_layers : int
        Encoder layers from the input to the bottleneck (the paper: 5); widths
        interpolate linearly (autoencoder.layer_widths).
    hidden_layer_sizes : sequence of int or None
        Explicit encoder widths after the input, the last one the bottleneck
        (e.g. (512, 256, 64)); the decoder mirrors them. Overrides
        ``bottleneck`` and ``n_layers``.
    negative_slope : float
        LeakyReLU slope of the hidden blocks.
    lr, batch_size, max_epochs, patience : float, int, int, int
        Adam learning rate, rows per gradient step, epoch limit, and epochs
        without a lower validation loss before training stops (the best epoch is kept).
    score : {"nap", "sap", "recon"}
        Default kind of ``score_samples``: RaPP's NAP (the paper), SAP, or the
        plain reconstruction error.
    threshold_quantile : float
        ``threshold_`` = this quantile of the validation scores.
    seed : int
        Seeds the weights, the batch order and the fallback validation split.
    nap_rtol, nap_components : float or None, int or None
        Opt-in truncation of the NAP whitening (None: every component above the
        numerical floor, the exact score).
    nap_shrinkage : float or "auto"
        lambda >= 0 adds lambda * (mean retained variance) to every variance of the
        NAP whitening (0, the default: the paper's NAP). "auto": the smallest lambda
        under which the validation rows' median NAP is at most 2x the training rows'
        (model/nap.py choose_shrinkage), 0 wherever that already holds.
    inference_dtype : {"float32", "bfloat16", "float16", "int8"}
        float32 is exact; bfloat16 an opt-in faster approximation for batches;
        float16 (weight-only: float32 activations and accumulation) / int8 (7-bit
        activations, integer accumulation) opt-in approximations for batch-1
        latency, half / a quarter of the bytes read per frame (model/weight_only.py).
        ``fit`` computes the NAP statistics and the threshold with this precision's
        forward pass; switching a fitted detector (``set_inference_dtype``) keeps
        the statistics of ``nap_precision_`` unless ``refit_nap`` is called.
    batchnorm_stats : {"running", "exact"}
        "running" (the paper's): the kept network's BatchNorm statistics are the
        running averages, which lag the weights when an epoch is one or two steps.
        "exact": before every validation they are the exact averages over the
        training rows (autoencoder.recalibrate_batchnorm), so the validated and
        kept network is the trained one; best_epoch_ may then be -1 (the initial network).
    verbose : bool
        A progress bar while training.

    Attributes
    ----------
    threshold_ : float
        Scores above it are slips (``predict`` = 1).
    threshold_history_ : list of dict
        Every threshold set, with its source and time.
    nap_shrinkage_ : float
        The lambda the whitening was fitted with ("auto" resolved).
    nap_held_out_ratio_ : float or None
        Median NAP of the validation rows over the training rows' at that lambda (None: not measured).
    nap_precision_ : str
        The inference_dtype whose forward pass gave the NAP statistics (and fit's
        threshold); scores at another precision are approximations of them.
    best_epoch_, n_epochs_, train_loss_, val_loss_ : int, int, list, list
        What training did.
    """

    def __init__(
        self,
        bottleneck: int = NAP_DEFAULTS["bottleneck"],
        n_layers: int = NAP_DEFAULTS["n_layers"],
        hidden_layer_sizes: "tuple[int, ...] | None" = NAP_DEFAULTS["hidden_layer_sizes"],
        negative_slope: float = NAP_DEFAULTS["negative_slope"],
        lr: float = NAP_DEFAULTS["lr"],
        batch_size: int = NAP_DEFAULTS["batch_size"],
        max_epochs: int = NAP_DEFAULTS["max_epochs"],
        patience: int = NAP_DEFAULTS["patience"],
        score: str = NAP_DEFAULTS["score"],
        threshold_quantile: float = NAP_DEFAULTS["threshold_quantile"],
        seed: int = NAP_DEFAULTS["seed"],
        nap_rtol: float | None = NAP_DEFAULTS["nap_rtol"],
        nap_components: int | None = NAP_DEFAULTS["nap_components"],
        nap_shrinkage: "float | str" = NAP_DEFAULTS["nap_shrinkage"],
        inference_dtype: str = NAP_DEFAULTS["inference_dtype"],
        batchnorm_stats: str = NAP_DEFAULTS["batchnorm_stats"],
        verbose: bool = NAP_DEFAULTS["verbose"],
    ):
        self.bottleneck = bottleneck
        self.n_layers = n_layers
        self.hidden_layer_sizes = hidden_layer_sizes
        self.negative_slope = negative_slope
        self.lr = lr
        self.batch_size = batch_size
        self.max_epochs = max_epochs
        self.patience = patience
        self.score = score
        self.threshold_quantile = threshold_quantile
        self.seed = seed
        self.nap_rtol = nap_rtol
        self.nap_components = nap_components
        self.nap_shrinkage = nap_shrinkage
        self.inference_dtype = inference_dtype
        self.batchnorm_stats = batchnorm_stats
        self.verbose = verbose

    def _check_params(self) -> None:
        if self.score not in SCORE_KINDS:
            raise ModelError(f"model settings: score={self.score!r} is not one of {SCORE_KINDS}; pick one")
        if not 0.0 < self.threshold_quantile < 1.0:
            raise ModelError(f"model settings: threshold_quantile={self.threshold_quantile} must lie in (0, 1)")
        self._check_inference_dtype()
        if self.batchnorm_stats not in ("running", "exact"):
            raise ModelError(f"model settings: batchnorm_stats={self.batchnorm_stats!r} is not 'running' or 'exact'")
        if self.batch_size < 2 or self.max_epochs < 1 or self.patience < 1:
            raise ModelError("model settings: batch_size >= 2, max_epochs >= 1 and patience >= 1 are required")
        if not (isinstance(self.lr, (int, float)) and self.lr > 0 and math.isfinite(self.lr)):
            raise ModelError(f"model settings: lr={self.lr!r} must be a positive number")
        if not is_shrinkage(self.nap_shrinkage):
            raise ModelError(f"model settings: nap_shrinkage={self.nap_shrinkage!r} must be 'auto' or a number >= 0 "
                             "(0 is the paper's NAP)")
        self._widths(2)  # bottleneck / hidden_layer_sizes checked before any training

    def _widths(self, n_features: int) -> list[int]:
        if self.hidden_layer_sizes is None and not (isinstance(self.n_layers, int) and self.n_layers >= 1):
            raise ModelError(f"model settings: n_layers={self.n_layers!r} must be a positive integer")
        try:
            return choose_widths(n_features, self.bottleneck, self.n_layers, self.hidden_layer_sizes)
        except (TypeError, ValueError) as exc:
            raise ModelError(f"model settings: {exc}") from None

    def _autoencoder(self, n_features: int) -> Autoencoder:
        return Autoencoder(n_features, self.bottleneck, self.n_layers, self.negative_slope, seed=self.seed,
                           hidden_layer_sizes=self.hidden_layer_sizes)

    def _check_inference_dtype(self) -> None:
        if self.inference_dtype not in INFERENCE_DTYPES:
            raise ModelError(
                f"model settings: inference_dtype={self.inference_dtype!r} is not one of {tuple(INFERENCE_DTYPES)}; "
                "float32 is exact; bfloat16 (batches), float16 and int8 (one frame) are faster approximations"
            )
        layer_type = WEIGHT_ONLY.get(INFERENCE_DTYPES[self.inference_dtype])
        reason = layer_type.unsupported() if layer_type is not None else None
        if reason:
            raise ModelError(f"model settings: inference_dtype={self.inference_dtype!r}: {reason}")

    def fit(self, X: Any, X_val: Any | None = None) -> "NAPDetector":
        """Train on normal rows.

        Parameters
        ----------
        X : array of shape (n, d)
            Normal training rows (no slips).
        X_val : array of shape (m, d), optional
            Normal validation rows for early stopping and the threshold; without
            it 10 % of ``X`` are held out (seeded).

        Returns
        -------
        self
        """
        self._check_params()
        X = as_matrix(X)
        rng = np.random.default_rng(self.seed)
        if X_val is None:
            order = rng.permutation(len(X))
            n_val = max(1, int(round(0.1 * len(X))))
            X_val, X = X[np.sort(order[:n_val])], X[np.sort(order[n_val:])]
        else:
            X_val = as_matrix(X_val, "X_val", X.shape[1])
        if len(X) < 2:
            raise ModelError(f"model input: {len(X)} training row(s) after the validation split; give at least 3 rows")
        self.n_features_in_ = X.shape[1]
        self._widths(X.shape[1])
        model = self._autoencoder(X.shape[1])
        started = time.perf_counter()
        self._train(model, X, X_val, rng)
        self.autoencoder_ = model.eval()
        self.training_seconds_ = time.perf_counter() - started
        self._fit_nap(X, X_val)
        self.n_train_, self.n_val_ = len(X), len(X_val)
        self.threshold_history_ = []
        self._fit_threshold(X_val)
        return self

    def _differences(self, X: np.ndarray) -> np.ndarray:
        """d(x) of rows X with the forward pass of inference_dtype."""
        if self.inference_dtype == "float32":
            return difference_matrix(self.autoencoder_, X)  # the module itself: the reference algebra
        return scored_difference_matrix(fold_batchnorm(self.autoencoder_), INFERENCE_DTYPES[self.inference_dtype], X)

    def _fit_nap(self, X: np.ndarray, X_val: np.ndarray | None) -> None:
        """NAP statistics of training rows X; "auto" shrinkage chosen on the validation rows X_val (when None,
        e.g. refit_nap without them, the shrinkage fitted before is kept)."""
        d = self._differences(X)
        self.nap_precision_ = self.inference_dtype
        stats = fit_nap(d, rtol=self.nap_rtol, n_components=self.nap_components)
        if self.nap_shrinkage != "auto":
            self.nap_shrinkage_, self.nap_held_out_ratio_ = float(self.nap_shrinkage), None
        elif X_val is not None:
            self.nap_shrinkage_, self.nap_held_out_ratio_ = choose_shrinkage(stats, d, self._differences(X_val),
                                                                             seed=self.seed)
        self._set_nap(stats.with_shrinkage(self.nap_shrinkage_))

    def _fit_threshold(self, X_val: np.ndarray) -> None:
        self.validation_scores_ = self.score_samples(X_val)
        self.threshold_ = float(np.quantile(self.validation_scores_, self.threshold_quantile))
        source = f"quantile {self.threshold_quantile} of validation {self.score}"
        if self.inference_dtype != "float32":
            source += f" ({self.inference_dtype})"
        self.threshold_history_.append(threshold_entry(self.threshold_, source))

    def refit_nap(self, X: Any, X_val: Any | None = None) -> "NAPDetector":
        """Refit the NAP statistics on training rows X with the current inference_dtype's forward pass.

        With X_val also the threshold (``threshold_quantile`` of its scores; the previous
        one stays in threshold_history_). The autoencoder is unchanged. Use it after
        ``set_inference_dtype`` when the training rows are at hand: it is what ``fit``
        with that precision would have computed.
        """
        self._check_fitted()
        X_val = None if X_val is None else as_matrix(X_val, "X_val", self.n_features_in_)
        self._fit_nap(as_matrix(X, n_features=self.n_features_in_), X_val)
        if X_val is not None:
            self._fit_threshold(X_val)
        return self

    def _train(self, model: Autoencoder, X: np.ndarray, X_val: np.ndarray, rng: np.random.Generator) -> None:
        optimizer = torch.optim.Adam(model.parameters(), lr=self.lr)
        train = torch.from_numpy(X)
        val = torch.from_numpy(X_val)
        n_batches = math.ceil(len(X) / min(self.batch_size, len(X)))
        exact = self.batchnorm_stats == "exact"
        best_loss, best_state, waited = math.inf, copy.deepcopy(model.state_dict()), 0
        self.train_loss_, self.val_loss_, self.best_epoch_ = [], [], 0
        if exact:  # the initial network, with exact statistics, is the first candidate
            recalibrate_batchnorm(model, train)
            best_loss, self.best_epoch_ = _mean_loss(model, val), -1
            best_state = copy.deepcopy(model.state_dict())
        progress = _progress(self.verbose, self.max_epochs)
        with progress:
            task = progress.add_task("training autoencoder", total=self.max_epochs)
            for epoch in range(self.max_epochs):
                model.train()
                total, seen = 0.0, 0
                # Near-equal batches: never a 1-row batch, which BatchNorm cannot train on.
                for index in np.array_split(rng.permutation(len(X)), n_batches):
                    batch = train[torch.from_numpy(index)]
                    loss = (model(batch) - batch).square().sum()
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                    total += float(loss.detach())
                    seen += len(index)
                self.train_loss_.append(total / seen)
                if exact:
                    recalibrate_batchnorm(model, train)
                val_loss = _mean_loss(model, val)
                self.val_loss_.append(val_loss)
                progress.update(task, advance=1, description=f"epoch {epoch + 1}: val loss {val_loss:.4g}")
                if val_loss < best_loss:
                    best_loss, best_state, waited, self.best_epoch_ = val_loss, copy.deepcopy(model.state_dict()), 0, epoch
                else:
                    waited += 1
                    if waited >= self.patience:
                        break
        self.n_epochs_ = len(self.train_loss_)
        model.load_state_dict(best_state)

    def _set_nap(self, stats: NAPStatistics, packed: np.ndarray | None = None, bounds: list[int] | None = None) -> None:
        self.nap_ = stats
        dim = stats.mean.shape[0]
        if packed is None:
            bounds = block_bounds(len(stats.singular_values))
            # Rounded to float32 once: the saved file then rebuilds the very same scorer.
            packed = pack_factor(whitening_factor(stats), bounds).astype(np.float32)
        self.nap_factor_, self.nap_bounds_ = packed, list(bounds)
        blocks = [b.astype(np.float64) for b in unpack_factor(packed, self.nap_bounds_, dim)]
        self._blocks = blocks
        self._build_scorer()

    def _build_scorer(self) -> None:
        self._check_inference_dtype()  # also for a model file naming a precision this version lacks
        dtype = INFERENCE_DTYPES[self.inference_dtype]
        self._scorer = FusedScorer(fold_batchnorm(self.autoencoder_), self.nap_.mean, self._blocks, self.nap_bounds_, dtype,
                                   components=self.nap_.components)

    def set_inference_dtype(self, name: str) -> None:
        """Switch a fitted detector between exact float32 and the opt-in bfloat16 / float16 / int8 scoring.

        The NAP statistics and threshold stay those of ``nap_precision_``: a model
        fitted at float32 and switched to int8 lost 0.12-0.20 AUROC on the real
        tables; ``refit_nap`` (or training with this inference_dtype) avoids that.
        """
        self._check_fitted()
        previous, self.inference_dtype = self.inference_dtype, name
        try:
            self._check_inference_dtype()
        except ModelError:
            self.inference_dtype = previous
            raise
        self._build_scorer()

    def _check_fitted(self) -> None:
        if not hasattr(self, "_scorer"):
            raise ModelError("model: this detector is not fitted; call fit(...) or load a saved model first")

    def score_samples(self, X: Any, kind: str | None = None) -> np.ndarray:
        """Anomaly scores of each row.

        Parameters
        ----------
        X : array of shape (n, d)
        kind : {"nap", "sap", "recon"}, optional
            Default: the ``score`` parameter.

        Returns
        -------
        scores : float64 array of shape (n,)
            Higher = more anomalous (more likely a slip); not bounded.
        """
        self._check_fitted()
        kind = self.score if kind is None else kind
        if kind not in SCORE_KINDS:
            raise ModelError(f"model input: score kind {kind!r} is not one of {SCORE_KINDS}")
        X = as_matrix(X, n_features=self.n_features_in_)
        out = np.empty(len(X), dtype=np.float64)
        with torch.inference_mode():
            for start in range(0, len(X), SCORE_BATCH):
                batch = torch.from_numpy(X[start : start + SCORE_BATCH])
                out[start : start + len(batch)] = self._scorer.score(batch, kind).numpy()
        return out

    def predict(self, X: Any) -> np.ndarray:
        """1 where the score exceeds ``threshold_`` (a slip), else 0: int8 array of shape (n,)."""
        return (self.score_samples(X) > self.threshold_).astype(np.int8)

    def set_threshold(self, value: float, source: str = "manual") -> None:
        """Replace threshold_, keeping the previous ones in threshold_history_."""
        self._check_fitted()
        entry = threshold_entry(value, source)
        self.threshold_ = entry["value"]
        self.threshold_history_.append(entry)

    # -- persistence ----------------------------------------------------------
    def _state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        self._check_fitted()
        header = {
            "params": self.get_params(),
            "n_features_in": self.n_features_in_,
            "threshold": self.threshold_,
            "threshold_history": self.threshold_history_,
            "training": {
                "n_epochs": self.n_epochs_, "best_epoch": self.best_epoch_, "train_loss": self.train_loss_,
                "val_loss": self.val_loss_, "n_train": self.n_train_, "n_val": self.n_val_, "seed": self.seed,
                "seconds": self.training_seconds_,
            },
            "nap": {"n_samples": self.nap_.n_samples, "n_dropped": self.nap_.n_dropped, "bounds": self.nap_bounds_,
                    "shrinkage": self.nap_shrinkage_, "held_out_ratio": self.nap_held_out_ratio_,
                    "precision": self.nap_precision_, "kernel": KERNELS.get(self.nap_precision_)},
        }
        tensors = {f"ae.{k}": v.detach().numpy() for k, v in self.autoencoder_.state_dict().items()}
        tensors.update({
            "nap.mean": self.nap_.mean,
            "nap.singular_values": self.nap_.singular_values,
            "nap.components": self.nap_.components.astype(np.float32),
            "nap.factor": self.nap_factor_,
            "validation_scores": self.validation_scores_,
        })
        return header, tensors

    @classmethod
    def _restore(cls, header: dict[str, Any], tensors: dict[str, np.ndarray], prefix: str = "") -> "NAPDetector":
        params = dict(header["params"])
        params.setdefault("nap_shrinkage", 0.0)  # files before it were fitted with the paper's NAP
        det = cls(**params)
        det.n_features_in_ = int(header["n_features_in"])
        model = det._autoencoder(det.n_features_in_)
        ae_state = {k[len(prefix) + 3 :]: torch.from_numpy(v.copy()) for k, v in tensors.items() if k.startswith(prefix + "ae.")}
        model.load_state_dict(ae_state)
        det.autoencoder_ = model.eval()
        training = header["training"]
        det.n_epochs_, det.best_epoch_ = training["n_epochs"], training["best_epoch"]
        det.train_loss_, det.val_loss_ = list(training["train_loss"]), list(training["val_loss"])
        det.n_train_, det.n_val_, det.training_seconds_ = training["n_train"], training["n_val"], training["seconds"]
        nap = header["nap"]
        stats = NAPStatistics(
            mean=tensors[prefix + "nap.mean"],
            singular_values=tensors[prefix + "nap.singular_values"],
            components=tensors[prefix + "nap.components"].astype(np.float64),
            n_samples=int(nap["n_samples"]),
            n_dropped=int(nap["n_dropped"]),
            shrinkage=float(nap.get("shrinkage", 0.0)),  # files before it: the paper's NAP
        )
        det.nap_shrinkage_, det.nap_held_out_ratio_ = stats.shrinkage, nap.get("held_out_ratio")
        det.nap_precision_ = str(nap.get("precision", "float32"))  # files before it: float32 statistics
        if det.nap_precision_ in KERNELS and nap.get("kernel") != KERNELS[det.nap_precision_]:
            raise ModelError(
                f"its NAP statistics were fitted on {det.nap_precision_} scores of an earlier slipviz "
                f"({nap.get('kernel') or 'another kernel'}), which this version computes differently; retrain the model "
                f"(`slipviz train ... --precision {det.nap_precision_}`)"
            )
        det._set_nap(stats, tensors[prefix + "nap.factor"], nap["bounds"])
        det.validation_scores_ = tensors[prefix + "validation_scores"]
        det.threshold_ = float(header["threshold"])
        det.threshold_history_ = list(header["threshold_history"])
        return det

    def save(self, path: Path | str) -> None:
        """Atomically write one safetensors file (no pickle)."""
        header, tensors = self._state()
        write_model_file(path, type(self).__name__, header, tensors)

    @classmethod
    def _from_file(cls, path: Path | str, header: dict[str, Any], tensors: dict[str, np.ndarray]) -> "NAPDetector":
        with model_file_errors(path):
            return cls._restore(header, tensors)

    @classmethod
    def load(cls, path: Path | str) -> "NAPDetector":
        header, tensors = read_model_file(path, expected_class=cls.__name__)
        return cls._from_file(path, header, tensors)


def _mean_loss(model: Autoencoder, X: torch.Tensor) -> float:
    """Per-sample summed squared error in eval mode."""
    model.eval()
    total = 0.0
    with torch.inference_mode():
        for start in range(0, len(X), SCORE_BATCH):
            batch = X[start : start + SCORE_BATCH]
            total += float((model(batch) - batch).square().sum())
    return total / len(X)


class _NoProgress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, *args, **kwargs):
        return 0

    def update(self, *args, **kwargs):
        pass


def _progress(verbose: bool, total: int):
    if not verbose:
        return _NoProgress()
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    # on stderr, as every progress bar of the CLI: stdout carries the results (`slipviz demo > summary.txt`)
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    console=Console(stderr=True))
