"""False alarms per hour of normal carrying, at each model's stored alarm policy: the paper's detector and the hybrid.

    PYTHONPATH=. python benchmarks/fa_per_hour.py OUT [--train-trials 120] [--hours 1.0] [--trial-s 62] [--seed 0]
        [--detectors paper,hybrid,hybrid@4] [--long-train-trials 30]

Generates (into OUT, reused when there) a training set of short trials with drops, every object, pattern and
condition, and a long run of normal carrying: trials of `--trial-s` seconds in all three conditions whose
gripper opens only at their end, adding up to `--hours` of operation before the drop. Trains the paper's detector
(`slipviz train`, split by trial) and the hybrid (`--detector hybrid`) on the training set, then scores every
tick of the long run with each: false alarms = alarm onsets of the stored policy before the drop, per hour of
that operation, per condition and in all. ``KIND@F`` in --detectors: the alarm policy tuned on out-of-fold scores
of F folds of the training and validation trials (`TrainConfig.policy_folds`; ``@0``: on the validation trials
alone; plain KIND: as `slipviz train` chooses). `--long-train-trials N` trains each detector a second time
(``KIND+long``) with N more trials as long as the long run's (their own seed, so none of the judged hour) beside
the short ones: what "train on trials as long as the robot carries" buys. Not a test.

Then what a lower rate would cost: the stored policy's rule (k of n, refractory) at the lowest threshold whose
false alarms on the long run stay within 60, 10, 3 and 1 per hour, and the drops its own test trials catch there
(within 0.5 s) at that threshold. The threshold is chosen on the long run itself, so these rows say what the
ranking allows, not what a policy tuned on short trials could promise.
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

from dataclasses import replace

import numpy as np

from slipviz.evaluation.experiment import TrainConfig, run
from slipviz.evaluation.nap_channel import false_alarms_by_member
from slipviz.evaluation.policy import Episodes
from slipviz.evaluation.scores import score_table
from slipviz.features.dataset import FeatureTable, build_dataset, concat_tables
from slipviz.model.fusion import recalibration_names
from slipviz.recordings.synth.generate import generate_set, plan_trials
from slipviz.recordings.synth.params import SynthParams

#: small cameras: the detector resizes frames to 32 x 32 anyway, and the generator's time goes into pixels
SMALL = dict(width=64, height=48)


def dataset(folder: Path, specs, cache: Path) -> FeatureTable:
    """The generated trials of `specs` in `folder` (generated once) as a dataset (cached)."""
    if not (folder / "manifest.json").exists():
        generate_set(folder, specs, "ros2-mcap")
    target = folder.with_suffix(".npz")
    if not target.exists():
        build_dataset([folder], cache_dir=cache).save(target)
    return FeatureTable.load(target)


#: false alarms per hour the trade-off rows aim at
RATES_PER_HOUR = (60, 10, 3, 1)


def tradeoff(policy, long_frame: dict, long_ep: Episodes, test_frame: dict, test_ep: Episodes) -> list[tuple]:
    """(rate, threshold, false alarms per hour on the long run, drops caught / drops on the test trials) for each
    rate of RATES_PER_HOUR: the policy's rule at the lowest threshold within that rate on the long run."""
    normal = long_frame["nap"][long_ep.normal]
    candidates = np.unique(np.concatenate([np.quantile(normal, np.linspace(0.9, 1.0, 1001)), [np.nextafter(normal.max(), np.inf)]]))
    hours = long_ep.normal_min / 60
    per_hour = []
    for t in candidates:
        at = replace(policy, threshold=float(t))
        per_hour.append(long_ep.count(at.alarms(long_frame["nap"], long_frame["trial_id"])).false_alarms / hours)
    per_hour = np.array(per_hour)
    out = []
    for rate in RATES_PER_HOUR:
        within = np.flatnonzero(per_hour <= rate)
        t = float(candidates[within[0]])
        test = test_ep.count(replace(policy, threshold=t).alarms(test_frame["nap"], test_frame["trial_id"]))
        out.append((rate, t, float(per_hour[within[0]]), test.detected, test.drops))
    return out


def fired_by(detector, frame: dict, episodes: Episodes) -> str:
    """A fused model's false alarms on the long run by the member whose weighted surprise made the alarm tick."""
    surprises = {k.removeprefix("surprise_"): v for k, v in frame.items() if k.startswith("surprise_")}
    by = false_alarms_by_member(detector.rule_, detector.novelty_share, surprises, frame["policy_alarm"], episodes)
    return ", ".join(f"{name} {n}" for name, n in by.items()) or "none"


def report(name: str, detector, result, trained_on: FeatureTable, long_run: FeatureTable, episodes: Episodes) -> None:
    """One trained detector on the long run: false alarms per condition and in all, which channel raised them, its
    own test trials, and the same rule at lower rates."""
    frame = score_table(detector, long_run)
    for condition in [*sorted(set(long_run.condition.tolist())), "all"]:
        rows = np.ones(len(long_run), bool) if condition == "all" else long_run.condition == condition
        ep = Episodes(long_run.trial_id[rows], long_run.t_drop_s[rows])
        counts = ep.count(frame["policy_alarm"][rows].astype(bool))
        h = ep.normal_min / 60
        print(f"{name:12s} {condition:12s} {h:6.2f} {counts.false_alarms:12d} {counts.false_alarms / h:9.2f}  "
              f"{detector.policy.describe()}", flush=True)
    if detector.has_members:
        print(f"{'':9s} which channel raised them: {fired_by(detector, frame, episodes)}", flush=True)
        print(f"{'':9s} members recalibrated out of fold: {recalibration_names(detector.recalibrators_) or 'none'}",
              flush=True)
    at = result.policy_events() or {}
    print(f"{'':9s} (its own test trials: {at.get('detected')}/{at.get('drops')} drops, "
          f"{at.get('false_alarms_per_min', float('nan')):.2f} FA/min)", flush=True)
    trained = score_table(detector, trained_on)
    test = {key: trained[key][trained["split"] == "test"] for key in ("nap", "trial_id", "t_drop_s")}
    print(f"{'':9s} the same rule at lower rates (threshold chosen on the long run itself; stored: "
          f"{detector.policy.threshold:.4g}):", flush=True)
    for rate, t, got, caught, drops in tradeoff(detector.policy, frame, episodes, test,
                                                 Episodes(test["trial_id"], test["t_drop_s"])):
        print(f"{'':9s}   <= {rate:2d} / h: threshold {t:.4g}, {got:5.2f} / h on the long run, "
              f"test drops {caught}/{drops}", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--train-trials", type=int, default=120)
    parser.add_argument("--hours", type=float, default=1.0)
    parser.add_argument("--trial-s", type=float, default=62.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--detectors", default="paper,hybrid", help="KIND or KIND@FOLDS, comma-separated")
    parser.add_argument("--long-train-trials", type=int, default=0,
                        help="also train each detector with this many long trials beside the short ones")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.out / "cache"
    started = time.perf_counter()
    train = dataset(args.out / "train", plan_trials(args.train_trials, seed=2021 + args.seed,
                                                    params=SynthParams(**SMALL)), cache)
    n_long = max(3, int(np.ceil(args.hours * 3600 / (args.trial_s - 0.5))))
    long_run = dataset(args.out / f"normal-{args.hours:g}h", plan_trials(
        n_long, seed=7000 + args.seed, params=SynthParams(duration_s=args.trial_s, **SMALL)), cache)
    print(f"data: {len(train.trials())} training trials, {len(long_run.trials())} long trials "
          f"({time.perf_counter() - started:.0f} s)", flush=True)
    episodes = Episodes(long_run.trial_id, long_run.t_drop_s)
    hours = episodes.normal_min / 60
    print(f"long run: {hours:.2f} h of normal carrying before the drops, conditions "
          f"{', '.join(sorted(set(long_run.condition.tolist())))}", flush=True)
    print(f"{'detector':12s} {'condition':12s} {'hours':>6s} {'false alarms':>12s} {'per hour':>9s}  policy", flush=True)
    trainings = [("", train)]
    if args.long_train_trials:
        long_train = dataset(args.out / f"long-train-{args.long_train_trials}", plan_trials(
            args.long_train_trials, seed=8000 + args.seed, params=SynthParams(duration_s=args.trial_s, **SMALL)), cache)
        trainings.append(("+long", concat_tables([train, long_train])))
        print(f"also trained with {len(long_train.trials())} trials of {args.trial_s:g} s beside the short ones "
              f"(KIND+long)", flush=True)
    for name in args.detectors.split(","):
        kind, _, folds = name.partition("@")
        for suffix, table in trainings:
            config = TrainConfig(seed=args.seed, detector=kind, policy_folds=int(folds) if folds else None)
            report(name + suffix, *run(table, config)[:2], table, long_run, episodes)
    return 0


if __name__ == "__main__":
    sys.exit(main())
