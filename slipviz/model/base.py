"""What every slipviz detector answers, so callers never probe with getattr / hasattr.

`Detector` gives the FrameDetector contract's optional parts their meaning for
a detector that lacks them: no history (each row scores alone), no members
(one score, one channel), no camera block integrated ahead. A detector that has
them overrides the method; the view, replay, score and threshold code call
them on any detector alike.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .alarming import AlarmPolicyMixin, threshold_entry
from .errors import ModelError


class Detector(AlarmPolicyMixin):
    """The shared base of SlipDetector, FusedDetector and LearnedDetector."""

    #: whether the score is a rule over members (FusedDetector): `member_surprises` and `channel` then say which fired
    has_members: bool = False
    #: the split the model was fitted on (protocol, seed, condition, trial ids per part); set by ``fit``
    training_context_: dict[str, Any] = {}

    def _alarm_scores(self, features: Mapping[str, Any], trial_id: Any | None) -> np.ndarray:
        """AlarmPolicyMixin.alarms' scores: ``trial_id`` feeds whatever has history (windows, a context member)."""
        return self.score_samples(features, trial_id=trial_id)

    def predict(self, features: Mapping[str, Any], *, trial_id: Any | None = None) -> np.ndarray:
        """1 where the score exceeds ``threshold_`` (a slip), else 0: int8 (n,)."""
        return (self.score_samples(features, trial_id=trial_id) > self.threshold_).astype(np.int8)

    def set_threshold(self, value: float, source: str = "manual") -> None:
        """Replace threshold_, keeping the previous ones in threshold_history_."""
        self._check_fitted()
        entry = threshold_entry(value, source)
        self.threshold_ = entry["value"]
        self.threshold_history_.append(entry)

    def history_stream(self) -> Any | None:
        """A fresh per-trial stream for online scoring when a row's score depends on the trial's earlier ticks:
        ``push(rows, integrated=None)`` (modality -> 1-row array, ticks in time order; ``integrated``: this
        tick's `integrated_block` per camera) returns keyword arguments for ``score_samples``. None (the
        default): each row scores alone."""
        return None

    @property
    def image_modalities_(self) -> tuple[str, ...]:
        """Camera modalities whose expensive block the online detector may integrate ahead (`integrated_block`)."""
        return ()

    def integrated_block(self, modality_name: str, rows: Any) -> Any:
        """What the detector computes of a camera's frames alone (one of `image_modalities_`), ahead of the tick
        that uses them; ``score_samples(..., integrated={camera: block})`` takes it as computed."""
        raise ModelError(f"{type(self).__name__} computes nothing of {modality_name!r} ahead (no camera block)")

    @property
    def feature_shapes_(self) -> dict[str, tuple[int, ...]]:
        """Fitted per-row shapes where a modality allows several (the MFCC count); empty when all are the table's."""
        return getattr(self, "_feature_shapes", {})

    @feature_shapes_.setter
    def feature_shapes_(self, value: Mapping[str, tuple[int, ...]]) -> None:
        self._feature_shapes = {k: tuple(v) for k, v in value.items()}

    def member_surprises(self, features: Mapping[str, Any], trial_id: Any | None = None, **history: Any) -> dict[str, np.ndarray]:
        """Each member's calibrated surprise (only a detector with members has them)."""
        raise ModelError(f"{type(self).__name__} has no members; its score is one channel")

    def outside_range(self, features: Mapping[str, Any], trial_id: Any, counted: Any | None = None) -> Any | None:
        """How often these rows leave the range the model's labels were learned on (`learned.OutsideRange`), for
        a detector that learns from labels; None here: the paper's NAP score is itself the novelty measure."""
        return None

    def outside_report(self, outside: np.ndarray, ticks: int) -> Any | None:
        """`outside_range` of ticks counted online by `history_stream()` (``outside_counts()``); None here."""
        return None

    def side_scores(self, features: Mapping[str, Any], trial_id: Any | None = None) -> dict[str, np.ndarray]:
        """Scores worth a column beside the detector's own (`slipviz score`); none by default."""
        return {}

    def channel(self, surprises: Mapping[str, float]) -> str:
        """The member that made one tick's fused score ("model" for a detector without members)."""
        return "model"

    #: the scoring precisions the detector offers (`set_inference_dtype`); float32 alone unless it has more
    inference_dtypes: tuple[str, ...] = ("float32",)
    #: the precision whose scores fitted its statistics, threshold and alarm policy
    nap_precision_: str = "float32"

    def set_inference_dtype(self, name: str) -> None:
        """Score at another precision (only a detector whose `inference_dtypes` offer it)."""
        if name not in self.inference_dtypes:
            raise ModelError(f"a {type(self).__name__} scores in {', '.join(self.inference_dtypes)} only; "
                             "leave --precision out")

    #: what the score is called where it is drawn or printed
    score_name: str = "NAP"

    @property
    def kind_(self) -> str:
        """What `slipviz train --detector` calls this kind of model: "paper", "learned" or "hybrid"."""
        return "paper"
