"""What a tick's wait costs the widest member's score (not a test): back to back against after a pause.

    PYTHONPATH=. python benchmarks/cold_weights.py [--model M.slipviz] [--member early] [--calls 60] [--runs 3]

At real time a tick's score runs after ~100 ms of nothing, and the early member's autoencoder and NAP read
~73 MB of weights, more than this host's 32 MB L3, which other processes and tenants share. This times the
member's score of one row (one torch thread) called back to back (the baseline), after a sleep of 2, 20 and
100 ms (the core idles, the cache is shared meanwhile), and after a 100 ms busy wait (the core stays awake;
only the cache is shared), `--calls` calls each, interleaved over `--runs` runs: the median of the runs' medians
and p90s, and ratios against back to back. The same for float16 and int8 weights (`set_inference_dtype`,
timing only: the member is not refitted, so its scores mean nothing). Figures: docs/online.md.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from live_soak import default_model  # noqa: E402

from slipviz.model.contract import load_model  # noqa: E402

PAUSES: tuple[tuple[str, float, bool], ...] = (("back to back", 0.0, False), ("sleep 2 ms", 0.002, False),
                                               ("sleep 20 ms", 0.02, False), ("sleep 100 ms", 0.1, False),
                                               ("busy 100 ms", 0.1, True))


def timed(score, row: torch.Tensor, pause_s: float, busy: bool, calls: int) -> np.ndarray:
    out = []
    for _ in range(calls):
        if busy:
            end = time.perf_counter() + pause_s
            while time.perf_counter() < end:
                pass
        elif pause_s:
            time.sleep(pause_s)
        started = time.perf_counter_ns()
        score(row)
        out.append((time.perf_counter_ns() - started) / 1e6)
    return np.asarray(out)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--member", default="early")
    parser.add_argument("--calls", type=int, default=60)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model or default_model())
    member = model.detectors_[args.member] if hasattr(model, "detectors_") else model
    nap = member.detector_
    row = torch.rand(1, nap.n_features_in_)
    print(f"{args.member}: {nap.n_features_in_} inputs, one row, one torch thread, {args.calls} calls x {args.runs} runs")
    for precision in ("float32", "float16", "int8"):
        nap.set_inference_dtype(precision)
        score = lambda x: nap._scorer.score(x)  # noqa: E731  the autoencoder and NAP of one row, no input checks
        timed(score, row, 0.0, False, 20)  # warm up
        runs = {name: [] for name, _, _ in PAUSES}
        for _ in range(args.runs):
            for name, pause, busy in PAUSES:
                runs[name].append(timed(score, row, pause, busy, args.calls))
        base = np.median([np.median(r) for r in runs["back to back"]])
        for name, _, _ in PAUSES:
            median = np.median([np.median(r) for r in runs[name]])
            p90 = np.median([np.quantile(r, 0.9) for r in runs[name]])
            print(f"{precision:8s} {name:13s} median {median:5.2f} ms  p90 {p90:5.2f} ms  {median / base:4.2f}x back to back",
                  flush=True)
    load = Path("/proc/loadavg").read_text().split()[:3]
    print(f"load {' '.join(load)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
