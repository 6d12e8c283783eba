"""The detector contract every caller is typed against, and the one way to load a model file.

Anything that scores 10 Hz feature dicts (view, replay, score, threshold,
evaluate) takes a :class:`FrameDetector`; :func:`load_model` is the only
loader the library calls, so a new detector class is registered here once.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .detector import NAPDetector
from .errors import ModelError
from .fusion import FusedDetector
from .io import read_model_file
from .learned import LearnedDetector
from .pipeline import SlipDetector


@runtime_checkable
class FrameDetector(Protocol):
    """A slip detector on feature dicts: modality name -> array with one row per 10 Hz tick.

    Scores are anomaly scores: higher = more likely a slip; ``predict`` is 1 where
    the score exceeds ``threshold_``. ``training_context_`` (protocol, seed,
    condition of the split it was fitted on) is set by ``fit``.
    """

    modalities: tuple[str, ...]
    ft_mode: str

    @property
    def threshold_(self) -> float: ...

    @property
    def threshold_history_(self) -> list[dict[str, Any]]: ...

    training_context_: dict[str, Any]

    def fit(self, features: Mapping[str, Any], val_features: Mapping[str, Any] | None = None, *,
            context: Mapping[str, Any] | None = None) -> "FrameDetector": ...

    def score_samples(self, features: Mapping[str, Any], kind: str | None = None) -> np.ndarray: ...

    def predict(self, features: Mapping[str, Any]) -> np.ndarray: ...

    def set_threshold(self, value: float, source: str = "manual") -> None: ...

    def save(self, path: Path | str) -> None: ...


#: class name in a model file's header -> the class that reads it
MODEL_CLASSES: dict[str, type] = {"NAPDetector": NAPDetector, "SlipDetector": SlipDetector, "FusedDetector": FusedDetector,
                                  "LearnedDetector": LearnedDetector}


def load_model(path: Path | str, expect: type | None = FrameDetector):
    """The model a slipviz file holds (a FrameDetector unless ``expect`` says otherwise).

    ``expect=None`` accepts any registered class (a bare NAPDetector on (n, d)
    arrays too); otherwise a file holding something else is a one-line ModelError.
    """
    header, tensors = read_model_file(path)
    cls = MODEL_CLASSES.get(header.get("class"))
    if cls is None:
        raise ModelError(f"{path}: unknown model class {header.get('class')!r}; upgrade slipviz or retrain the model")
    model = cls._from_file(path, header, tensors)
    if expect is not None and not isinstance(model, expect):
        raise ModelError(
            f"{path}: holds a {header.get('class')}, which does not score feature dicts; "
            "pass a model written by `slipviz train`"
        )
    return model
