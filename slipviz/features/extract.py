"""Per-tick features of one recording: the inputs of the integration network.

Every modality the recording has is extracted over the whole 10 Hz grid once
(and cached by the dataset layer), so choosing modality subsets, the F/T form
or new drop labels never decodes a bag again. What each modality caches and
how is its spec's business (features/modalities); this module only iterates
the table.

Scaling is fixed where a spec says so (images to [0, 1]); the others are
min-max scaled by the model on the training split only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from slipviz.errors import RecordingError
from slipviz.features.modalities import REGISTERED
from slipviz.features.sync import DEFAULT_TOLERANCE_NS, grid
from slipviz.recordings.types import Recording, TrialMeta


@dataclass
class TrialFeatures:
    """Features of one trial on its full 10 Hz grid (before labels are applied)."""

    meta: TrialMeta
    ticks_ns: np.ndarray  # int64 (n,)
    #: the cached arrays each modality's spec extracted (e.g. hand_rgb uint8 (n,3,32,32), weight (n,1) grams)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    stale: dict[str, np.ndarray] = field(default_factory=dict)  # modality -> bool (n,)

    @property
    def modalities(self) -> tuple[str, ...]:
        return tuple(spec.name for spec in REGISTERED if spec.available(self.arrays))


def grid_for(recording: Recording, stamp_arrays: list[np.ndarray]) -> np.ndarray:
    """From the latest first stamp of the streams in use to the last stamp of any."""
    used = [s for s in stamp_arrays if len(s)]
    if not used:
        raise RecordingError(recording.path, "no usable sensor stream", "check the topic profile (slipviz inspect)")
    return grid(max(int(s[0]) for s in used), max(int(s[-1]) for s in used))


def extract_trial(recording: Recording, tolerance_ns: int = DEFAULT_TOLERANCE_NS) -> TrialFeatures:
    """All modalities the recording has, on its 10 Hz grid."""
    present = [spec for spec in REGISTERED if spec.present(recording)]
    ticks = grid_for(recording, [s for spec in present if spec.defines_grid for s in spec.grid_stamps(recording)])
    arrays: dict[str, np.ndarray] = {}
    stale: dict[str, np.ndarray] = {}
    for spec in present:
        extracted = spec.extract(recording, ticks, tolerance_ns)
        if extracted is not None:
            arrays.update(extracted[0])
            stale[spec.name] = extracted[1]
    return TrialFeatures(meta=recording.meta, ticks_ns=ticks, arrays=arrays, stale=stale)
