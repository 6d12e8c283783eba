"""How many labels are enough: drops detected at <= 1 false alarm per minute against labelled training drops.

    PYTHONPATH=. python benchmarks/learning_curve.py [--real ../shared/real/hsr_yoo2021] [--generated DS.npz]
        [--ks 0,5,10,20,50,all] [--draws 3] [--seeds 0,1] [--detector hybrid] [--no-baseline]

For each table (the four real tables pooled, split by trial, and a generated dataset when given) and split
seed, the split's validation and test trials stay as they are; the detector is trained on k of its training
trials (k labelled drops, drawn `--draws` times), its rule and alarm policy tuned on the validation trials as
`slipviz train` does, and scored on the test trials: drops detected within 0.5 s at the stored policy, false
alarms per minute of normal operation, frame AUROC. k = 0 is the paper's detector on every training trial (it
needs no label): a detector that learns from labels must never fall below it. Medians over draws and seeds,
with the range. Not a test; the real tables are skipped when absent; nothing derived from them is written.

Beside each k, the issue's baseline measured in the same run (`baseline`): gradient-boosted trees on each tick's
weight and 13 MFCC with causal context, fitted on the same k training trials' rows (normal and slip), one
threshold (1 of 1, 3 s refractory) tuned on the same validation trials for <= 1 false alarm/min, scored on the
same test trials by the same code (`Result.policy_events`); then the hybrid's detection minus the baseline's,
paired per run. Its own figures (59 / 75 / 76 / 90 / 97 % at k = 5 / 10 / 20 / 50 / all) came from its own split.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from slipviz.evaluation.experiment import TrainConfig, fit_detector, score_rows, tune_policy_for
from slipviz.evaluation.policy import tune
from slipviz.evaluation.report import Result
from slipviz.evaluation.split import Split, make_split
from slipviz.evaluation.threshold import tuning_and_test_masks
from slipviz.features.dataset import FeatureTable, table_from_authors

ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "hsr_yoo2021"


def with_training_trials(split, table: FeatureTable, keep: set[str]):
    """The split with its training part cut to the trials in `keep` (validation and test as they were)."""
    return dataclasses.replace(split, train=split.train & np.isin(table.trial_id, sorted(keep)))


def baseline_features(table: FeatureTable) -> np.ndarray:
    """The baseline's inputs per tick, causal within each trial: weight and 13 MFCC now, weight lags 1-5, first
    differences of weight and of every MFCC, mean and std of weight over the last 5 ticks, weight minus its
    running median since the trial began (NaN where a trial has no such tick yet: missing to the trees)."""
    import pandas as pd

    now = pd.DataFrame(np.column_stack([table.features["ft"][:, :1], table.features["mic"]]).astype(np.float64))
    by_trial = now.groupby(table.trial_id, sort=False)
    weight = by_trial[0]
    context = [weight.shift(lag) for lag in range(1, 6)] + [
        by_trial.diff(),
        weight.transform(lambda w: w.rolling(5, min_periods=1).mean()),
        weight.transform(lambda w: w.rolling(5, min_periods=1).std()),
        now[0] - weight.transform(lambda w: w.expanding().median())]
    return pd.concat([now, *context], axis=1).to_numpy()


def baseline(x: np.ndarray, table: FeatureTable, split: Split, seed: int, like: Result) -> Result:
    """The issue's baseline on the hybrid's split: HistGradientBoostingClassifier (200 iterations, lr 0.05) fitted on
    every row (normal and slip) of the split's training trials, as the hybrid's learned member is; one threshold
    with a 3 s refractory tuned by slipviz's `tune` on the validation trials for <= 1 false alarm/min; its test
    scores in a Result like the hybrid's (`like`: the same test rows), so one piece of code counts both."""
    from sklearn.ensemble import HistGradientBoostingClassifier

    labelled = np.isin(table.trial_id, split.trials(table.trial_id)["train"]) & ~split.val & ~split.test
    trees = HistGradientBoostingClassifier(max_iter=200, learning_rate=0.05, early_stopping=False, random_state=seed)
    trees.fit(x[labelled], table.label[labelled])
    tuning, test = tuning_and_test_masks(table, split)
    tuned = tune(trees.decision_function(x[tuning]), table.trial_id[tuning], table.t_drop_s[tuning], 1.0,
                 kn=((1, 1),), refractory_s=(3.0,), hysteresis=False, estimate="empirical", margin=1.0)
    return dataclasses.replace(like, score=trees.decision_function(x[test]), threshold=tuned.policy.threshold,
                               extra={"policy": {"rule": tuned.policy.to_dict()}})


def figures(result: Result, **more) -> dict:
    at = result.policy_events()
    return {"detected": at["detection_rate"], "fa": at["false_alarms_per_min"], "auroc": result.metrics()["auroc"],
            **more}


def one(table: FeatureTable, modalities, seed: int, k: int | None, draw: int, detector: str,
        x_baseline: np.ndarray | None = None) -> dict:
    """One point of the curve: k labelled training trials (None: all), test figures at the stored policy."""
    split = make_split(table, "trial", seed)
    train_trials = sorted(set(table.trial_id[split.train].tolist()))
    kind = detector if k != 0 else "paper"
    if k not in (None, 0):
        rng = np.random.default_rng([seed, draw, k])
        split = with_training_trials(split, table, set(rng.choice(train_trials, size=min(k, len(train_trials)),
                                                                   replace=False).tolist()))
    config = TrainConfig(seed=seed, detector=kind)
    started = time.perf_counter()
    det = fit_detector(table, split, config, modalities)
    tune_policy_for(det, table, split, config)  # as `slipviz train` tunes it
    result = score_rows(det, table, split.test, "all", "trial", extra_scores=False)
    out = figures(result, seconds=time.perf_counter() - started, drops=len(set(table.trial_id[split.train].tolist())))
    if x_baseline is not None and k != 0:
        started = time.perf_counter()
        out["baseline"] = figures(baseline(x_baseline, table, split, seed, result))
        out["baseline"]["seconds"] = time.perf_counter() - started
    return out


def cell(values, spec: str) -> str:
    return f"{np.median(values):{spec}} [{min(values):{spec}}, {max(values):{spec}}]"


def curve(name: str, table: FeatureTable, modalities, ks, seeds, draws: int, detector: str,
          with_baseline: bool) -> None:
    print(f"\n{name}: {detector} by labelled training trials (median over seeds x draws, [min, max])", flush=True)
    print(f"{'k':>9s} {'':8s} {'detected':>22s} {'FA/min':>18s} {'AUROC':>20s} {'runs':>5s} {'s/run':>6s}"
          + (f" {detector + ' - baseline detected':>28s}" if with_baseline else ""), flush=True)
    x = baseline_features(table) if with_baseline else None
    for k in ks:
        runs = [one(table, modalities, seed, k, draw, detector, x) for seed in seeds
                for draw in range(1 if k in (None, 0) else draws)]
        label = "all" if k is None else str(k) + (" (paper)" if k == 0 else "")
        rows = [(detector if k != 0 else "paper", runs)] + ([("baseline", [r["baseline"] for r in runs])]
                                                             if "baseline" in runs[0] else [])
        for kind, rs in rows:
            line = (f"{label:>9s} {kind:8s} {cell([r['detected'] for r in rs], '.1%'):>22s} "
                    f"{cell([r['fa'] for r in rs], '.2f'):>18s} {cell([r['auroc'] for r in rs], '.3f'):>20s} "
                    f"{len(rs):5d} {np.mean([r['seconds'] for r in rs]):6.1f}")
            if kind == "baseline":  # paired per run: the same split, training trials, validation and test trials
                line += f" {cell([100 * (r['detected'] - r['baseline']['detected']) for r in runs], '+.1f'):>25s} pp"
            print(line, flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--real", type=Path, default=ROOT, help="folder of the authors' data_sum*.csv tables")
    parser.add_argument("--generated", type=Path, default=None, help="a generated dataset (.npz) as well")
    parser.add_argument("--ks", default="0,5,10,20,50,all")
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--detector", default="hybrid", choices=("learned", "hybrid"))
    parser.add_argument("--baseline", action=argparse.BooleanOptionalAction, default=True,
                        help="the issue's HGB baseline on the same runs, and the detector's detection minus its")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    ks = [None if k == "all" else int(k) for k in args.ks.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    paths = sorted(args.real.glob("data_sum*.csv"))
    if paths:
        sys.path.insert(0, str(Path(__file__).parent))
        from real_tables import pooled

        curve(f"real tables pooled ({len(paths)} files)", pooled([table_from_authors(p) for p in paths]), ("ft", "mic"),
              ks, seeds, args.draws, args.detector, args.baseline)
    else:
        print(f"real tables not found under {args.real}; skipped")
    if args.generated is not None:
        table = FeatureTable.load(args.generated)
        mods = tuple(m for m in ("hand_rgb", "head_depth", "ft", "mic") if m in table.modalities)
        curve(f"generated {args.generated}", table, mods, ks, seeds, args.draws, args.detector,
              args.baseline and table.ft_mode == "weight" and {"ft", "mic"} <= set(table.modalities))
    return 0


if __name__ == "__main__":
    sys.exit(main())
