"""Generator speed at 160x120: trials/s for a small set, extrapolated to the paper's 960 trials.

    python benchmarks/bench_synth.py [--trials 16] [--workers 2] [--format ros2-mcap] [--full]

--full really generates 960 trials (about 10 repeats of 8 objects x 4 patterns x 3
conditions) and reports the measured time; without it the figure is extrapolated.
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from slipviz.recordings.synth.generate import generate_set, plan_trials
from slipviz.recordings.synth.params import SynthParams


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--trials", type=int, default=16)
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--format", default="ros2-mcap")
    parser.add_argument("--full", action="store_true", help="generate all 960 trials")
    args = parser.parse_args()
    n = 960 if args.full else args.trials
    params = SynthParams(width=160, height=120)
    specs = plan_trials(n, seed=0, params=params)
    out = Path(tempfile.mkdtemp(prefix="bench_synth_"))
    try:
        one = time.perf_counter()
        generate_set(out / "one", specs[:1], args.format, workers=1)  # warm-up: imports, asset decoding
        one = time.perf_counter() - one
        start = time.perf_counter()
        manifest = generate_set(out / "set", specs, args.format, workers=args.workers)
        elapsed = time.perf_counter() - start
    finally:
        shutil.rmtree(out, ignore_errors=True)
    rate = n / elapsed
    per_trial_core = elapsed * args.workers / n
    size = manifest["total_bytes"] / n / 1e6
    print(f"format {args.format}, 160x120, 30 Hz cameras, {args.workers} workers, first trial {one:.2f} s")
    print(f"{n} trials in {elapsed:.1f} s: {rate:.2f} trials/s, {per_trial_core:.2f} s per trial per core, {size:.2f} MB per trial")
    if not args.full:
        print(f"960 trials extrapolated: {960 / rate / 60:.1f} min, {960 * size / 1e3:.1f} GB (target < 15 min)")


if __name__ == "__main__":
    main()
