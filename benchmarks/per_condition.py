"""Drops caught per condition on generated trials, split by trial: the issue's "every condition, disturbance included".

    PYTHONPATH=. python benchmarks/per_condition.py OUT [--trials 120] [--seeds 0,1,2] [--detectors hybrid]

Generates (into OUT, reused when there) `--trials` trials of every object, pattern and condition at the small
camera size `fa_per_hour.py` uses (the same set at 120 trials), trains each detector as `slipviz train --detector
KIND --seed S` trains it (split by trial 60 / 20 / 20, the stored alarm policy), and prints, per condition of the
test trials: drops within 0.5 s and false alarms per minute at the stored policy, and the ceiling (the most drops
any policy of the grid catches at <= 1 false alarm per minute, chosen on those test trials: a bound, not a
result). With ~25 test trials at 120 trials, a condition has 7-9 drops and one drop is 11-14 points: `--trials
360` gives ~24 a condition. Not a test.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

from slipviz.evaluation.experiment import TrainConfig, run
from slipviz.recordings.synth.generate import plan_trials
from slipviz.recordings.synth.params import SynthParams

sys.path.insert(0, str(Path(__file__).resolve().parent))
from fa_per_hour import SMALL, dataset  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--trials", type=int, default=120)
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--detectors", default="hybrid")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    args.out.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    table = dataset(args.out / f"trials-{args.trials}", plan_trials(args.trials, seed=2021, params=SynthParams(**SMALL)),
                    args.out / "cache")
    print(f"data: {len(table.trials())} trials ({time.perf_counter() - started:.0f} s)", flush=True)
    print(f"{'detector':9s} {'seed':>4s} {'condition':12s} {'at the policy':>22s} {'ceiling':>8s}  policy", flush=True)
    for kind in args.detectors.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            _, result, _ = run(table, TrainConfig(seed=seed, detector=kind))
            for condition in [*result.row_conditions(), None]:
                at = result.policy_events(condition)
                ceiling = result.detection_at_budget(1.0, condition)
                print(f"{kind:9s} {seed:4d} {condition or 'all':12s} {at['detected']:3d}/{at['drops']:<3d} "
                      f"{at['detection_rate']:6.1%} {at['false_alarms_per_min']:5.2f}/min {ceiling['detected']:4d}/"
                      f"{ceiling['drops']:<3d} {at['policy'] if condition is None else ''}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
