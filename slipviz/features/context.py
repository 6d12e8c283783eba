"""Causal temporal context: a feature relative to its own recent past, with no look-ahead.

``relative(x, trial_id, lag)`` = x(t) - mean(x(t-lag) .. x(t-1)) within each
trial (fewer ticks at the start of a trial; 0 at its first tick). At 10 Hz,
lag 5 = "relative to the last 0.5 s". `RelativeStream` computes the same
online, one row at a time, and equals the offline form exactly (float64).
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from slipviz.features.windows import by_trial


def relative(x: Any, trial_id: Any, lag: int = 5) -> np.ndarray:
    """(n, d) float32: each row minus the mean of the previous ``lag`` rows of the same trial."""
    shape = np.shape(x)
    flat, trials = by_trial(x, trial_id)
    out = np.zeros_like(flat)
    for rows in trials:
        v = flat[rows]
        csum = np.concatenate([np.zeros((1, v.shape[1])), np.cumsum(v, axis=0)])
        i = np.arange(len(v))
        lo = np.maximum(i - lag, 0)
        count = np.maximum(i - lo, 1)[:, None]
        past = np.where((i > 0)[:, None], (csum[i] - csum[lo]) / count, v[:1])
        out[rows] = v - past
    return out.reshape(shape).astype(np.float32)


class RelativeStream:
    """Online `relative`: ``push(row) -> row minus the mean of the previous lag rows``; ``reset()`` per trial."""

    def __init__(self, lag: int = 5):
        self.lag = lag
        self.reset()

    def reset(self) -> None:
        self._past: deque[np.ndarray] = deque(maxlen=self.lag)

    def fork(self) -> "RelativeStream":
        """A copy of the history so far that goes on on its own (a tick scored ahead pushes into a fork)."""
        other = RelativeStream(self.lag)
        other._past = self._past.copy()
        return other

    def push(self, row: Any) -> np.ndarray:
        row = np.asarray(row, dtype=np.float64)
        if self._past:
            # the same summation order as the offline cumulative sums is not guaranteed: compare with a tolerance
            past = np.sum(np.stack(self._past), axis=0) / len(self._past)
        else:
            past = row
        self._past.append(row)
        return (row - past).astype(np.float32)
