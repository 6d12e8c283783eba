"""Causal windows: what the learned slip scorer sees of each modality's recent past.

A slip is a change, and one 10 Hz row cannot see change. Each modality's
per-tick values (its row, or for cameras the channel means of its integration
branch: the modality table's ``window`` says which) are turned into window
features over the last ``length`` ticks of the same trial, the present tick
included and nothing after it:

* the value now;
* its change over 1, 2 and 5 ticks (0.1, 0.2, 0.5 s);
* its standard deviation over the last 5 ticks;
* the value minus its mean over the whole window (3 s at the default 30 ticks).

Before a trial's first tick the window is filled with that first tick (the
trial "was" where it started), so the first rows have zero changes instead of
values from another trial. Offline (`history` over whole trials) and online
(`WindowStream`, one tick at a time) build the same (n, length, d) float64
windows and run the same `window_features` on them, so a tick's features are
the same bits either way.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

#: ticks of history a window holds (3 s at 10 Hz)
DEFAULT_WINDOW_TICKS = 30
#: changes over these many ticks
CHANGE_LAGS: tuple[int, ...] = (1, 2, 5)
#: ticks the short spread is taken over
SPREAD_TICKS = 5
#: window features per value (now, one change per lag, spread, minus the window mean)
FEATURES_PER_VALUE = 1 + len(CHANGE_LAGS) + 2


def min_window_ticks() -> int:
    """The shortest window every feature is defined on."""
    return max(max(CHANGE_LAGS) + 1, SPREAD_TICKS)


def history(values: Any, trial_id: Any, length: int = DEFAULT_WINDOW_TICKS) -> np.ndarray:
    """(n, length, d) float64: each row's last ``length`` rows of its own trial (rows in time order per trial)."""
    x = np.asarray(values, dtype=np.float64)
    x = x.reshape(len(x), -1)
    trial_id = np.asarray(trial_id)
    out = np.empty((len(x), length, x.shape[1]))
    for trial in dict.fromkeys(trial_id.tolist()):
        rows = np.flatnonzero(trial_id == trial)
        v = x[rows]
        padded = np.concatenate([np.repeat(v[:1], length - 1, axis=0), v])
        out[rows] = sliding_window_view(padded, length, axis=0).transpose(0, 2, 1)
    return out


def window_features(windows: np.ndarray) -> np.ndarray:
    """(n, length, d) windows -> (n, d * FEATURES_PER_VALUE) float64 features (module doc), grouped by feature."""
    now = windows[:, -1]
    parts = [now]
    parts += [now - windows[:, -1 - lag] for lag in CHANGE_LAGS]
    parts.append(windows[:, -SPREAD_TICKS:].std(axis=1))
    parts.append(now - windows.mean(axis=1))
    return np.concatenate(parts, axis=1)


def feature_names(prefix: str, width: int) -> list[str]:
    """Names of `window_features`' columns for one modality of ``width`` values (reports, importances)."""
    kinds = ["now"] + [f"change{lag}" for lag in CHANGE_LAGS] + [f"std{SPREAD_TICKS}", "minus_mean"]
    return [f"{prefix}[{i}].{kind}" for kind in kinds for i in range(width)]


class WindowStream:
    """`history` + `window_features` one tick at a time, for one trial: ``push(row) -> (1, F)`` features."""

    def __init__(self, length: int = DEFAULT_WINDOW_TICKS):
        self.length = int(length)
        self.reset()

    def reset(self) -> None:
        """A new trial: the next row starts a fresh window."""
        self._rows: deque[np.ndarray] = deque(maxlen=self.length)

    def fork(self) -> "WindowStream":
        """A copy of the window so far that goes on on its own (a tick scored ahead pushes into a fork)."""
        other = WindowStream(self.length)
        other._rows = self._rows.copy()
        return other

    def push(self, row: Any) -> np.ndarray:
        row = np.asarray(row, dtype=np.float64).reshape(1, -1)
        if not self._rows:
            self._rows.extend([row[0]] * (self.length - 1))
        self._rows.append(row[0])
        return window_features(np.stack(self._rows)[None])
