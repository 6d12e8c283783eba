"""SlipDetector: feature dict -> min-max scaling -> integration network -> NAPDetector."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .detector import NAPDetector
from .errors import ModelError
from .integration import MFCC_WIDTHS, PAPER_MODALITIES, IntegrationNetwork, input_shape
from .io import read_model_file, write_model_file

#: Modalities scaled by min-max statistics of the training features (images come in [0, 1]).
SCALED_MODALITIES: tuple[str, ...] = ("ft", "mic")


class SlipDetector:
    """The paper's multimodal slip detector on feature dicts.

    ``features`` maps modality names to float arrays with one row per 10 Hz
    sample: "hand_rgb"/"head_rgb" (n,3,32,32) and "head_depth" (n,1,32,32) in
    [0, 1] (uint8 is divided by 255), "ft" (n,1) weight or (n,6) wrench,
    "mic" (n,13) MFCC. Other keys are ignored. ``detector_params`` go to
    NAPDetector (seed is shared with the integration network).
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
        self.detector_params = dict(detector_params)

    def get_params(self) -> dict[str, Any]:
        return {"modalities": list(self.modalities), "ft_mode": self.ft_mode, "seed": self.seed, **self.detector_params}

    # -- inputs ---------------------------------------------------------------
    def _arrays(self, features: Mapping[str, Any], name: str) -> dict[str, np.ndarray]:
        if not isinstance(features, Mapping):
            raise ModelError(f"model input: {name} must be a dict of modality arrays, got {type(features).__name__}")
        arrays: dict[str, np.ndarray] = {}
        n_rows = None
        for modality in self.integration_.modalities:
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

    def _expected_shape(self, modality: str) -> tuple[int, ...]:
        if modality == "mic" and hasattr(self, "feature_shapes_"):
            return tuple(self.feature_shapes_["mic"])
        return input_shape(modality, self.ft_mode)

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
        """Fit on normal rows; ``val_features`` (normal too) drive early stopping and the threshold.

        ``context`` records the split the rows came from (protocol, seed,
        condition) as ``training_context_``, so `slipviz threshold` can rebuild it.
        """
        self.training_context_ = dict(context or {})
        try:
            self.integration_ = IntegrationNetwork(self.modalities, self.ft_mode, self.seed)
        except ValueError as exc:
            raise ModelError(f"model settings: {exc}") from None
        if "mic" in self.integration_.modalities and "mic" in features:
            width = np.shape(features["mic"])[1:]
            if len(width) != 1 or width[0] not in MFCC_WIDTHS:
                raise ModelError(f"model input: features['mic'] has {width} MFCC values per row, expected 9..26 (13 in the paper)")
            self.feature_shapes_ = {"mic": width}
        arrays = self._arrays(features, "features")
        self.scaler_min_, self.scaler_range_ = {}, {}
        for modality in SCALED_MODALITIES:
            if modality in arrays:
                low, high = arrays[modality].min(axis=0), arrays[modality].max(axis=0)
                span = high - low
                self.scaler_min_[modality] = low.astype(np.float32)
                self.scaler_range_[modality] = np.where(span > 0, span, 1.0).astype(np.float32)  # constant column -> 0
        X = self.integration_.transform(self._scaled(arrays))
        X_val = None if val_features is None else self.transform(val_features, "val_features")
        self.n_features_in_ = X.shape[1]
        self.detector_ = NAPDetector(seed=self.seed, **self.detector_params)
        self.detector_.fit(X, X_val)
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "integration_") or not hasattr(self, "scaler_min_"):
            raise ModelError("model: this slip detector is not fitted; call fit(...) or SlipDetector.load(path)")

    def transform(self, features: Mapping[str, Any], name: str = "features") -> np.ndarray:
        """Integrated float32 (n, D) rows, the autoencoder's input."""
        self._check_fitted()
        return self.integration_.transform(self._scaled(self._arrays(features, name)))

    def score_samples(self, features: Mapping[str, Any], kind: str | None = None) -> np.ndarray:
        return self.detector_.score_samples(self.transform(features), kind)

    def predict(self, features: Mapping[str, Any]) -> np.ndarray:
        return self.detector_.predict(self.transform(features))

    @property
    def threshold_(self) -> float:
        return self.detector_.threshold_

    @property
    def threshold_history_(self) -> list[dict[str, Any]]:
        return self.detector_.threshold_history_

    def set_inference_dtype(self, name: str) -> None:
        """"float32" (exact, default) or "bfloat16" (opt-in approximation, faster in large batches)."""
        self._check_fitted()
        self.detector_.set_inference_dtype(name)
        self.detector_params["inference_dtype"] = name

    def set_threshold(self, value: float, source: str = "manual") -> None:
        self._check_fitted()
        self.detector_.set_threshold(value, source)

    # -- persistence ------------------------------------------------------------
    def save(self, path: Path | str) -> None:
        """Atomically write one safetensors file holding every weight and statistic."""
        self._check_fitted()
        det_header, det_tensors = self.detector_._state()
        header = {
            "params": self.get_params(),
            "modalities": list(self.integration_.modalities),
            "feature_shapes": {k: list(v) for k, v in getattr(self, "feature_shapes_", {}).items()},
            "n_features_in": self.n_features_in_,
            "threshold": self.detector_.threshold_,
            "detector": det_header,
            "training_context": self.training_context_,
        }
        tensors = {f"detector.{k}": v for k, v in det_tensors.items()}
        tensors.update({f"integration.{k}": v.numpy() for k, v in self.integration_.state_dict().items()})
        for modality in self.scaler_min_:
            tensors[f"scaler.{modality}.min"] = self.scaler_min_[modality]
            tensors[f"scaler.{modality}.range"] = self.scaler_range_[modality]
        write_model_file(path, type(self).__name__, header, tensors)

    @classmethod
    def _from_file(cls, path: Path | str, header: dict[str, Any], tensors: dict[str, np.ndarray]) -> "SlipDetector":
        import torch

        try:
            model = cls(**header["params"])
            model.integration_ = IntegrationNetwork(model.modalities, model.ft_mode, model.seed)
            model.integration_.load_state_dict(
                {k[len("integration."):]: torch.from_numpy(v.copy()) for k, v in tensors.items() if k.startswith("integration.")}
            )
            if header.get("feature_shapes"):
                model.feature_shapes_ = {k: tuple(v) for k, v in header["feature_shapes"].items()}
            model.scaler_min_ = {m: tensors[f"scaler.{m}.min"] for m in SCALED_MODALITIES if f"scaler.{m}.min" in tensors}
            model.scaler_range_ = {m: tensors[f"scaler.{m}.range"] for m in model.scaler_min_}
            model.n_features_in_ = int(header["n_features_in"])
            model.training_context_ = dict(header.get("training_context") or {})
            model.detector_ = NAPDetector._restore(header["detector"], tensors, prefix="detector.")
        except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError, OverflowError, RecursionError) as exc:
            raise ModelError(f"{path}: model file is incomplete or inconsistent ({exc.__class__.__name__}); retrain it") from None
        return model

    @classmethod
    def load(cls, path: Path | str) -> "SlipDetector":
        header, tensors = read_model_file(path, expected_class=cls.__name__)
        return cls._from_file(path, header, tensors)
