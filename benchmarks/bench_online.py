"""Online detector latency per tick, where it goes, and what computing ahead, batching and lazy frames save (not a test).

    PYTHONPATH=. python benchmarks/bench_online.py [--trials 2] [--model M.slipviz ...] [--threads 1] [--runs 3]
        [--no-paper] [--no-real-time]

Generates `--trials` default-size trials (160x120 cameras, 5.5 s) and replays
them through the online detector at real time (speed 1.0) and as fast as
possible, `--runs` times, interleaved, with

- the model of --model (default: a paper-size detector trained briefly on the
  trials), and the paper-scale detector of bench_detector.py (1728 inputs,
  AE 1728-1402-1076-751-425-100, 5382 NAP components: the rank at 30.8 K
  training rows; untrained weights, which do not change the cost);
- the online detector as it was ("before": compute_ahead=False, every row,
  e.g. the MFCC, computed at its tick; batch_ticks=False, the ticks one push
  completes scored one after the other; lazy_images=False, the frame that
  completes a tick decoded before it): the baseline, timed in the same runs;
  with rows computed ahead and batches ("ahead+batch"); with frames decoded
  after the ticks they complete ("+lazy"); with the ticks that wait on a
  stalled camera scored ahead while it is overdue ("+stall",
  speculate_after_ns: the ticks a resuming camera completes together then
  wait for the newest of them alone); with each camera frame integrated (its
  conv branch run) once it has arrived ("+frames", integrate_ahead: a tick's
  score runs the autoencoder and NAP only: the detector as it is); and with
  a fused model's widest member scored on a second thread while the others
  score ("+members", the opt-in parallel_members; no change for a model
  without members). "+frames" is the default.

Latency per tick runs from the arrival of the message that completed the
tick (before it is deserialised and decoded) to its score. Each figure is the
median over the runs; ratios are against "model alone" (one row scored back
to back, its camera frames integrated in the call: the floor of a tick that
integrates them at its score, so "+frames" can go below it) measured in the same run. CPU ms
per tick is the replay thread's CPU time over the ticks ("+members": without the
worker thread's share): work, which the load
of other processes inflates less than wall time. The load average is printed
before and after. The paper reports 29.3 ms per sample (12.0 integration +
2.7 autoencoder + 14.6 NAP).

The stage table splits a tick's latency (slipviz.online.STAGES), and splits
"score" further in one extra as-fast-as-possible run with timers on the
model: each integration branch (the random conv network per modality) and
the autoencoder + NAP.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from slipviz.features.dataset import assemble, load_trials
from slipviz.model.pipeline import SlipDetector
from slipviz.online import STAGES, replay
from slipviz.recordings.synth.generate import plan_trials, write_trial

PAPER_MS = 29.3
TARGET_P99_MS = 10.0
#: the online detector's defaults, which the target is judged on
DEFAULT_CONFIG = "+frames"
#: online detector options compared, the baseline (the detector before them) first
CONFIGS: dict[str, dict] = {
    "before": dict(compute_ahead=False, batch_ticks=False, lazy_images=False, speculate_after_ns=None, integrate_ahead=False, parallel_members=False),
    "ahead+batch": dict(compute_ahead=True, batch_ticks=True, lazy_images=False, speculate_after_ns=None, integrate_ahead=False, parallel_members=False),
    "+lazy": dict(compute_ahead=True, batch_ticks=True, lazy_images=True, speculate_after_ns=None, integrate_ahead=False, parallel_members=False),
    "+stall": dict(compute_ahead=True, batch_ticks=True, lazy_images=True, integrate_ahead=False, parallel_members=False),
    "+frames": dict(compute_ahead=True, batch_ticks=True, lazy_images=True, parallel_members=False),
    "+members": dict(compute_ahead=True, batch_ticks=True, lazy_images=True, parallel_members=True),
}


def load() -> str:
    return "load %.2f %.2f %.2f" % os.getloadavg()


def model_alone_ms(model, row: dict, n: int = 60) -> float:
    """Median ms of one row scored alone; a model with history (learned windows) pushes the row into a trial's
    history first, as the online detector does every tick."""
    history = model.history_stream()

    def score() -> None:
        model.score_samples(row, **(history.push(row) if history is not None else {}))

    for _ in range(5):
        score()
    times = []
    for _ in range(n):
        started = time.perf_counter_ns()
        score()
        times.append(time.perf_counter_ns() - started)
    return float(np.median(times)) / 1e6


def one_replay(bags, model, speed, config: str) -> dict:
    cpu = time.thread_time()
    results = replay(bags, model, speed=speed, **CONFIGS[config])
    cpu = time.thread_time() - cpu
    ticks = [t for r in results for t in r.ticks]
    lat = np.array([t.latency_ns for t in ticks], np.float64) / 1e6
    stages = {s: np.array([t.stages.get(s, 0) for t in ticks], np.float64) / 1e6 for s in STAGES}
    return {
        "ticks": len(ticks), "median": float(np.median(lat)), "p95": float(np.percentile(lat, 95)),
        "p99": float(np.percentile(lat, 99)), "max": float(lat.max()), "cpu_per_tick": cpu * 1e3 / len(ticks),
        "stage_median": {s: float(np.median(v)) for s, v in stages.items()},
        "stage_mean": {s: float(np.mean(v)) for s, v in stages.items()},
        "stage_p99": {s: float(np.percentile(v, 99)) for s, v in stages.items()},
        "alarms": [bool(t.alarm) for t in ticks], "scores": np.array([t.score for t in ticks]),
        "forced": sum(r.counters.forced_ticks for r in results), "stale": sum(r.counters.stale_ticks for r in results),
        "ahead": sum(r.counters.speculated_ticks for r in results), "ahead_used": sum(r.counters.speculations_used for r in results),
        "blocks_ahead": sum(r.counters.blocks_ahead for r in results), "blocks_used": sum(r.counters.blocks_used for r in results),
    }


def score_split(bags, model) -> dict[str, float]:
    """Mean ms per tick of each integration branch and of the autoencoder + NAP (one fast replay, timers on)."""
    spent: dict[str, list[int]] = defaultdict(list)
    handles = []
    for name, branch in model.integration_.branches.items():
        handles.append(branch.register_forward_pre_hook(lambda m, a, name=name: spent[f"_{name}"].append(time.perf_counter_ns())))
        handles.append(branch.register_forward_hook(
            lambda m, a, o, name=name: spent[f"integration: {name} conv"].append(time.perf_counter_ns() - spent[f"_{name}"][-1])))
    detector = model.detector_
    inner = detector.score_samples

    def timed(*args, **kwargs):
        started = time.perf_counter_ns()
        try:
            return inner(*args, **kwargs)
        finally:
            spent["autoencoder + NAP"].append(time.perf_counter_ns() - started)

    detector.score_samples = timed
    try:
        results = replay(bags, model, speed=None, **CONFIGS["+stall"])  # every branch inside the tick's score
    finally:
        del detector.score_samples
        for handle in handles:
            handle.remove()
    ticks = [t for r in results for t in r.ticks]
    n = len(ticks)
    out = {k: sum(v) / 1e6 / n for k, v in spent.items() if not k.startswith("_")}
    out["score (the stage)"] = float(np.mean([t.stages["score"] for t in ticks])) / 1e6
    return out


def median_of(runs: list[dict], key: str, sub: str | None = None) -> float:
    return float(np.median([r[key][sub] if sub else r[key] for r in runs]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=2)
    parser.add_argument("--model", type=Path, nargs="+", default=None,
                        help="trained detectors, timed in the same runs (e.g. one trained with --precision float16 "
                             "beside its float32 twin); default: train a paper-size one briefly")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--no-paper", action="store_true", help="skip the paper-scale detector")
    parser.add_argument("--no-real-time", action="store_true", help="only as fast as possible (quicker)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(f"start: {load()}")
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        specs = plan_trials(args.trials, objects=["book", "cookies"], seed=11)
        bags = [out / write_trial(spec, out, "ros2-mcap").path for spec in specs]
        if args.model is not None:
            from slipviz.model.contract import load_model

            models = {f"{path.parent.name[:18]}/{path.stem[:18]}": load_model(path) for path in args.model}
        else:
            table = assemble(load_trials(bags))
            models = {"trained briefly (2 epochs)": SlipDetector(max_epochs=2).fit(table.features, table.features)}
        if not args.no_paper:
            import sys

            sys.path.insert(0, str(Path(__file__).parent))
            from bench_detector import paper_shaped_detector

            models["paper scale (bench_detector)"] = paper_shaped_detector()
        any_model = next(iter(models.values()))
        one = {m: v[:1] for m, v in assemble(load_trials(bags[:1]), None, any_model.modalities).features.items()}

        speeds = [("as fast as possible", None)] + ([] if args.no_real_time else [("real time", 1.0)])
        runs: dict[tuple, list[dict]] = defaultdict(list)
        alone: dict[str, list[float]] = defaultdict(list)
        for _ in range(args.runs):  # interleaved: every configuration once per run
            for name, model in models.items():
                alone[name].append(model_alone_ms(model, one))
                for mode, speed in speeds:
                    for config in CONFIGS:
                        runs[(name, mode, config)].append(one_replay(bags, model, speed, config))
        # the stage split times a SlipDetector's own parts (integration branches, autoencoder, NAP)
        splits = {name: score_split(bags, model) for name, model in models.items() if isinstance(model, SlipDetector)}
    print(f"end:   {load()}  (2 cores here; other processes share them)")
    print(f"online detector, {args.trials} trials, torch threads {args.threads}, medians of {args.runs} runs; "
          f"'x alone' = ratio to the model scoring one row alone in the same runs; paper: {PAPER_MS} ms per sample")

    head = f"{'model':30} {'replay':20} {'online':11} {'ticks':>5} {'median':>7} {'p95':>7} {'p99':>7} {'max':>7} {'x alone':>8} {'p99 x':>6} {'CPU/tick':>9}"
    print("\nlatency per tick, ms")
    print(head)
    for name in models:
        a = float(np.median(alone[name]))
        print(f"{name:30} {'model alone (1 row)':20} {'':9} {'':5} {a:7.2f}")
        for mode, _ in speeds:
            for config in CONFIGS:
                rs = runs[(name, mode, config)]
                med, p99 = median_of(rs, "median"), median_of(rs, "p99")
                print(f"{name:30} {mode:20} {config:11} {rs[0]['ticks']:5d} {med:7.2f} "
                      f"{median_of(rs, 'p95'):7.2f} {p99:7.2f} {median_of(rs, 'max'):7.2f} {med / a:8.2f} {p99 / a:6.2f} "
                      f"{median_of(rs, 'cpu_per_tick'):9.2f}")
    print("\nstages of a tick (slipviz.online.STAGES), ms: median / mean per tick")
    print(f"{'model':30} {'replay':20} {'online':11} " + " ".join(f"{s:>13}" for s in STAGES))
    for name in models:
        for mode, _ in speeds:
            for config in CONFIGS:
                rs = runs[(name, mode, config)]
                cells = [f"{median_of(rs, 'stage_median', s):6.2f}/{median_of(rs, 'stage_mean', s):6.2f}" for s in STAGES]
                print(f"{name:30} {mode:20} {config:11} " + " ".join(f"{c:>13}" for c in cells))
    print("\nthe score stage split (one as-fast-as-possible replay, timers on the model), mean ms per tick")
    for name, split in splits.items():
        print(f"{name:30} " + "; ".join(f"{k} {v:.2f}" for k, v in split.items()))

    # the same alarms whatever the options (scores equal to float rounding: a batch rounds as offline does)
    for name in models:
        for mode, _ in speeds:
            base = runs[(name, mode, "before")][0]
            for config in list(CONFIGS)[1:]:
                new = runs[(name, mode, config)][0]
                same = base["alarms"] == new["alarms"]
                diff = float(np.max(np.abs(new["scores"] - base["scores"]) / np.maximum(np.abs(base["scores"]), 1e-12)))
                print(f"{name:30} {mode:20} {config} vs before: same alarms {same}, scores within {diff:.1e} relative")
    main_model = next(iter(models))
    rt = runs.get((main_model, "real time", DEFAULT_CONFIG))
    if rt:
        p99 = median_of(rt, "p99")
        print(f"target p99 < {TARGET_P99_MS:.0f} ms at real time ({main_model}): {'met' if p99 < TARGET_P99_MS else 'NOT met'} "
              f"({p99:.2f} ms at {load()})")
        print(f"forced ticks at real time: {rt[0]['forced']} of {rt[0]['ticks']} (the synthetic cameras stall: the ticks "
              f"waiting on a stalled one come out together when it resumes); scored ahead while a camera was overdue: "
              f"{rt[0]['ahead']}, of which {rt[0]['ahead_used']} used (rows unchanged at completion); camera frames "
              f"integrated ahead: {rt[0]['blocks_ahead']}, camera blocks found ready at their ticks: {rt[0]['blocks_used']} "
              f"of {len(getattr(models[main_model], 'image_modalities_', ())) * rt[0]['ticks']}")


if __name__ == "__main__":
    main()
