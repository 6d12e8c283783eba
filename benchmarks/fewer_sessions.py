"""Trained on fewer sessions: a model of one, two or three of the authors' tables, judged on each of the others.

    PYTHONPATH=. python benchmarks/fewer_sessions.py [--root ../shared/real/hsr_yoo2021] [--tables 1,2]
        [--seeds 0,1] [--drift-cuts 0.05,0] [--detector learned] [--min-trials-per-period N]

For each training set (every single table with ``--tables 1``, every pair with 2, every three with 3, pooled as
`benchmarks/real_tables.py` pools them): a model trained exactly as `slipviz train --detector KIND` trains it (split
by trial 60/20/20, the policy tuned out of fold or on validation as `train` chooses), once per drift cut
(``TrainConfig.learned["drift_cut"]``, as `train --drift-cut`), then judged as `slipviz evaluate --model M table`
judges a session it never saw, on every table it was not trained on: drops within 0.5 s and false alarms per
minute at the stored policy, and the ceiling (the best policy chosen on that table, never used to choose
anything), and how many times as often as on its validation trials the judged table's window features leave
the model's training range (`evaluate`'s out-of-range warning, over `unseen.OUTSIDE_RATIO`). Printed per row:
the model's own test trials, how many window features its drift screen left out, then each other table; per
drift cut, the means over every judged table; then how often the warning came and how often it was right.

What it answers: how a model carries over to the next session when its labels come from one session (an
engineer's first day) or two, and whether the drift screen (`evaluation.split.recording_periods`: the training
trials in 4 periods of recording time) helps at that size. ``--min-trials-per-period N`` judges the screen at
another minimum than the library's (`MIN_TRIALS_PER_PERIOD`), e.g. 10, with which one table's 72 training trials
were screened before 2026-12-25. Not a test; skips when the tables are absent; writes nothing derived from them.
Figures: docs/learning-from-labels.md, "How many trials the drift screen needs" and "A session outside the range
the model learned on".
"""

from __future__ import annotations

import argparse
import itertools
import sys
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_tables import ROOT, SETS, authors_tables, fmt, pooled  # noqa: E402

from slipviz.evaluation import experiment  # noqa: E402
from slipviz.evaluation.experiment import TrainConfig, run  # noqa: E402
from slipviz.evaluation.split import recording_periods  # noqa: E402
from slipviz.evaluation.unseen import OUTSIDE_RATIO, evaluate_model  # noqa: E402
from slipviz.model.fusion import LEARNED  # noqa: E402


def judged(detector, table, name: str) -> tuple[float, float, float, float]:
    """(drops within 0.5 s at the stored policy, false alarms per minute there, the ceiling at 1 FA/min, how many
    times as often as on the validation trials its window features leave the training range)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the out-of-range warning: its ratio is a column here
        result = evaluate_model(detector, table, source=name)
    at, ceiling = result.policy_events() or {}, result.detection_at_budget(1.0) or {}
    outside = result.extra["evaluation"]["outside_range"] or {}
    return (at.get("detection_rate", np.nan), at.get("false_alarms_per_min", np.nan),
            ceiling.get("detection_rate", np.nan), outside.get("ratio", np.nan))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--tables", default="1,2", help="how many tables a model trains on (comma-separated: 1, 2, 3)")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--drift-cuts", default="0.05,0")
    parser.add_argument("--detector", default="learned", choices=("learned", "hybrid"))
    parser.add_argument("--min-trials-per-period", type=int, default=None,
                        help="the drift screen's minimum trials per recording period (default: the library's)")
    args = parser.parse_args()
    sizes = [int(size) for size in args.tables.split(",")]
    tables = authors_tables(args.root, max(sizes) + 1)  # a model of N tables is judged on the others
    if tables is None:
        return 0
    if args.min_trials_per_period is not None:
        least = args.min_trials_per_period
        experiment.recording_periods = lambda trial_id, stamp_ns: recording_periods(trial_id, stamp_ns, min_trials=least)
    names = list(tables)
    cuts = [float(c) for c in args.drift_cuts.split(",")]
    means: dict[tuple[int, float], list[tuple[float, float, float, float]]] = defaultdict(list)
    owns: dict[tuple[int, float], list[float]] = defaultdict(list)
    print(f"{'tables':7s} {'seed':4s} {'cut':>5s} {'own det':>7s} {'FA/min':>6s} {'left':>4s} | each other table: "
          "det.5s FA/min [@1FA] x(outside the training range, against validation)", flush=True)
    for size in sizes:
        for seed in map(int, args.seeds.split(",")):
            for chosen in itertools.combinations(range(len(names)), size):
                train = pooled([tables[names[i]] for i in chosen])
                for cut in cuts:
                    config = TrainConfig(seed=seed, detector=args.detector, learned={"drift_cut": cut},
                                         fusion="late" if args.detector == "hybrid" else "early")
                    detector, own, _ = run(train, config, SETS["ft+mic"])
                    learned = detector if args.detector == "learned" else detector.detectors_[LEARNED]
                    mine = own.policy_events() or {}
                    owns[size, cut].append(mine.get("detection_rate", np.nan))
                    cells = []
                    for j, name in enumerate(names):
                        if j in chosen:
                            continue
                        row = judged(detector, tables[name], name)
                        means[size, cut].append(row)
                        cells.append(f"{j}: {fmt(row[0], '6.1%')} {fmt(row[1], '5.2f')} [{fmt(row[2], '6.1%')}] "
                                     f"x{fmt(row[3], '.1f')}")
                    print(f"{'+'.join(map(str, chosen)):7s} {seed:4d} {cut:5.2f} {fmt(mine.get('detection_rate'), '7.1%')} "
                          f"{fmt(mine.get('false_alarms_per_min'), '6.2f')} {len(learned.drifting_features_):4d} | "
                          + " | ".join(cells), flush=True)
    print("\nmeans (drops within 0.5 s at the policy; the ceiling at 1 FA/min):")
    for (size, cut), rows in sorted(means.items()):
        at, fa, ceiling, ratio = np.array(rows).T
        print(f"  {size} table(s), cut {cut:.2f}: own test {np.mean(owns[size, cut]):.1%}; other tables {np.mean(at):.1%}, "
              f"{np.sum(fa > 1.0)} of {len(rows)} over 1 FA/min ({np.max(fa):.2f} at most), ceiling {np.mean(ceiling):.1%}")
    rows = [row for judged_rows in means.values() for row in judged_rows]
    fa, ratio = np.array(rows)[:, 1], np.array(rows)[:, 3]
    warned = ratio > OUTSIDE_RATIO
    print(f"\nthe out-of-range warning (`evaluate`, over x{OUTSIDE_RATIO:g}): on {warned.sum()} of {len(rows)} judged tables, "
          f"{np.sum(warned & (fa > 1))} of them over 1 FA/min; not on {np.sum(~warned)}, {np.sum(~warned & (fa > 1))} "
          f"of them over 1 FA/min (the largest ratio not warned: x{np.max(ratio[~warned], initial=-np.inf):.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
