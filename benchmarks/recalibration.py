"""Members that do not carry over to trials they never saw: the hybrid's policy with and without recalibrating them.

    PYTHONPATH=. python benchmarks/recalibration.py OUT [--trials 60] [--seeds 0,1,2,3] [--gates 1.5,2.0,0]

Generates (into OUT, reused when there) a set of the committed demo set's kind (`synth --demo`'s settings: both
cameras, F/T, microphone, one failed trial in twelve excluded) with ``--trials`` trials, enough that `slipviz
train --detector hybrid` tunes its policy on 4-fold out-of-fold scores (the committed 24 are tuned on their
validation trials). For each seed: the hybrid fitted as `train` fits it, its members' out-of-fold surprises,
then the policy tuned on them (tail estimate, margin 0.5, <= 1 false alarm a minute) with the members
recalibrated on them (`fusion.out_of_fold_recalibrators`) at each gate (``none``: no member, the policy before
recalibration; ``0``: every member; the library's gate is `RECALIBRATE_ABOVE`), and counted on the test trials:
drops within 0.5 s and false alarms per minute, the policy, each member's out-of-fold tail scale. Not a test.
Figures: docs/learning-from-labels.md, "Members that do not carry over".
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

import numpy as np

from slipviz.evaluation.experiment import TrainConfig, fit_detector, out_of_fold_scores
from slipviz.evaluation.policy import Episodes, tune
from slipviz.evaluation.split import make_split
from slipviz.features.dataset import assemble, load_trials
from slipviz.features.modalities import PAPER_MODALITIES
from slipviz.labels.store import LabelStore
from slipviz.model.fusion import RECALIBRATE_ABOVE, apply_rule, out_of_fold_recalibrators, recalibrated
from slipviz.recordings.source import find_recordings
from slipviz.recordings.synth.generate import DEMO_FORMAT, DEMO_PARAMS, generate_set, plan_trials

FOLDS = 4


def demo_like_set(out: Path, trials: int):
    """The demo set's plan with more trials (its seed, settings and failed share), its failed trials excluded."""
    from slipviz.demo import LABELS_NAME, exclude_failed

    plan = plan_trials(trials, seed=2021, failed_fraction=1 / 12, params=DEMO_PARAMS)
    if not (out / "manifest.json").exists():
        generate_set(out, plan, DEMO_FORMAT, workers=0, command=f"benchmarks/recalibration.py {out} --trials {trials}")
    if not (out / LABELS_NAME).exists():
        exclude_failed(out / LABELS_NAME, plan)
    paths = find_recordings([out])
    labels = LabelStore(out / LABELS_NAME).overrides()
    return assemble(load_trials(paths, cache_dir=out / ".cache"), labels, PAPER_MODALITIES)


def one_seed(table, seed: int, gates: list[str]) -> list[str]:
    split = make_split(table, "trial", seed)
    config = TrainConfig(seed=seed, max_epochs=20, detector="hybrid")
    detector = fit_detector(table, split, config, PAPER_MODALITIES)
    sub = table.with_modalities(detector.modalities)
    rows, surprises = out_of_fold_scores(sub, split, config, detector, FOLDS, members=True)
    tid, tdrop = sub.trial_id[rows], sub.t_drop_s[rows]
    normal = Episodes(tid, tdrop).normal
    test = split.test & ((sub.label == 0) | (sub.label == 1))
    ttid = sub.trial_id[test]
    tests = detector.member_surprises({m: v[test] for m, v in sub.features.items()}, ttid)
    counted = Episodes(ttid, sub.t_drop_s[test])
    scales = out_of_fold_recalibrators(surprises, normal, above=-1.0)  # every member, for its tail scale
    lines = [f"seed {seed}: rule {detector.rule_}; out-of-fold tail scale " +
             ", ".join(f"{m} {c.beta:.2f}" for m, c in scales.items())]
    for gate in gates:
        again = {} if gate == "none" else out_of_fold_recalibrators(surprises, normal, above=float(gate))
        policy = tune(apply_rule(detector.rule_, recalibrated(surprises, again), detector.novelty_share), tid, tdrop,
                      budget_per_min=1.0, estimate="tail", margin=0.5).policy
        at = counted.count(policy.alarms(apply_rule(detector.rule_, recalibrated(tests, again), detector.novelty_share),
                                         ttid))
        lines.append(f"  gate {gate:>4s}: {at.detected:2d}/{at.drops} drops, {at.false_alarms_per_min:5.2f} FA/min  "
                     f"{policy.describe()}  recalibrated: {', '.join(again) or 'none'}")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--trials", type=int, default=60)
    parser.add_argument("--seeds", default="0,1,2,3")
    parser.add_argument("--gates", default=f"none,{RECALIBRATE_ABOVE:g},2.0,0",
                        help="'none' (no member recalibrated), or the tail scale above which a member is")
    args = parser.parse_args()
    warnings.simplefilter("ignore")
    table = demo_like_set(args.out, args.trials)
    print(f"{args.out}: {len(np.unique(table.trial_id))} trials; library gate {RECALIBRATE_ABOVE:g}", flush=True)
    for seed in map(int, args.seeds.split(",")):
        for line in one_seed(table, seed, args.gates.split(",")):
            print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
