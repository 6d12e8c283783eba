"""Real sessions a model never saw: each of the authors' real tables held out in turn (../shared/real/hsr_yoo2021).

    PYTHONPATH=. python benchmarks/unseen_sessions.py [--root DIR] [--detectors learned,hybrid] [--seeds 0,1]

For each table i: a model trained exactly as `slipviz train --detector KIND` trains it on the other tables
pooled (split by trial 60/20/20, the alarm policy tuned on the validation trials), then judged as
`slipviz evaluate --model M table_i` judges it: every trial of table i scored whole with the stored threshold
and policy, nothing refitted. Also printed: the same model on its own test trials (the sessions it was trained
on) and the ceiling on table i (the best policy chosen on table i itself; never used to choose anything).
This is the closest the shared tables come to "real sessions it never saw" (the held-out sessions that judge
the work are not here). Not a test; skips cleanly when the tables are absent; writes nothing derived from them.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_tables import ROOT, SETS, fmt, pooled  # noqa: E402

from slipviz.evaluation.experiment import TrainConfig, run  # noqa: E402
from slipviz.evaluation.unseen import evaluate_model  # noqa: E402
from slipviz.features.dataset import table_from_authors  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--detectors", default="learned,hybrid")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--sets", default="ft+mic")
    parser.add_argument("--budget", type=float, default=1.0)
    args = parser.parse_args()
    paths = sorted(args.root.glob("data_sum*.csv"))
    if len(paths) < 2:
        print(f"skipped: fewer than two real tables under {args.root}")
        return 0
    warnings.simplefilter("ignore")
    tables = {p.stem: table_from_authors(p) for p in paths}
    print(f"{'held out':10s} {'seed':4s} {'detector':8s} {'AUROC':>6s} {'det.5s':>6s} {'med s':>5s} {'FA/min':>6s} "
          f"{'min':>5s} {'@1FA':>6s} | {'own test det':>12s} {'FA/min':>6s} {'s':>5s}  policy", flush=True)
    for seed in map(int, args.seeds.split(",")):
        for held, table in tables.items():
            train = pooled([t for name, t in tables.items() if name != held])
            for kind in args.detectors.split(","):
                started = time.perf_counter()
                config = TrainConfig(seed=seed, detector=kind, max_false_alarms_per_min=args.budget,
                                     fusion="late" if kind == "hybrid" else "early")
                detector, own, _ = run(train, config, SETS[args.sets])
                unseen = evaluate_model(detector, table, source=held)
                at, mine = unseen.policy_events() or {}, own.policy_events() or {}
                ceiling = unseen.detection_at_budget(args.budget) or {}
                print(f"{held:10s} {seed:4d} {kind:8s} {fmt(unseen.metrics()['auroc'])} "
                      f"{fmt(at.get('detection_rate'), '6.1%')} {fmt(at.get('delay_median_s'), '5.2f')} "
                      f"{fmt(at.get('false_alarms_per_min'), '6.2f')} {fmt(at.get('normal_min'), '5.1f')} "
                      f"{fmt(ceiling.get('detection_rate'), '6.1%')} | {fmt(mine.get('detection_rate'), '12.1%')} "
                      f"{fmt(mine.get('false_alarms_per_min'), '6.2f')} {time.perf_counter() - started:5.1f}  "
                      f"{at.get('policy', '')}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
