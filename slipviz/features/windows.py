"""Causal windows: what the learned slip scorer sees of each modality's recent past.

A slip is a change, and one 10 Hz row cannot see change. Each modality's
per-tick values (its row, or for cameras the channel means of its integration
branch: the modality table's ``window`` says which) are turned into window
features over the last ``length`` ticks of the same trial, the present tick
included and nothing after it:

* the value now;
* its change over 1, 2 and 5 ticks (0.1, 0.2, 0.5 s);
* its standard deviation over the last 5 ticks;
* the value minus its mean over the whole window (1 s at the default 10 ticks);
* with ``median_ticks`` > 0: the value minus its median over the trial so far, at most the last
  ``median_ticks`` ticks (60 s at the default 600): where the trial's load and room sit, which the short
  window cannot see, so a session whose weights or microphone levels sit elsewhere moves fewer splits.
  It reaches back only that far so that a trial that never ends (a live session) costs the same each tick.

Before a trial's first tick the window is filled with that first tick (the
trial "was" where it started), so the first rows have zero changes instead of
values from another trial; the median takes only the ticks the trial has had.
Offline (`history` over whole trials) and online (`WindowStream`, one tick at a
time) build the same (n, length, d) float64
windows and the same medians (`trial_medians`: the same rows through the same
`np.median`) and run the same `window_features` on them, so a tick's features
are the same bits either way.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

#: ticks of history a window holds (1 s at 10 Hz: the issue's "last 0.5-1 s"; measured against 3 s in
#: docs/learning-from-labels.md, "Window features and margin")
DEFAULT_WINDOW_TICKS = 10
#: ticks the trial's running median reaches back (60 s; 0: no median feature)
DEFAULT_MEDIAN_TICKS = 600
#: changes over these many ticks
CHANGE_LAGS: tuple[int, ...] = (1, 2, 5)
#: ticks the short spread is taken over
SPREAD_TICKS = 5
#: window features per value (now, one change per lag, spread, minus the window mean), without the median's
FEATURES_PER_VALUE = 1 + len(CHANGE_LAGS) + 2


def features_per_value(median_ticks: int) -> int:
    """Window features per value, with the trial median's when ``median_ticks`` > 0."""
    return FEATURES_PER_VALUE + (1 if median_ticks else 0)


def min_window_ticks() -> int:
    """The shortest window every feature is defined on."""
    return max(max(CHANGE_LAGS) + 1, SPREAD_TICKS)


def by_trial(values: Any, trial_id: Any) -> tuple[np.ndarray, list[np.ndarray]]:
    """(n, d) float64 rows and each trial's row indices, trials in order of first appearance."""
    x = np.asarray(values, dtype=np.float64)
    trial_id = np.asarray(trial_id)
    return x.reshape(len(x), -1), [np.flatnonzero(trial_id == t) for t in dict.fromkeys(trial_id.tolist())]


def history(values: Any, trial_id: Any, length: int = DEFAULT_WINDOW_TICKS) -> np.ndarray:
    """(n, length, d) float64: each row's last ``length`` rows of its own trial (rows in time order per trial)."""
    x, trials = by_trial(values, trial_id)
    out = np.empty((len(x), length, x.shape[1]))
    for rows in trials:
        v = x[rows]
        padded = np.concatenate([np.repeat(v[:1], length - 1, axis=0), v])
        out[rows] = sliding_window_view(padded, length, axis=0).transpose(0, 2, 1)
    return out


def trial_medians(values: Any, trial_id: Any, ticks: int = DEFAULT_MEDIAN_TICKS) -> np.ndarray:
    """(n, d) float64: each row's median over its trial's rows so far, the last ``ticks`` at most (itself included)."""
    x, trials = by_trial(values, trial_id)
    out = np.empty_like(x)
    for rows in trials:
        v = x[rows]
        out[rows] = [np.median(v[max(0, i + 1 - ticks):i + 1], axis=0) for i in range(len(v))]
    return out


def window_features(windows: np.ndarray, medians: np.ndarray | None = None) -> np.ndarray:
    """(n, length, d) windows [and (n, d) `trial_medians`] -> (n, d * features_per_value) float64 features
    (module doc), grouped by feature."""
    now = windows[:, -1]
    parts = [now]
    parts += [now - windows[:, -1 - lag] for lag in CHANGE_LAGS]
    parts.append(windows[:, -SPREAD_TICKS:].std(axis=1))
    parts.append(now - windows.mean(axis=1))
    if medians is not None:
        parts.append(now - medians)
    return np.concatenate(parts, axis=1)


def trial_window_features(values: Any, trial_id: Any, length: int = DEFAULT_WINDOW_TICKS,
                          median_ticks: int = DEFAULT_MEDIAN_TICKS) -> np.ndarray:
    """Offline: `window_features` of whole trials' (n, d) values (rows in time order per trial)."""
    medians = trial_medians(values, trial_id, median_ticks) if median_ticks else None
    return window_features(history(values, trial_id, length), medians)


def feature_kinds(median_ticks: int = DEFAULT_MEDIAN_TICKS) -> list[str]:
    """The kinds of `window_features`' column groups, in their order (each group is one column per value)."""
    kinds = ["now"] + [f"change{lag}" for lag in CHANGE_LAGS] + [f"std{SPREAD_TICKS}", "minus_mean"]
    return kinds + (["minus_trial_median"] if median_ticks else [])


def feature_names(prefix: str, width: int, median_ticks: int = DEFAULT_MEDIAN_TICKS) -> list[str]:
    """Names of `window_features`' columns for one modality of ``width`` values (reports, importances)."""
    return [f"{prefix}[{i}].{kind}" for kind in feature_kinds(median_ticks) for i in range(width)]


class WindowStream:
    """`trial_window_features` one tick at a time, for one trial: ``push(row) -> (1, F)`` features."""

    def __init__(self, length: int = DEFAULT_WINDOW_TICKS, median_ticks: int = DEFAULT_MEDIAN_TICKS):
        self.length = int(length)
        self.median_ticks = int(median_ticks)
        self.reset()

    def reset(self) -> None:
        """A new trial: the next row starts a fresh window (and median)."""
        self._rows: deque[np.ndarray] = deque(maxlen=self.length)
        # the rows the median takes, as a ring: stacking 600 rows a tick cost ~0.3 ms; the median of a multiset
        # does not depend on the order, so the ring gives the offline bits
        self._ring: np.ndarray | None = None
        self._seen = 0

    def fork(self) -> "WindowStream":
        """A copy of the window so far that goes on on its own (a tick scored ahead pushes into a fork)."""
        other = WindowStream(self.length, self.median_ticks)
        other._rows = self._rows.copy()
        other._ring = None if self._ring is None else self._ring.copy()
        other._seen = self._seen
        return other

    def push(self, row: Any) -> np.ndarray:
        row = np.asarray(row, dtype=np.float64).reshape(1, -1)
        if not self._rows:
            self._rows.extend([row[0]] * (self.length - 1))
        self._rows.append(row[0])
        medians = None
        if self.median_ticks:
            if self._ring is None:
                self._ring = np.empty((self.median_ticks, row.shape[1]))
            self._ring[self._seen % self.median_ticks] = row[0]
            self._seen += 1
            medians = np.median(self._ring[:min(self._seen, self.median_ticks)], axis=0)[None]
        return window_features(np.stack(self._rows)[None], medians)
