"""How many labels are enough: drops detected at <= 1 false alarm per minute against labelled training drops.

    PYTHONPATH=. python benchmarks/learning_curve.py [--real ../shared/real/hsr_yoo2021] [--generated DS.npz]
        [--ks 0,5,10,20,50,all] [--draws 3] [--seeds 0,1] [--detector hybrid]

For each table (the four real tables pooled, split by trial, and a generated dataset when given) and split
seed, the split's validation and test trials stay as they are; the detector is trained on k of its training
trials (k labelled drops, drawn `--draws` times), its rule and alarm policy tuned on the validation trials as
`slipviz train` does, and scored on the test trials: drops detected within 0.5 s at the stored policy, false
alarms per minute of normal operation, frame AUROC. k = 0 is the paper's detector on every training trial (it
needs no label): a detector that learns from labels must never fall below it. Medians over draws and seeds,
with the range. Not a test; the real tables are skipped when absent; nothing derived from them is written.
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
from slipviz.evaluation.split import make_split
from slipviz.features.dataset import FeatureTable, table_from_authors

ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "hsr_yoo2021"


def with_training_trials(split, table: FeatureTable, keep: set[str]):
    """The split with its training part cut to the trials in `keep` (validation and test as they were)."""
    return dataclasses.replace(split, train=split.train & np.isin(table.trial_id, sorted(keep)))


def one(table: FeatureTable, modalities, seed: int, k: int | None, draw: int, detector: str) -> dict:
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
    at = result.policy_events()
    return {"k": "all" if k is None else k, "detected": at["detection_rate"], "fa": at["false_alarms_per_min"],
            "auroc": result.metrics()["auroc"], "seconds": time.perf_counter() - started,
            "drops": len(set(table.trial_id[split.train].tolist()))}


def curve(name: str, table: FeatureTable, modalities, ks, seeds, draws: int, detector: str) -> None:
    print(f"\n{name}: {detector} by labelled training trials (median over seeds x draws, [min, max])", flush=True)
    print(f"{'k':>5s} {'detected':>22s} {'FA/min':>18s} {'AUROC':>20s} {'runs':>5s} {'s/run':>6s}", flush=True)
    for k in ks:
        runs = [one(table, modalities, seed, k, draw, detector) for seed in seeds
                for draw in range(1 if k in (None, 0) else draws)]
        cell = lambda key, spec: (f"{np.median([r[key] for r in runs]):{spec}} "  # noqa: E731
                                  f"[{min(r[key] for r in runs):{spec}}, {max(r[key] for r in runs):{spec}}]")
        label = "all" if k is None else str(k) + (" (paper)" if k == 0 else "")
        print(f"{label:>5s} {cell('detected', '.1%'):>22s} {cell('fa', '.2f'):>18s} {cell('auroc', '.3f'):>20s} "
              f"{len(runs):5d} {np.mean([r['seconds'] for r in runs]):6.1f}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--real", type=Path, default=ROOT, help="folder of the authors' data_sum*.csv tables")
    parser.add_argument("--generated", type=Path, default=None, help="a generated dataset (.npz) as well")
    parser.add_argument("--ks", default="0,5,10,20,50,all")
    parser.add_argument("--draws", type=int, default=3)
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--detector", default="hybrid", choices=("learned", "hybrid"))
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    ks = [None if k == "all" else int(k) for k in args.ks.split(",")]
    seeds = [int(s) for s in args.seeds.split(",")]
    paths = sorted(args.real.glob("data_sum*.csv"))
    if paths:
        sys.path.insert(0, str(Path(__file__).parent))
        from real_tables import pooled

        curve(f"real tables pooled ({len(paths)} files)", pooled([table_from_authors(p) for p in paths]), ("ft", "mic"),
              ks, seeds, args.draws, args.detector)
    else:
        print(f"real tables not found under {args.real}; skipped")
    if args.generated is not None:
        table = FeatureTable.load(args.generated)
        mods = tuple(m for m in ("hand_rgb", "head_depth", "ft", "mic") if m in table.modalities)
        curve(f"generated {args.generated}", table, mods, ks, seeds, args.draws, args.detector)
    return 0


if __name__ == "__main__":
    sys.exit(main())
