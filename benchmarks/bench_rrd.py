"""Saved-review size and write time against the bag: `python benchmarks/bench_rrd.py [--runs 3] [--sizes 160x120,640x480]`.

For each camera size one synthetic HSR trial is written as a ROS 2 MCAP bag at
the generator's real rates (`slipviz synth --resolution WxH`: hand camera
~30 Hz, head RGB-D ~25 Hz, F/T 100 Hz, audio), then saved as a review the way
`slipviz view TRIAL --save v.rrd` does it (bag read, every stream logged,
audio and MFCC included), on one core. Printed per size, median of `--runs`:
the .rrd's bytes, bytes / bag bytes, the write time and write time / trial
duration (targets: <= 1.5x the bag, <= 0.5x the duration). A figure, not a test.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from slipviz.recordings.source import open_recording  # noqa: E402
from slipviz.recordings.synth.generate import plan_trials, write_trial  # noqa: E402
from slipviz.recordings.synth.params import SynthParams  # noqa: E402
from slipviz.viz.view import save_trial  # noqa: E402


def folder_bytes(path: Path) -> int:
    return path.stat().st_size if path.is_file() else sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def one_core() -> None:
    """Pin this process (and OpenCV) to one core: the target is per core."""
    import cv2

    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    cv2.setNumThreads(1)


def measure(width: int, height: int, runs: int, folder: Path) -> dict:
    spec = plan_trials(1, objects=["cracker_box"], conditions=["standing"], seed=0,
                       params=SynthParams(width=width, height=height))[0]
    bag = folder / write_trial(spec, folder, "ros2-mcap").path
    seconds, sizes = [], []
    duration = 0.0
    for run in range(runs):
        out = folder / f"v{run}.rrd"
        started = time.perf_counter()
        recording = open_recording(bag)
        save_trial(recording, out)
        seconds.append(time.perf_counter() - started)
        sizes.append(out.stat().st_size)
        duration = (recording.meta.end_ns - recording.meta.start_ns) / 1e9
        out.unlink()
    bag_bytes = folder_bytes(bag)
    rrd = statistics.median(sizes)
    write = statistics.median(seconds)
    return dict(size=f"{width}x{height}", bag=bag_bytes, rrd=rrd, bytes_ratio=rrd / bag_bytes, write_s=write,
                duration_s=duration, time_ratio=write / duration)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--sizes", default="160x120,640x480")
    args = parser.parse_args()
    one_core()
    print(f"{'size':>8} {'bag MB':>8} {'rrd MB':>8} {'rrd/bag':>8} {'write s':>8} {'trial s':>8} {'write/trial':>11}")
    for size in args.sizes.split(","):
        width, height = (int(v) for v in size.lower().split("x"))
        with tempfile.TemporaryDirectory() as tmp:
            r = measure(width, height, args.runs, Path(tmp))
        print(f"{r['size']:>8} {r['bag'] / 1e6:8.2f} {r['rrd'] / 1e6:8.2f} {r['bytes_ratio']:7.2f}x {r['write_s']:8.2f} "
              f"{r['duration_s']:8.2f} {r['time_ratio']:10.2f}x", flush=True)
    print(f"median of {args.runs} runs, one core; targets: rrd/bag <= 1.5x, write/trial <= 0.5x")


if __name__ == "__main__":
    main()
