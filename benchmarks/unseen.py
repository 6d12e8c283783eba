"""Objects and conditions the detector never saw: leave one out, the paper's detector against the hybrid.

    PYTHONPATH=. python benchmarks/unseen.py DS.npz [--by object,condition] [--seed 0]

For each value of each factor (an object, a condition), every trial of that value is the test set; the other
trials are split by trial into training (70 %) and validation (30 %), stratified as `slipviz train` does, and
each detector is trained, its rule and alarm policy tuned on the validation trials, as `train` does. Printed
per held-out value: test frame AUROC of the paper's detector and of the hybrid, the difference, and the drops
each catches within 0.5 s at its policy with the false alarms per minute. The hybrid should never fall more
than .01 AUROC below the paper's detector on an unseen object or condition. Beside it, the same detectors
split by trial over every value (`--by` values seen in training). Not a test.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

from slipviz.evaluation.experiment import TrainConfig, fit_detector, score_rows, tune_policy_for
from slipviz.evaluation.split import Split, by_trial, make_split, trial_strata
from slipviz.features.dataset import FeatureTable

DETECTORS = ("paper", "hybrid")


def leave_out(table: FeatureTable, factor: np.ndarray, value: str, seed: int) -> Split:
    """Trials of `value` are the test set; the others are split 70 / 30 into training and validation by trial."""
    rest = factor != value
    inner = by_trial(table.trial_id[rest], trial_strata(table)[rest], table.label[rest], fractions=(0.7, 0.3, 0.0), seed=seed)
    train, val = np.zeros(len(table), bool), np.zeros(len(table), bool)
    train[rest], val[rest] = inner.train, inner.val
    return Split(train=train, val=val, test=~rest, protocol="trial", seed=seed)


def figures(table: FeatureTable, split: Split, kind: str, seed: int, modalities) -> dict:
    config = TrainConfig(seed=seed, detector=kind)
    det = fit_detector(table, split, config, modalities)
    tune_policy_for(det, table, split, config)  # as `slipviz train` tunes it
    result = score_rows(det, table, split.test, "all", "trial", extra_scores=False)
    return {"auroc": result.metrics()["auroc"], **(result.policy_events() or {})}


def row(name: str, table: FeatureTable, split: Split, seed: int, modalities) -> None:
    out = {kind: figures(table, split, kind, seed, modalities) for kind in DETECTORS}
    p, h = out["paper"], out["hybrid"]
    verdict = "ok" if h["auroc"] >= p["auroc"] - 0.01 else "BELOW paper - .01"
    events = "  ".join(f"{kind} {f.get('detected')}/{f.get('drops')} drops, {f.get('false_alarms_per_min', float('nan')):.2f} FA/min"
                       for kind, f in out.items())
    print(f"{name:28s} {p['auroc']:.3f} {h['auroc']:.3f} {h['auroc'] - p['auroc']:+.3f} {verdict:18s} {events}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset", type=Path)
    parser.add_argument("--by", default="object,condition")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--values", default=None,
                        help="only these held-out values, comma-separated (a rerun of some: ~10 min each); skips the by-trial row")
    args = parser.parse_args()
    only = None if args.values is None else set(args.values.split(","))
    warnings.filterwarnings("ignore")
    table = FeatureTable.load(args.dataset)
    mods = tuple(m for m in ("hand_rgb", "head_depth", "ft", "mic") if m in table.modalities)
    print(f"{'held out':28s} {'paper':>5s} {'hybrid':>6s} {'diff':>6s} {'':18s} at each one's policy", flush=True)
    if only is None:
        row("none (split by trial)", table, make_split(table, "trial", args.seed), args.seed, mods)
    for factor in args.by.split(","):
        values = getattr(table, factor)
        for value in sorted(set(values.tolist()) if only is None else set(values.tolist()) & only):
            row(f"{factor} {value}", table, leave_out(table, values, value, args.seed), args.seed, mods)
    return 0


if __name__ == "__main__":
    sys.exit(main())
