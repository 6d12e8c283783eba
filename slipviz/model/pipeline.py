"""SlipDetector: feature dict -> min-max scaling -> integration network -> NAPDetector."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from slipviz.errors import SlipvizError
from slipviz.features.modalities import FT_MODES, MODALITIES, PAPER_MODALITIES, modality, ordered

from .detector import NAPDetector
from .errors import ModelError
from .integration import IntegrationNetwork
from .base import Detector
from .io import model_file_errors, read_model_file, write_model_file


def integration_network(
    modalities: Sequence[str], ft_mode: str = "weight", seed: int = 0,
    feature_shapes: Mapping[str, Sequence[int]] | None = None,
) -> IntegrationNetwork:
    """The seeded integration network of a modality subset, its branches taken from the modality table."""
    try:
        names = ordered(modalities)
    except SlipvizError as exc:
        raise ModelError(f"model settings: {exc}") from None
    if not names or len(names) != len(tuple(modalities)):
        raise ModelError(f"model settings: modalities must be a non-empty set of distinct names, got {tuple(modalities)}")
    if ft_mode not in FT_MODES:
        raise ModelError(f"model settings: ft_mode must be one of {FT_MODES}, got {ft_mode!r}")
    shapes = feature_shapes or {}
    branches = [modality(m).branch(ft_mode, tuple(shapes[m]) if m in shapes else None) for m in names]
    return IntegrationNetwork(branches, seed)


def _detector_param_names() -> tuple[str, ...]:
    return tuple(NAPDetector._get_param_names())


class SlipDetector(Detector):
    """The paper's multimodal slip detector on feature dicts: min-max scaling, integration network, NAPDetector.

    Parameters
    ----------
    modalities : sequence of str
        Modality names of the modality table (slipviz.features.modalities);
        the paper's four by default. They are integrated in the table's order.
    ft_mode : {"weight", "wrench"}
        F/T as the authors' weight scalar or the 6-axis wrench.
    seed : int
        Seeds the integration network and the NAPDetector.
    **detector_params
        NAPDetector parameters (bottleneck, batch_size, max_epochs, ...).
        ``get_params`` lists them all, ``set_params`` sets them, so
        ``sklearn.base.clone`` makes an unfitted copy.

    Notes
    -----
    ``features`` maps modality names to arrays with one row per 10 Hz sample,
    each of its spec's ``row_shape``: images in [0, 1] (uint8 is divided by
    255), the rest raw and min-max scaled here on the training rows. Other keys
    are ignored. Scores: higher = more likely a slip.
    """

    def __init__(
        self,
        modalities: Sequence[str] = PAPER_MODALITIES,
        ft_mode: str = "weight",
        seed: int = 0,
        **detector_params: Any,
    ):
        self.modalities = tuple(modalities)
        self.ft_mode = ft_mode
        self.seed = seed
        if "seed" in detector_params:
            raise ModelError("model settings: pass seed once, to SlipDetector")
        unknown = sorted(set(detector_params) - set(_detector_param_names()))
        if unknown:
            raise ModelError(f"model settings: unknown parameter(s) {unknown}; see NAPDetector's parameters")
        self.detector_params = dict(detector_params)

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """Every parameter: modalities, ft_mode, seed and the NAPDetector's (defaults filled in)."""
        defaults = NAPDetector().get_params()
        params = {"modalities": self.modalities, "ft_mode": self.ft_mode, "seed": self.seed}
        params.update({k: self.detector_params.get(k, v) for k, v in defaults.items() if k != "seed"})
        return params

    def set_params(self, **params: Any) -> "SlipDetector":
        """Set parameters by name (scikit-learn semantics); unknown names raise ModelError."""
        for name, value in params.items():
            if name == "modalities":
                self.modalities = tuple(value)
            elif name in ("ft_mode", "seed"):
                setattr(self, name, value)
            elif name in _detector_param_names():
                self.detector_params[name] = value
            else:
                raise ModelError(f"model settings: unknown parameter {name!r}")
        return self

    def __repr__(self) -> str:
        changed = {k: v for k, v in self.detector_params.items()}
        extra = "".join(f", {k}={v!r}" for k, v in changed.items())
        return f"SlipDetector(modalities={self.modalities!r}, ft_mode={self.ft_mode!r}, seed={self.seed!r}{extra})"

    # -- inputs ---------------------------------------------------------------
    def _arrays(self, features: Mapping[str, Any], name: str, modalities: Sequence[str] | None = None) -> dict[str, np.ndarray]:
        if not isinstance(features, Mapping):
            raise ModelError(f"model input: {name} must be a dict of modality arrays, got {type(features).__name__}")
        arrays: dict[str, np.ndarray] = {}
        n_rows = None
        for modality in self.integration_.modalities if modalities is None else modalities:
            if modality not in features:
                raise ModelError(
                    f"model input: {name} has no {modality!r} (keys: {sorted(features)}); "
                    f"compute it or fit with modalities without it"
                )
            raw = np.asarray(features[modality])
            array = raw.astype(np.float32) / 255.0 if raw.dtype == np.uint8 else np.asarray(raw, dtype=np.float32)
            expected = self._expected_shape(modality)
            if array.ndim >= 1 and array.shape[1:] != expected:
                shown = f"(n, {', '.join(map(str, expected))})"
                raise ModelError(f"model input: {name}[{modality!r}] has shape {array.shape}, expected {shown}; check the feature extraction")
            if n_rows is not None and len(array) != n_rows:
                raise ModelError(f"model input: {name} modalities have different row counts ({n_rows} vs {len(array)} in {modality!r})")
            if not np.isfinite(array).all():
                raise ModelError(f"model input: {name}[{modality!r}] contains NaN or infinite values; clean or drop those rows")
            n_rows = len(array)
            arrays[modality] = array
        if not n_rows:
            raise ModelError(f"model input: {name} has no rows")
        return arrays

    def _expected_shape(self, name: str) -> tuple[int, ...]:
        fitted = self.feature_shapes_
        if name in fitted:
            return tuple(fitted[name])
        return modality(name).row_shape(self.ft_mode)

    def _scaled(self, arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {}
        for modality, array in arrays.items():
            if modality in self.scaler_min_:
                array = (array - self.scaler_min_[modality]) / self.scaler_range_[modality]
            # Clip: inference data may leave the training range; images may be slightly off too.
            out[modality] = np.clip(array, 0.0, 1.0, dtype=np.float32)
        return out

    # -- estimator ------------------------------------------------------------
    def fit(
        self,
        features: Mapping[str, Any],
        val_features: Mapping[str, Any] | None = None,
        *,
        context: Mapping[str, Any] | None = None,
    ) -> "SlipDetector":
        """Fit on normal rows.

        Parameters
        ----------
        features : dict of str -> array
            Normal training rows of every modality in ``modalities``.
        val_features : dict of str -> array, optional
            Normal validation rows: early stopping and the threshold.
        context : dict, optional
            The split the rows came from (protocol, seed, condition), kept as
            ``training_context_`` so `slipviz threshold` can rebuild it.

        Returns
        -------
        self
        """
        self.training_context_ = dict(context or {})
        self._reset_alarm_policy()
        shapes: dict[str, tuple[int, ...]] = {}
        for name in self.modalities:
            spec = MODALITIES.get(name) if name in features else None
            if spec is not None and spec.flexible_width is not None:
                width = np.shape(features[name])[1:]
                if len(width) != 1 or width[0] not in spec.flexible_width:
                    allowed = spec.flexible_width
                    raise ModelError(
                        f"model input: features[{name!r}] has {width} values per row, "
                        f"expected {allowed.start}..{allowed.stop - 1} ({spec.row_shape()[0]} in the paper)"
                    )
                shapes[name] = width
        self.integration_ = integration_network(self.modalities, self.ft_mode, self.seed, shapes)
        if shapes:
            self.feature_shapes_ = shapes
        arrays = self._arrays(features, "features")
        self.scaler_min_, self.scaler_range_ = {}, {}
        for name, array in arrays.items():
            if modality(name).scaling == "minmax":
                low, high = array.min(axis=0), array.max(axis=0)
                span = high - low
                self.scaler_min_[name] = low.astype(np.float32)
                self.scaler_range_[name] = np.where(span > 0, span, 1.0).astype(np.float32)  # constant column -> 0
        X = self.integration_.transform(self._scaled(arrays))
        X_val = None if val_features is None else self.transform(val_features, "val_features")
        self.n_features_in_ = X.shape[1]
        self.detector_ = NAPDetector(seed=self.seed, **self.detector_params)
        self.detector_.fit(X, X_val)
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "integration_") or not hasattr(self, "scaler_min_"):
            raise ModelError("model: this slip detector is not fitted; call fit(...) or SlipDetector.load(path)")

    def transform(self, features: Mapping[str, Any], name: str = "features",
                  integrated: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Integrated float32 (n, D) rows, the autoencoder's input.

        `integrated`: some modalities' blocks already computed by `integrated_block` (the online detector
        integrates a camera frame once it has arrived, before the tick that takes it); those modalities'
        raw rows in `features` are then not needed.
        """
        self._check_fitted()
        given = dict(integrated or {})
        rest = [m for m in self.integration_.modalities if m not in given]
        arrays = self._arrays(features, name, rest) if rest else {}
        n_rows = len(next(iter(arrays.values()))) if arrays else len(next(iter(given.values())))
        for m, block in given.items():
            width = self.integration_.block_width(m)
            if np.shape(block) != (n_rows, width):
                raise ModelError(f"model input: the integrated block of {m!r} has shape {np.shape(block)}, "
                                 f"expected ({n_rows}, {width}): one row of its branch per row of the others")
        return self.integration_.transform(self._scaled(arrays), given=given)

    def integrated_block(self, modality_name: str, rows: Any) -> np.ndarray:
        """float32 (n, width): one modality's block of `transform`'s rows (validated, scaled, its branch run)."""
        import torch

        self._check_fitted()
        scaled = self._scaled(self._arrays({modality_name: rows}, "features", (modality_name,)))
        with torch.inference_mode():
            return self.integration_.branch_output(modality_name, torch.from_numpy(scaled[modality_name])).numpy()

    @property
    def image_modalities_(self) -> tuple[str, ...]:
        """The modalities whose block costs a conv network per row (camera frames): worth integrating ahead."""
        self._check_fitted()
        return self.integration_.image_modalities

    def score_samples(self, features: Mapping[str, Any], kind: str | None = None, *,
                      integrated: Mapping[str, np.ndarray] | None = None, trial_id: Any | None = None) -> np.ndarray:
        """Anomaly score of each row: float64 (n,), higher = more likely a slip (kind: "nap", "sap" or "recon").

        `integrated`: blocks of some modalities already integrated (see `transform`). `trial_id` is taken as
        every FrameDetector takes it and not needed: a frame's score has no history (a context-lag fused
        model's has)."""
        return self.detector_.score_samples(self.transform(features, integrated=integrated), kind)

    def predict(self, features: Mapping[str, Any], *, trial_id: Any | None = None) -> np.ndarray:
        """1 where the score exceeds ``threshold_`` (a slip), else 0: int8 (n,); a frame's score has no history."""
        return self.detector_.predict(self.transform(features))

    @property
    def threshold_(self) -> float:
        return self.detector_.threshold_

    @property
    def threshold_history_(self) -> list[dict[str, Any]]:
        return self.detector_.threshold_history_

    @property
    def inference_dtypes(self) -> tuple[str, ...]:
        from .nap import INFERENCE_DTYPES

        return tuple(INFERENCE_DTYPES)

    def set_inference_dtype(self, name: str) -> None:
        """"float32" (exact, default), "bfloat16" (opt-in approximation, faster in large batches),
        "float16" or "int8" (opt-in approximations, weight-only: faster at batch 1)."""
        self._check_fitted()
        self.detector_.set_inference_dtype(name)
        self.detector_params["inference_dtype"] = name

    @property
    def nap_precision_(self) -> str:
        """The precision whose forward pass gave the NAP statistics (NAPDetector.nap_precision_)."""
        return self.detector_.nap_precision_

    def refit_nap(self, features: Mapping[str, Any], val_features: Mapping[str, Any] | None = None) -> "SlipDetector":
        """NAP statistics (and with ``val_features`` the threshold) refitted at the current precision; see NAPDetector.refit_nap."""
        self._check_fitted()
        X_val = None if val_features is None else self.transform(val_features, "val_features")
        self.detector_.refit_nap(self.transform(features), X_val)
        return self

    def set_threshold(self, value: float, source: str = "manual") -> None:
        self._check_fitted()
        self.detector_.set_threshold(value, source)

    # -- persistence ------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        """Atomically write one safetensors file holding every weight and statistic."""
        header, tensors = self._state()
        write_model_file(path, type(self).__name__, header, tensors)

    def side_scores(self, features: Mapping[str, Any], trial_id: Any | None = None) -> dict[str, np.ndarray]:
        """SAP and reconstruction error beside the NAP (`slipviz score`'s columns)."""
        return {kind: self.score_samples(features, kind=kind) for kind in ("sap", "recon")}

    def _state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(header, tensors) of the fitted pipeline; a FusedDetector stores its members' under a prefix."""
        self._check_fitted()
        det_header, det_tensors = self.detector_._state()
        header = {
            "params": self.get_params(),
            "modalities": list(self.integration_.modalities),
            "feature_shapes": {k: list(v) for k, v in self.feature_shapes_.items()},
            "n_features_in": self.n_features_in_,
            "threshold": self.detector_.threshold_,
            "detector": det_header,
            "training_context": self.training_context_,
            "alarm_policy": self._alarm_policy_header(),
        }
        tensors = {f"detector.{k}": v for k, v in det_tensors.items()}
        tensors.update({f"integration.{k}": v.numpy() for k, v in self.integration_.state_dict().items()})
        for modality in self.scaler_min_:
            tensors[f"scaler.{modality}.min"] = self.scaler_min_[modality]
            tensors[f"scaler.{modality}.range"] = self.scaler_range_[modality]
        return header, tensors

    @classmethod
    def _restore(cls, header: dict[str, Any], tensors: dict[str, np.ndarray], prefix: str = "") -> "SlipDetector":
        """The pipeline `_state` wrote, its tensors named ``prefix + name``; KeyError / ValueError / ... when inconsistent."""
        import torch

        model = cls(**header["params"])
        shapes = {k: tuple(v) for k, v in (header.get("feature_shapes") or {}).items()}
        model.integration_ = integration_network(model.modalities, model.ft_mode, model.seed, shapes)
        start = prefix + "integration."
        model.integration_.load_state_dict(
            {k[len(start):]: torch.from_numpy(v.copy()) for k, v in tensors.items() if k.startswith(start)}
        )
        if header.get("feature_shapes"):
            model.feature_shapes_ = {k: tuple(v) for k, v in header["feature_shapes"].items()}
        model.scaler_min_ = {m: tensors[f"{prefix}scaler.{m}.min"] for m in model.modalities if f"{prefix}scaler.{m}.min" in tensors}
        model.scaler_range_ = {m: tensors[f"{prefix}scaler.{m}.range"] for m in model.scaler_min_}
        model.n_features_in_ = int(header["n_features_in"])
        model.training_context_ = dict(header.get("training_context") or {})
        model._restore_alarm_policy(header.get("alarm_policy"))
        model.detector_ = NAPDetector._restore(header["detector"], tensors, prefix=prefix + "detector.")
        return model

    @classmethod
    def _from_file(cls, path: Path | str, header: dict[str, Any], tensors: dict[str, np.ndarray]) -> "SlipDetector":
        with model_file_errors(path):
            return cls._restore(header, tensors)

    @classmethod
    def load(cls, path: Path | str) -> "SlipDetector":
        header, tensors = read_model_file(path, expected_class=cls.__name__)
        return cls._from_file(path, header, tensors)
