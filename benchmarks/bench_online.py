"""Online detector latency and throughput (prints a table; not a test).

    PYTHONPATH=. python benchmarks/bench_online.py [--trials 2] [--model M.slipviz] [--threads 1]

Generates `--trials` default-size trials (160x120 cameras, 5.5 s), trains a
paper-size detector on them briefly (or loads --model), then replays them
through the online detector at real time (speed 1.0) and as fast as
possible. Latency per tick runs from the arrival of the message that
completed the tick (before it is decoded) to its score. The paper reports
29.3 ms per sample (12.0 integration + 2.7 autoencoder + 14.6 NAP).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from slipviz.features.dataset import assemble, load_trials
from slipviz.model.pipeline import SlipDetector
from slipviz.online import latency_percentiles, replay
from slipviz.recordings.synth.generate import plan_trials, write_trial

PAPER_MS = 29.3
TARGET_P99_MS = 10.0


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=2)
    parser.add_argument("--model", type=Path, default=None, help="a trained detector; default: train a paper-size one briefly")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        specs = plan_trials(args.trials, objects=["book", "cookies"], seed=11)
        bags = [out / write_trial(spec, out, "ros2-mcap").path for spec in specs]
        if args.model is not None:
            model = SlipDetector.load(args.model)
        else:
            table = assemble(load_trials(bags))
            model = SlipDetector(max_epochs=2).fit(table.features, table.features)  # paper widths, bottleneck 100
        # the model alone on one row, for the split
        one = {m: v[:1] for m, v in assemble(load_trials(bags[:1]), None, model.modalities).features.items()}
        for _ in range(10):
            model.score_samples(one)
        started = time.perf_counter()
        for _ in range(200):
            model.score_samples(one)
        model_ms = (time.perf_counter() - started) / 200 * 1e3

        real = replay(bags, model, speed=1.0)
        fast = replay(bags, model, speed=None)

    def row(name: str, results) -> tuple[str, dict, float, float]:
        lat = latency_percentiles([t.latency_ns for r in results for t in r.ticks])
        ticks = sum(len(r.ticks) for r in results)
        wall = sum(r.wall_s for r in results)
        bag = sum(r.bag_s for r in results)
        return name, lat, ticks / wall, bag / wall

    rows = [row("real time (speed 1.0)", real), row("as fast as possible", fast)]
    print(f"online detector, {args.trials} trials, torch threads {args.threads}, "
          f"model {model.n_features_in_} inputs, scoring one row alone {model_ms:.2f} ms")
    print(f"{'replay':24} {'ticks':>6} {'median ms':>10} {'p99 ms':>8} {'max ms':>8} {'ticks/s':>9} {'x real time':>12}")
    for name, lat, rate, speedup in rows:
        print(f"{name:24} {lat['count']:6d} {lat['median_ms']:10.2f} {lat['p99_ms']:8.2f} {lat['max_ms']:8.2f} {rate:9.1f} {speedup:12.1f}")
    print(f"{'paper (per sample)':24} {'':6} {PAPER_MS:10.1f}")
    p99 = rows[0][1]["p99_ms"]
    print(f"target p99 < {TARGET_P99_MS:.0f} ms at real time: {'met' if p99 < TARGET_P99_MS else 'NOT met'} ({p99:.2f} ms)")
    stale = sum(r.counters.stale_ticks for r in real)
    print(f"stale ticks at real time: {stale} of {rows[0][1]['count']}; forced: {sum(r.counters.forced_ticks for r in real)}")


if __name__ == "__main__":
    main()
