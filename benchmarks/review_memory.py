"""A folder of many saved reviews browsed in the headless viewer: the viewer's memory as trial after trial opens.

    PYTHONPATH=. python benchmarks/review_memory.py [--trials 100] [--visit 20] [--memory-limit 2GiB] [--out DIR]

Generates --trials default-size trials (160x120 cameras; reused from --out when there), saves their review
with `slipviz view FOLDER --save OUT/reviews` (one .rrd per trial), opens the folder in a fresh headless
viewer the way `slipviz open` does (`open_review`, with --memory-limit), then opens --visit trials one after
the other (spread over the folder) and prints the viewer process's resident memory (RSS, with its children)
after each. Target of issue "Saved reviews as small as the bags": a 100-trial folder browsed with the
viewer's memory under 2 GB. Not a test; needs the headless viewer (mesa-vulkan-drivers).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def tree_rss_mb(pid: int) -> float:
    import psutil

    proc = psutil.Process(pid)
    return sum(p.memory_info().rss for p in [proc, *proc.children(recursive=True)]) / 2**20


def main() -> int:
    import psutil

    from slipviz.recordings.synth.generate import generate_set, plan_trials
    from slipviz.viz.view import view
    from slipviz.viz.viewer import open_review, show_trial, trial_ids

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--visit", type=int, default=20)
    parser.add_argument("--memory-limit", default="2GiB")
    parser.add_argument("--out", type=Path, default=Path("/tmp/slipviz-review-memory"))
    args = parser.parse_args()
    bags, reviews = args.out / "bags", args.out / "reviews"
    started = time.perf_counter()
    if not (bags / "manifest.json").exists():
        generate_set(bags, plan_trials(args.trials, seed=2021), "ros2-mcap")
    if not reviews.exists():
        view([bags], [], save=reviews)
    files = sorted(reviews.glob("*.rrd"))
    size = sum(f.stat().st_size for f in files) / 2**20
    print(f"{len(files)} saved reviews, {size:.1f} MB in all ({time.perf_counter() - started:.0f} s to make)", flush=True)
    before = {p.pid for p in psutil.process_iter()}
    client = open_review(files, headless=True, port=9893, memory_limit=args.memory_limit)
    try:
        viewer = [p for p in psutil.process_iter(["name", "cmdline"]) if p.pid not in before
                  and "rerun" in " ".join(p.info["cmdline"] or [p.info["name"] or ""])]
        if not viewer:
            print("could not find the viewer process")
            return 1
        pid = viewer[0].pid
        ids = trial_ids(files)
        print(f"viewer pid {pid}, memory limit {args.memory_limit}: {tree_rss_mb(pid):.0f} MB with the first trial open",
              flush=True)
        step = max(1, len(ids) // max(1, args.visit))
        peak = 0.0
        for i, trial in enumerate(ids[::step][: args.visit]):
            show_trial(client, [reviews / f"{trial}.rrd"], trial)  # view --save names each file by its trial
            deadline = time.monotonic() + 30
            while client.get_state().loading and time.monotonic() < deadline:
                time.sleep(0.2)
            time.sleep(1.0)
            rss = tree_rss_mb(pid)
            peak = max(peak, rss)
            print(f"  {i + 1:3d}. {trial}: {rss:.0f} MB", flush=True)
        print(f"peak {peak:.0f} MB over {min(args.visit, len(ids[::step]))} trials opened of {len(ids)} "
              f"(target < 2048 MB)")
    finally:
        client.quit()
    return 0


if __name__ == "__main__":
    sys.exit(main())
