"""Alternatives to the learned member's window features and alarm-policy margin, measured with another benchmark.

    PYTHONPATH=. python benchmarks/learned_variants.py VARIANT BENCHMARK [ARGS...]
    PYTHONPATH=. python benchmarks/learned_variants.py trial-median benchmarks/unseen_sessions.py \\
        --detectors learned --seeds 0 --no-baseline
    PYTHONPATH=. python benchmarks/learned_variants.py margin-0.75 benchmarks/real_tables.py \\
        --detectors learned --sets ft+mic --seeds 0,1 --protocols trial

Runs BENCHMARK (real_tables.py, unseen_sessions.py, learning_curve.py) in this process with one change to how
`LearnedDetector` builds its window features or how `TrainConfig` tunes the alarm policy, so a variant is
judged by the same splits, policy search and counting as the default. Nothing in slipviz changes and no model
file is written: the variants exist only here (a model saved under one would not load). Every variant but
``default`` starts from the learned member's windows before 2026-12-24 (3 s, no trial median, every feature kept:
``before``) and changes one thing, so the figures in the docs reproduce. VARIANT:

* ``default``: slipviz as it is now (1 s windows and the trial median, beside each modality, the features that
  drift between recording periods left out);
* ``before``: 3 s windows, no trial median, every feature kept (the default until 2026-12-24);
* ``half-features``: each split of the trees chooses among a seeded half of the features (``max_features``
  0.5), on the default of 2026-12-24 (not on ``before``; every feature kept, as when it was measured);
* ``no-drift-cut``: every window feature kept, also those whose level drifts between the training trials'
  recording periods (``drift_cut`` 0, the default until 2026-12-25), on the default;
* ``trial-median``: every window value also minus its running median since the trial began (the issue's
  baseline has this for the weight);
* ``ft-trial-median``: the same for the F/T values only;
* ``window-10``: windows of 10 ticks (1 s) instead of 30;
* ``mic-short``: the microphone's window features cut to the value now and its 1-tick change (the baseline's);
* ``mic-relative``: the microphone's absolute value now replaced by the value minus its running median since
  the trial began (cepstral mean normalisation per trial: a session's microphone level and room drop out);
* ``a+b``: two of them together (``window-10+trial-median``);
* ``margin-0.75`` / ``empirical``: the policy's tail estimate aiming at 0.75 of the budget instead of 0.5, or
  the validation false alarms counted as they are (margin 1).

Measured figures: docs/learning-from-labels.md, "Window features and margin: alternatives measured".
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import numpy as np

from slipviz.evaluation import experiment
from slipviz.features.windows import feature_kinds, trial_medians
from slipviz.model import learned

#: the learned member's windows before 2026-12-24, on which every variant but ``default`` changes one thing
BEFORE = {"window_ticks": 30, "median_ticks": 0, "drift_cut": 0.0}
#: window feature kinds in `window_features`' column order, on that base
KINDS = feature_kinds(BEFORE["median_ticks"])
#: variant -> (modalities given a running-median column, {modality: kinds kept}, window ticks, policy)
VARIANTS: dict[str, tuple[tuple[str, ...] | None, dict[str, list[str]], int | None, tuple[str, float] | None]] = {
    "default": ((), {}, None, None),
    "before": ((), {}, None, None),
    "trial-median": (None, {}, None, None),
    "ft-trial-median": (("ft",), {}, None, None),
    "window-10": ((), {}, 10, None),
    "mic-short": ((), {"mic": ["now", "change1"]}, None, None),
    "mic-relative": (("mic",), {"mic": KINDS[1:]}, None, None),
    "margin-0.75": ((), {}, None, ("tail", 0.75)),
    "empirical": ((), {}, None, ("empirical", 1.0)),
}
#: variants on the default (not on `BEFORE`): LearnedDetector settings
ON_DEFAULT: dict[str, dict[str, float]] = {"half-features": {"max_features": 0.5, "drift_cut": 0.0},
                                           "no-drift-cut": {"drift_cut": 0.0}}


def minus_running_median(values: np.ndarray, trial_id: np.ndarray) -> np.ndarray:
    """(n, d): each row minus the median of its trial's rows so far (itself included, no bound); causal. The
    columns go last, after every modality's window features (the library puts its median beside each one's)."""
    return values - trial_medians(values, trial_id, ticks=max(len(values), 1))


def combined(variant: str):
    """The spec of ``a+b+...``: the parts' changes together (running medians of the union, each part's kept kinds,
    the last part's window ticks and policy that sets one)."""
    relative_to: set[str] | None = set()
    kept: dict[str, list[str]] = {}
    ticks = policy = None
    for part in variant.split("+"):
        rel, keep, t, p = VARIANTS[part]
        relative_to = None if relative_to is None or rel is None else relative_to | set(rel)
        kept.update(keep)
        ticks, policy = t if t is not None else ticks, p if p is not None else policy
    return relative_to, kept, ticks, policy


def with_defaults(settings: dict) -> None:
    """LearnedDetector's defaults changed to ``settings`` (what a caller passes still wins)."""
    init = learned.LearnedDetector.__init__
    learned.LearnedDetector.__init__ = lambda self, *a, **k: init(self, *a, **{**settings, **k})


def install(variant: str) -> None:
    if variant == "default":
        return
    if variant in ON_DEFAULT:
        with_defaults(ON_DEFAULT[variant])
        return
    relative_to, kept, ticks, policy = combined(variant)
    windows = learned.LearnedDetector.windows

    def varied(self, features, trial_id, name="features", given=None):
        base = windows(self, features, trial_id, name, given)
        values = self._values(features, name, given)
        columns, start = [], 0
        for m, v in values.items():
            for kind in KINDS:
                if m not in kept or kind in kept[m]:
                    columns.extend(range(start, start + v.shape[1]))
                start += v.shape[1]
        extra = [minus_running_median(v, np.asarray(trial_id)) for m, v in values.items()
                 if relative_to is None or m in relative_to]
        return np.concatenate([base[:, columns], *extra], axis=1)

    if relative_to is None or relative_to or kept:
        learned.LearnedDetector.windows = varied
    with_defaults({**BEFORE, **({"window_ticks": ticks} if ticks is not None else {})})
    if policy is not None:
        experiment.TrainConfig.policy_tuning = lambda self: policy


def main() -> int:
    parts = sys.argv[1].split("+") if len(sys.argv) >= 3 else []
    alone = {"default", *ON_DEFAULT}
    if not parts or not all(part in VARIANTS or part in ON_DEFAULT for part in parts) or (
            alone & set(parts) and len(parts) > 1):
        print(f"usage: learned_variants.py {{{','.join([*VARIANTS, *ON_DEFAULT])}}}[+...] BENCHMARK [ARGS...] "
              f"({', '.join(sorted(alone))} alone)", file=sys.stderr)
        return 2
    install(sys.argv[1])
    script = Path(sys.argv[2]).resolve()
    sys.argv = sys.argv[2:]
    sys.path.insert(0, str(script.parent))
    runpy.run_path(str(script), run_name="__main__")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
