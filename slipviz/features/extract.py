"""Per-tick features of one recording: the inputs of the integration network.

Every modality the recording has is extracted over the whole 10 Hz grid once
(and cached by the dataset layer), so choosing modality subsets, the F/T form
or new drop labels never decodes a bag again.

Scaling here is fixed, never fitted: RGB 0..255 -> [0, 1] as in the paper;
depth metres -> [0, 1] over DEPTH_RANGE_M. F/T and MFCC are min-max scaled by
the model on the training split only.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from slipviz.features import mfcc as mfcc_mod
from slipviz.features.sync import DEFAULT_TOLERANCE_NS, TICK_NS, grid, latest_at
from slipviz.errors import RecordingError
from slipviz.recordings.types import Recording, ScalarSeries, TrialMeta

IMAGE_SIZE = 32
#: depth beyond this is clipped: the Xtion sees about 0.8-3.5 m
DEPTH_RANGE_M = 4.0

#: feature modality -> recording role it comes from
MODALITY_ROLES: dict[str, str] = {
    "hand_rgb": "hand_rgb",
    "head_depth": "head_depth",
    "ft": "wrench",
    "mic": "audio",
    "head_rgb": "head_rgb",
}
PAPER_MODALITIES: tuple[str, ...] = ("hand_rgb", "head_depth", "ft", "mic")
ALL_MODALITIES: tuple[str, ...] = tuple(MODALITY_ROLES)


@dataclass
class TrialFeatures:
    """Features of one trial on its full 10 Hz grid (before labels are applied)."""

    meta: TrialMeta
    ticks_ns: np.ndarray  # int64 (n,)
    #: raw per-tick inputs: hand_rgb/head_rgb uint8 (n,3,32,32), head_depth float32 (n,1,32,32) metres,
    #: weight float32 (n,1) grams, wrench float32 (n,6), mic float32 (n,13)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    stale: dict[str, np.ndarray] = field(default_factory=dict)  # modality -> bool (n,)

    @property
    def modalities(self) -> tuple[str, ...]:
        present = set(self.arrays)
        out = [m for m in ("hand_rgb", "head_depth", "mic", "head_rgb") if m in present]
        if "weight" in present:
            out.append("ft")
        return tuple(m for m in ALL_MODALITIES if m in out)


def resize_rgb(image: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """RGB uint8 (h, w, 3) -> channel-first uint8 (3, size, size)."""
    small = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(small.transpose(2, 0, 1))


def resize_depth(depth_m: np.ndarray, size: int = IMAGE_SIZE) -> np.ndarray:
    """Depth metres (h, w), NaN = no return -> (1, size, size) float32 metres, 0 where unknown."""
    clean = np.nan_to_num(depth_m.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
    return cv2.resize(clean, (size, size), interpolation=cv2.INTER_AREA)[None]


def scale_depth(depth_m: np.ndarray) -> np.ndarray:
    return np.clip(depth_m / DEPTH_RANGE_M, 0.0, 1.0).astype(np.float32)


#: feature bytes one tick can cost (two RGB images, a depth image, F/T, MFCC, flags), for the memory check
BYTES_PER_TICK = 2 * 3 * IMAGE_SIZE**2 + 4 * IMAGE_SIZE**2 + 4 * (1 + 6 + 13) + 16
#: the most feature memory one trial may take: a longer span than this holds is a broken stamp
MAX_FEATURE_BYTES = 512 * 2**20


def grid_for(recording: Recording, stamp_arrays: list[np.ndarray]) -> np.ndarray:
    """From the latest first stamp of the streams in use to the last stamp of any."""
    used = [s for s in stamp_arrays if len(s)]
    if not used:
        from slipviz.recordings.types import ROLES

        present = [r for r in ROLES if recording.has(r)]
        raise RecordingError(
            recording.path,
            f"no usable sensor stream (it has {', '.join(present) or 'none'}); features need one of: "
            "hand_rgb, head_rgb, head_depth (Image/CompressedImage), wrench (WrenchStamped), audio (audio_common)",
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


def weight_series(recording: Recording) -> ScalarSeries | None:
    """The weight scalar, from the wrench or (authors' folders) read directly; None when absent."""
    if not recording.has("wrench") and not hasattr(recording, "weight"):
        return None
    try:
        series = recording.weight()
    except (KeyError, RecordingError):
        return None
    return series if len(series.stamps_ns) else None


def _images(recording: Recording, role: str, ticks: np.ndarray, tolerance_ns: int, depth: bool):
    index, stale = latest_at(recording.stamps(role), ticks, tolerance_ns)
    wanted = sorted({int(i) for i in index if i >= 0})
    decoded: dict[int, np.ndarray] = {}
    positions = {stamp: i for i, stamp in enumerate(recording.stamps(role).tolist())}
    for frame in recording.images(role, wanted):
        i = positions.get(int(frame.stamp_ns))
        if i is not None:
            decoded[i] = resize_depth(frame.image) if depth else resize_rgb(frame.image)
    shape = (1, IMAGE_SIZE, IMAGE_SIZE) if depth else (3, IMAGE_SIZE, IMAGE_SIZE)
    out = np.zeros((len(ticks), *shape), np.float32 if depth else np.uint8)
    last = None
    for k, i in enumerate(index):
        frame = decoded.get(int(i)) if i >= 0 else None
        if frame is None:  # undecodable frame: reuse the last good one, flag it
            stale[k] = True
            frame = last
        if frame is not None:
            out[k] = frame
            last = frame
    return out, stale


def extract_trial(recording: Recording, tolerance_ns: int = DEFAULT_TOLERANCE_NS) -> TrialFeatures:
    """All modalities the recording has, on its 10 Hz grid."""
    roles = [r for r in MODALITY_ROLES.values() if recording.has(r)]
    weight = weight_series(recording)  # authors' folders have a weight log and no wrench
    stamps = [recording.stamps(r) for r in roles] + ([weight.stamps_ns] if weight is not None else [])
    ticks = grid_for(recording, stamps)
    arrays: dict[str, np.ndarray] = {}
    stale: dict[str, np.ndarray] = {}
    for modality in ("hand_rgb", "head_rgb"):
        if recording.has(modality):
            arrays[modality], stale[modality] = _images(recording, modality, ticks, tolerance_ns, depth=False)
    if recording.has("head_depth"):
        arrays["head_depth"], stale["head_depth"] = _images(recording, "head_depth", ticks, tolerance_ns, True)
    if weight is not None:
        index, stale["ft"] = latest_at(weight.stamps_ns, ticks, tolerance_ns)
        arrays["weight"] = np.where(index >= 0, weight.values[np.maximum(index, 0)], 0.0)[:, None].astype(
            np.float32
        )
        if recording.has("wrench"):
            wrench = recording.wrench()
            index, _ = latest_at(wrench.stamps_ns, ticks, tolerance_ns)
            arrays["wrench"] = np.where(index[:, None] >= 0, wrench.values[np.maximum(index, 0)], 0.0).astype(
                np.float32
            )
    if recording.has("audio"):
        clip = recording.audio()
        windows, stale["mic"] = mfcc_mod.tick_windows(clip.mono(), clip.rate, clip.start_ns, ticks)
        arrays["mic"] = mfcc_mod.mfcc_windows(windows, clip.rate)
    return TrialFeatures(meta=recording.meta, ticks_ns=ticks, arrays=arrays, stale=stale)
