"""Local parallelism of `slipviz dataset build`: wall time at 1 and N workers, same data, fresh caches.

    python benchmarks/bench_scale.py [--trials 60] [--workers 2] [--runs 3]

Generates a set once (160x120), then times the real command (a fresh cache each
run, so every recording is decoded), median of --runs, and prints the speed-up
and whether the datasets are byte-identical. Not a test.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def slipviz(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "slipviz", *args], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=60)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    work = Path(tempfile.mkdtemp(prefix="slipviz-scale-"))
    try:
        slipviz("synth", str(work / "bags"), "--trials", str(args.trials), "--seed", "3", "--resolution", "160x120")
        times: dict[int, list[float]] = {1: [], args.workers: []}
        for run in range(args.runs):
            for w in times:  # interleaved, so drifting machine load hits both alike
                cache = work / f"cache{w}"
                shutil.rmtree(cache, ignore_errors=True)
                start = time.perf_counter()
                slipviz("dataset", "build", str(work / "bags"), "-o", str(work / f"ds{w}.npz"), "--cache", str(cache), "--workers", str(w))
                times[w].append(time.perf_counter() - start)
        one, many = statistics.median(times[1]), statistics.median(times[args.workers])
        same = (work / "ds1.npz").read_bytes() == (work / f"ds{args.workers}.npz").read_bytes()
        print(f"dataset build of {args.trials} trials, median of {args.runs} (load average {os.getloadavg()[0]:.2f}):")
        print(f"  1 worker   {one:6.2f} s   ({one / args.trials * 1000:.0f} ms per trial, CLI start and table assembly included)")
        print(f"  {args.workers} workers  {many:6.2f} s   speed-up {one / many:.2f}x; datasets byte-identical: {same}")
        return 0 if same else 1
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
