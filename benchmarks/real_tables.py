"""Before / after on the authors' real F/T + microphone tables (../shared/real/hsr_yoo2021): one table.

    PYTHONPATH=. python benchmarks/real_tables.py [--root ../shared/real/hsr_yoo2021] [--files 0,1,2,3]
        [--no-pooled] [--protocols trial,paper] [--sets ft,mic,ft+mic] [--seed 0] [--budget 1.0]
        [--recipe default|paper|rapp] [--no-after]
    PYTHONPATH=. python benchmarks/real_tables.py --detectors paper,learned,hybrid --sets ft+mic --seeds 0,1 [--baseline]

With --detectors: each kind exactly as `slipviz train --detector KIND` trains it (split by trial, alarm policy
tuned on the validation trials), its test figures beside the validation false alarms per minute. With --baseline
(F/T + mic only), after them the issue's baseline (benchmarks/learning_curve.py: gradient-boosted trees on weight +
13 MFCC with per-trial causal context, its threshold tuned on the same validation trials) on the same split,
counted by the same code.

For every table (each file, and the files pooled) x split protocol x sensor set:

* before: today's SlipDetector defaults (bottleneck 100, batch 7000, 20 epochs), or the named ``--recipe``,
  threshold = 90 % quantile of the validation NAP, alarm = every tick over it
  (false alarms = alarm onsets before the drop, as metrics.trial_events counts them);
* after: `slipviz.model.fusion.FusedDetector` (each sensor alone, plus the
  early-fused one for F/T+mic; calibrated tail surprises; rule chosen on the
  validation trials) with the recommended recipe (`AFTER_PARAMS`), and an
  `AlarmPolicy` tuned on the validation trials to the false-alarm budget.

With --detectors hybrid, each row is followed by the training summary's line on what its NAP channel did on the
scores its policy was tuned on (evaluation/nap_channel.py).

Columns: frame AUROC / AP on the test rows; at the policy, drops detected within
0.5 s, median / p90 delay (s after the drop), false alarms per minute of normal
operation and the minutes counted over; "@1FA" = the best detection reachable on
the test trials within 1 false alarm / min (an oracle policy tuned on the test
trials themselves, to show the ceiling; never used to choose anything).
Event columns need whole trials: the paper's per-sample protocol gets frame
metrics only. Same seed for before and after. Not a test; skips cleanly when the
tables are absent. Never writes anything derived from the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from sklearn.metrics import average_precision_score, roc_auc_score

from slipviz.evaluation.experiment import TrainConfig, fit_detector
from slipviz.evaluation.metrics import event_summary, trial_events
from slipviz.evaluation.policy import AlarmPolicy, Episodes, detection_at_budget, tune
from slipviz.evaluation.split import make_split
from slipviz.evaluation.threshold import tuning_and_test_masks
from slipviz.features.dataset import FeatureTable, concat_tables, table_from_authors
from slipviz.model.defaults import RECIPES
from slipviz.model.fusion import FusedDetector

ROOT = Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "hsr_yoo2021"
SETS = {"ft": ("ft",), "mic": ("mic",), "ft+mic": ("ft", "mic")}
#: The recommended recipe (see the report of issue 14): per sensor, the training recipe is chosen on the
#: validation trials between the paper's widths (bottleneck 100, expanding below 100 inputs) and widths that
#: shrink from the input (bottleneck None); both with today's batch 7000 (a trained batch 256 lost on every
#: real member, see the report).
AFTER_PARAMS: dict = {}
AFTER_RECIPES = {"paper": {"bottleneck": 100}, "auto": {"bottleneck": None}}


def authors_tables(root: Path, at_least: int) -> dict[str, FeatureTable] | None:
    """The authors' data_sum*.csv tables under ``root`` by name (warnings off), or None (a skip line printed) when
    there are fewer than ``at_least``: the benchmarks that hold tables out skip cleanly where they are absent."""
    paths = sorted(root.glob("data_sum*.csv"))
    if len(paths) < at_least:
        print(f"skipped: fewer than {at_least} real tables under {root}")
        return None
    warnings.simplefilter("ignore")
    return {p.stem: table_from_authors(p) for p in paths}


def pooled(tables: list[FeatureTable]) -> FeatureTable:
    """Concatenate tables; trial ids get the file index so trials of different files never merge."""
    return concat_tables([
        dataclasses.replace(t, trial_id=np.array([f"{i}:{x}" for x in t.trial_id]),
                            drop_sources={f"{i}:{k}": v for k, v in t.drop_sources.items()})
        for i, t in enumerate(tables)])


def rows(table: FeatureTable, mask: np.ndarray, mods) -> dict:
    return {m: table.features[m][mask] for m in mods}


def events(alarm, table, mask, counted_as_pulses: bool) -> dict:
    ev = trial_events(table.trial_id[mask], table.t_drop_s[mask], table.label[mask], alarm)
    summary = event_summary(ev)
    delays = np.array([e.delay_s for e in ev if e.detected])
    summary["delay_p90_s"] = float(np.quantile(delays, 0.9)) if len(delays) else float("nan")
    summary["normal_min"] = sum(e.normal_s for e in ev) / 60.0
    return summary


def at_budget(score, table, mask, budget) -> float:
    return detection_at_budget(score, table.trial_id[mask], table.t_drop_s[mask], budget).detection_rate


def one(table: FeatureTable, protocol: str, set_name: str, seed: int, budget: float, after_params: dict,
        context_lag: int | None, recipe: str = "default", after: bool = True) -> list[dict]:
    mods = SETS[set_name]
    split = make_split(table, protocol, seed)
    tuning, test = tuning_and_test_masks(table, split)
    whole_trials = protocol == "trial"
    label = table.label[test]
    out = []

    # ---- before: today's defaults, one tick over the 90 % quantile = an alarm
    started = time.perf_counter()
    det = fit_detector(table, split, TrainConfig(seed=seed, recipe=recipe), mods)
    score = det.score_samples(rows(table, test, mods))
    entry = {"variant": "before", "auroc": roc_auc_score(label, score), "ap": average_precision_score(label, score)}
    if whole_trials:
        alarm = score > det.threshold_
        entry.update(events(alarm, table, test, False))
        entry["policy"] = f"1 of 1 over q90 ({det.threshold_:.3g})"
        entry["at_1fa"] = at_budget(score, table, test, 1.0)
    entry["seconds"] = time.perf_counter() - started
    entry["variant"] = "before" if recipe == "default" else recipe
    out.append(entry)
    if not after:
        return out

    # ---- after: fusion + recipe + tuned policy
    started = time.perf_counter()
    fused = FusedDetector(modalities=mods, seed=seed, context_lag=context_lag, context_modality="ft" if context_lag else None, recipes=AFTER_RECIPES, **after_params)
    fused.fit(
        rows(table, split.train, mods), rows(table, split.val, mods),
        tune_features=rows(table, tuning, mods), tune_label=table.label[tuning],
        trial_id=table.trial_id[split.train], val_trial_id=table.trial_id[split.val],
        tune_trial_id=table.trial_id[tuning],
    )
    score = fused.score_samples(rows(table, test, mods), trial_id=table.trial_id[test])
    entry = {"variant": "after", "auroc": roc_auc_score(label, score), "ap": average_precision_score(label, score),
             "rule": fused.rule_ + " " + ",".join(f"{k}={v}" for k, v in fused.member_recipe_.items())}
    if whole_trials:
        tune_score = fused.score_samples(rows(table, tuning, mods), trial_id=table.trial_id[tuning])
        tuned = tune(tune_score, table.trial_id[tuning], table.t_drop_s[tuning], budget)
        alarm = tuned.policy.alarms(score, table.trial_id[test])
        entry.update(events(alarm, table, test, True))
        entry["policy"] = tuned.policy.describe()
        entry["tradeoff"] = tuned.format_table()
        entry["val"] = tuned.counts.as_dict()
        entry["at_1fa"] = at_budget(score, table, test, 1.0)
    entry["seconds"] = time.perf_counter() - started
    out.append(entry)
    return out


def product(table: FeatureTable, kind: str, set_name: str, seed: int, budget: float) -> tuple[dict, tuple]:
    """`slipviz train --detector KIND` as it runs (split by trial, policy tuned on validation), its test figures,
    and (result, split) for a baseline on the same test rows."""
    from slipviz.evaluation.experiment import run

    started = time.perf_counter()
    config = TrainConfig(seed=seed, detector=kind, max_false_alarms_per_min=budget,
                         fusion="late" if kind == "hybrid" else "early")
    detector, result, split = run(table, config, SETS[set_name])
    return figures_of(result, kind, budget, started, getattr(detector, "rule_", "")), (result, split)


def figures_of(result, kind: str, budget: float, started: float, rule: str = "") -> dict:
    """A test Result's row: frame AUROC / AP, the drops and false alarms at its policy, the ceiling."""
    at = result.policy_events() or {}
    ceiling = result.detection_at_budget(budget) or {}
    tuning = result.extra.get("policy_tuning", {}).get("validation", {})
    return {"variant": kind, "auroc": result.metrics()["auroc"], "ap": result.metrics()["auprc_ap"], **at,
            "at_1fa": ceiling.get("detection_rate"), "val_fa": tuning.get("false_alarms_per_min"),
            "policy": at.get("policy", ""), "rule": rule,
            "nap_channel": result.extra.get("nap_channel", {}).get("line"), "seconds": time.perf_counter() - started}


def fmt(x, spec=".3f"):
    return "   -" if x is None or (isinstance(x, float) and np.isnan(x)) else format(x, spec)


def detector_line(name: str, seed: int, set_name: str, kind: str, e: dict) -> str:
    return (f"{name:12s} {seed:4d} {set_name:7s} {kind:8s} {fmt(e['auroc'])} {fmt(e['ap'])} "
            f"{fmt(e.get('detection_rate'), '6.1%')} {fmt(e.get('delay_median_s'), '5.2f')} "
            f"{fmt(e.get('false_alarms_per_min'), '6.2f')} {fmt(e.get('val_fa'), '6.2f')} "
            f"{fmt(e.get('normal_min'), '5.1f')} {fmt(e.get('at_1fa'), '6.1%')} {e['seconds']:5.1f}  "
            f"{e['policy']} {e['rule']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT)
    parser.add_argument("--files", default="0,1,2,3")
    parser.add_argument("--no-pooled", action="store_true")
    parser.add_argument("--protocols", default="trial,paper")
    parser.add_argument("--sets", default="ft,mic,ft+mic")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget", type=float, default=1.0)
    parser.add_argument("--context-lag", type=int, default=None, help="add a causal F/T-relative member (ticks)")
    parser.add_argument("--tradeoff", action="store_true", help="print the validation trade-off table of each after row")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--recipe", default="default", choices=sorted(RECIPES),
                        help="training recipe of the 'before' rows (model/defaults.py RECIPES)")
    parser.add_argument("--no-after", action="store_true", help="only the 'before' rows (compare recipes quickly)")
    parser.add_argument("--detectors", default=None,
                        help="instead of before/after: `slipviz train --detector` kinds as they run, e.g. "
                             "paper,learned,hybrid (split by trial), with the validation FA/min beside the test's")
    parser.add_argument("--seeds", default=None, help="comma-separated split seeds (default: --seed)")
    parser.add_argument("--baseline", action="store_true",
                        help="with --detectors and ft+mic: the issue's HGB baseline on the same splits")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore")
    paths = [args.root / f"data_sum{i}.csv" for i in args.files.split(",")]
    if not all(p.exists() for p in paths):
        print(f"real tables not found under {args.root}; skipped")
        return
    tables = {p.stem: table_from_authors(p) for p in paths}
    if not args.no_pooled and len(tables) > 1:
        tables["pooled"] = pooled(list(tables.values()))
    header = (f"{'table':12s} {'split':5s} {'sensors':7s} {'variant':7s} {'AUROC':>6s} {'AP':>6s} {'det.5s':>6s} "
              f"{'med s':>5s} {'p90 s':>5s} {'FA/min':>6s} {'min':>5s} {'@1FA':>6s} {'s':>5s}  policy / rule")
    if args.detectors:
        seeds = [int(x) for x in (args.seeds or str(args.seed)).split(",")]
        print(f"{'table':12s} {'seed':4s} {'sensors':7s} {'detector':8s} {'AUROC':>6s} {'AP':>6s} {'det.5s':>6s} "
              f"{'med s':>5s} {'FA/min':>6s} {'val FA':>6s} {'min':>5s} {'@1FA':>6s} {'s':>5s}  policy / rule", flush=True)
        if args.baseline:
            sys.path.insert(0, str(Path(__file__).resolve().parent))
            from learning_curve import baseline, baseline_features
        baseline_x: dict[str, np.ndarray] = {}
        for seed in seeds:
            for name, table in tables.items():
                for set_name in args.sets.split(","):
                    for kind in args.detectors.split(","):
                        e, (result, split) = product(table, kind, set_name, seed, args.budget)
                        print(detector_line(name, seed, set_name, kind, e), flush=True)
                        if e["nap_channel"]:
                            print(f"{'':12s} {e['nap_channel']}", flush=True)
                    if args.baseline and set_name == "ft+mic":
                        started = time.perf_counter()
                        if name not in baseline_x:  # the same inputs at every seed
                            baseline_x[name] = baseline_features(table)
                        b = figures_of(baseline(baseline_x[name], table, split, seed, result), "baseline",
                                       args.budget, started)
                        print(detector_line(name, seed, set_name, "baseline", b), flush=True)
        return
    print(header, flush=True)
    for name, table in tables.items():
        for protocol in args.protocols.split(","):
            for set_name in args.sets.split(","):
                for e in one(table, protocol, set_name, args.seed, args.budget, AFTER_PARAMS, args.context_lag,
                             args.recipe, not args.no_after):
                    print(f"{name:12s} {protocol:5s} {set_name:7s} {e['variant']:7s} {fmt(e['auroc'])} {fmt(e['ap'])} "
                          f"{fmt(e.get('detection_rate'), '6.1%')} {fmt(e.get('delay_median_s'), '5.2f')} "
                          f"{fmt(e.get('delay_p90_s'), '5.2f')} {fmt(e.get('false_alarms_per_min'), '6.2f')} "
                          f"{fmt(e.get('normal_min'), '5.1f')} {fmt(e.get('at_1fa'), '6.1%')} {e['seconds']:5.1f}  "
                          f"{e.get('policy', '')} {e.get('rule', '')}", flush=True)
                    if args.tradeoff and "tradeoff" in e:
                        print("    validation trade-off:\n    " + e["tradeoff"].replace("\n", "\n    "), flush=True)


if __name__ == "__main__":
    sys.exit(main())
