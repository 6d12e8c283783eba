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
from slipviz.features.sync import DEFAULT_TOLERANCE_NS, TICK_NS, grid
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


#: feature bytes one tick can cost (every registered modality's row, and its stale flag), for the memory check
BYTES_PER_TICK = sum(4 * int(np.prod(spec.row_shape(mode))) + 1 for spec in REGISTERED for mode in spec.ft_modes)
#: the most feature memory one trial may take: a longer span than this holds is a broken stamp
MAX_FEATURE_BYTES = 512 * 2**20


def grid_for(recording: Recording, stamp_arrays: list[np.ndarray]) -> np.ndarray:
    """From the latest first stamp of the streams in use to the last stamp of any (bounded: see MAX_FEATURE_BYTES)."""
    used = [s for s in stamp_arrays if len(s)]
    if not used:
        from slipviz.recordings.profile import ROLES

        present = [r for r in ROLES if recording.has(r)]
        needed = ", ".join(dict.fromkeys(spec.role for spec in REGISTERED if spec.defines_grid))
        raise RecordingError(
            recording.path,
            f"no usable sensor stream (it has {', '.join(present) or 'none'}); features need one of the roles {needed}",
            "check the topics with `slipviz inspect` and pass a --profile naming them",
        )
    start, end = max(int(s[0]) for s in used), max(int(s[-1]) for s in used)
    ticks = (end - start) // TICK_NS + 1 if end >= start else 0
    if ticks * BYTES_PER_TICK > MAX_FEATURE_BYTES:
        raise RecordingError(
            recording.path,
            f"the streams' stamps span {(end - start) / 1e9:.0f} s ({ticks} ticks), too long for one trial",
            "a header stamp is probably broken, or the bag holds many trials: check it with `slipviz inspect` or split it",
        )
    return grid(start, end)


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
