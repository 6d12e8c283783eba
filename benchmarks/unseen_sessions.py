"""Real sessions a model never saw: each of the authors' real tables held out in turn (../shared/real/hsr_yoo2021).

    PYTHONPATH=. python benchmarks/unseen_sessions.py [--root DIR] [--detectors learned,hybrid] [--seeds 0,1]
        [--no-baseline]

For each table i: a model trained exactly as `slipviz train --detector KIND` trains it on the other tables
pooled (split by trial 60/20/20, the alarm policy tuned on the validation trials), then judged as
`slipviz evaluate --model M table_i` judges it: every trial of table i scored whole with the stored threshold
and policy, nothing refitted. Also printed: the same model on its own test trials (the sessions it was trained
on) and the ceiling on table i (the best policy chosen on table i itself; never used to choose anything).
This is the closest the shared tables come to "real sessions it never saw" (the held-out sessions that judge
the work are not here). Not a test; skips cleanly when the tables are absent; writes nothing derived from them.

With --baseline (the default): beside each seed's rows, the issue's baseline from benchmarks/learning_curve.py
(`baseline_features`, `baseline`: gradient-boosted trees on weight + 13 MFCC with per-trial causal context) fitted
on the same pooled training trials, its one threshold tuned on the same validation trials for <= 1 false
alarm/min, then applied to every trial of table i. Its scores go into the hybrid's unseen Result (and its own
test Result) in place of the hybrid's, so the same code counts both: is a low table the session or the model?
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from learning_curve import baseline, baseline_features  # noqa: E402
from real_tables import ROOT, SETS, authors_tables, fmt, pooled  # noqa: E402

from slipviz.evaluation.experiment import TrainConfig, run  # noqa: E402
from slipviz.evaluation.split import Split  # noqa: E402
from slipviz.evaluation.unseen import evaluate_model  # noqa: E402
from slipviz.features.dataset import concat_tables  # noqa: E402


def baseline_unseen(train, split: Split, held, unseen, seed: int, xs: dict):
    """The baseline trained and tuned on `split` of `train` (the pooled other tables), scored on the rows of `held`
    that `unseen` (the detector's Result from `evaluate_model`) holds, and counted in that Result. One table of the
    pooled rows and the held-out ones (held-out trial ids prefixed, so none merges with a pooled trial): its split
    trains and tunes on the pooled part as the detector's did and tests on the held-out rows. The baseline's
    features are causal within each trial, so putting the tables side by side changes none of them."""
    left_out = np.isin(held.trial_id, unseen.extra["evaluation"]["left_out"])
    held = dataclasses.replace(held, trial_id=np.array([f"held:{t}" for t in held.trial_id]))
    joint = concat_tables([train, held])
    none, rows = np.zeros(len(held), bool), np.zeros(len(train), bool)
    joint_split = dataclasses.replace(split, train=np.concatenate([split.train, none]),
                                      val=np.concatenate([split.val, none]),
                                      test=np.concatenate([rows, ~left_out]))
    if "joint" not in xs:  # the same rows for every seed of this held-out table
        xs["joint"] = baseline_features(joint)
    return baseline(xs["joint"], joint, joint_split, seed, unseen)


def line(held: str, seed: int, kind: str, unseen, own, budget: float, started: float) -> None:
    at, mine = unseen.policy_events() or {}, own.policy_events() or {}
    ceiling = unseen.detection_at_budget(budget) or {}
    print(f"{held:10s} {seed:4d} {kind:8s} {fmt(unseen.metrics()['auroc'])} "
          f"{fmt(at.get('detection_rate'), '6.1%')} {fmt(at.get('delay_median_s'), '5.2f')} "
          f"{fmt(at.get('false_alarms_per_min'), '6.2f')} {fmt(at.get('normal_min'), '5.1f')} "
          f"{fmt(ceiling.get('detection_rate'), '6.1%')} | {fmt(mine.get('detection_rate'), '12.1%')} "
          f"{fmt(mine.get('false_alarms_per_min'), '6.2f')} {time.perf_counter() - started:5.1f}  "
          f"{at.get('policy', '')}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--detectors", default="learned,hybrid")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--sets", default="ft+mic")
    parser.add_argument("--budget", type=float, default=1.0)
    parser.add_argument("--baseline", action=argparse.BooleanOptionalAction, default=True,
                        help="the issue's HGB baseline (benchmarks/learning_curve.py) on the same splits (budget 1/min)")
    args = parser.parse_args()
    tables = authors_tables(args.root, 2)
    if tables is None:
        return 0
    print(f"{'held out':10s} {'seed':4s} {'detector':8s} {'AUROC':>6s} {'det.5s':>6s} {'med s':>5s} {'FA/min':>6s} "
          f"{'min':>5s} {'@1FA':>6s} | {'own test det':>12s} {'FA/min':>6s} {'s':>5s}  policy", flush=True)
    xs: dict = {}  # the baseline's features per held-out table (the same for every seed)
    for seed in map(int, args.seeds.split(",")):
        for held, table in tables.items():
            train = pooled([t for name, t in tables.items() if name != held])
            for kind in args.detectors.split(","):
                started = time.perf_counter()
                config = TrainConfig(seed=seed, detector=kind, max_false_alarms_per_min=args.budget,
                                     fusion="late" if kind == "hybrid" else "early")
                detector, own, split = run(train, config, SETS[args.sets])
                unseen = evaluate_model(detector, table, source=held)
                line(held, seed, kind, unseen, own, args.budget, started)
                if args.baseline and kind == args.detectors.split(",")[-1]:
                    started = time.perf_counter()
                    base_unseen = baseline_unseen(train, split, table, unseen, seed, xs.setdefault(held, {}))
                    if "own" not in xs[held]:
                        xs[held]["own"] = baseline_features(train)
                    base_own = baseline(xs[held]["own"], train, split, seed, own)
                    line(held, seed, "baseline", base_unseen, base_own, args.budget, started)
    return 0


if __name__ == "__main__":
    sys.exit(main())
