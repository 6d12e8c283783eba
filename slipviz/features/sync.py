"""The 10 Hz grid every modality is sampled on.

Rule (causal nearest): tick t takes, from each stream, the latest sample whose
stamp lies in (t - tolerance, t]. The paper's code took the first sample inside
[t, t + 0.1 s], which looks 100 ms into the future; taking the past sample
instead means the online detector, which only has what has arrived, computes
exactly the offline features. A stream with no sample inside the tolerance at
a tick is *stale* there: the last sample seen is reused (zeros before the
first one) and the stale flag is set, so nothing downstream has to guess.

The grid starts at the latest first stamp of the streams in use (every
modality has data from the first tick) and ends at the end of the recording;
datasets then crop it at drop + 0.5 s.
"""

from __future__ import annotations

import numpy as np

from slipviz.errors import SlipvizError

TICK_NS = 100_000_000  # 10 Hz, as in the paper
#: a sample older than 1.5 ticks is stale: a 10 Hz camera with stamp jitter is not, a stalled one is
DEFAULT_TOLERANCE_NS = TICK_NS * 3 // 2
ABNORMAL_WINDOW_NS = 500_000_000  # the 0.5 s after the drop are labelled slip


#: the longest grid anything is sized for: 24 hours at 10 Hz (a trial lasts seconds; more is a broken stamp)
MAX_TICKS = 24 * 3600 * 10


def grid(start_ns: int, end_ns: int, tick_ns: int = TICK_NS) -> np.ndarray:
    """Tick stamps start, start + tick, ... up to and including end."""
    if end_ns < start_ns:
        return np.zeros(0, np.int64)
    n = (int(end_ns) - int(start_ns)) // tick_ns + 1
    if n > MAX_TICKS:
        raise SlipvizError(
            f"stamps span {(int(end_ns) - int(start_ns)) / 3.6e12:.1f} hours, more than a recording of {MAX_TICKS // 36000} h; "
            "a header stamp is probably broken: check the stamps with `slipviz inspect`"
        )
    return start_ns + np.arange(n, dtype=np.int64) * tick_ns


def latest_at(stamps_ns: np.ndarray, ticks_ns: np.ndarray, tolerance_ns: int = DEFAULT_TOLERANCE_NS):
    """For each tick, the index of the latest stamp <= tick, and whether it is stale.

    Returns (index, stale): index is -1 before the first sample; stale is True
    where that sample is older than the tolerance (or missing).
    """
    stamps_ns = np.asarray(stamps_ns, np.int64)
    index = np.searchsorted(stamps_ns, ticks_ns, side="right") - 1
    stale = np.ones(len(ticks_ns), bool)
    have = index >= 0
    stale[have] = ticks_ns[have] - stamps_ns[index[have]] >= tolerance_ns
    return index, stale


def slip_labels(ticks_ns: np.ndarray, drop_ns: int | None) -> np.ndarray:
    """1 in [drop, drop + 0.5 s], 0 elsewhere (all 0 when there is no drop)."""
    if drop_ns is None:
        return np.zeros(len(ticks_ns), np.int8)
    return ((ticks_ns >= drop_ns) & (ticks_ns <= drop_ns + ABNORMAL_WINDOW_NS)).astype(np.int8)
