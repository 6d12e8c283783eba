"""Rerun logging speed and memory: `python benchmarks/bench_viz.py [--runs 5] [--trials 100]`.

A 6 s trial at full sensor rates (3 cameras at 30 Hz, 160x120; F/T 100 Hz;
joints 50 Hz; audio 44.1 kHz) is written as a real ROS 1 bag. Printed, as the
median of several runs:
  read  - opening the bag and decoding every stream (what logging needs)
  log   - logging the already-decoded streams to an .rrd (no bag read)
  total - read + log, as `slipviz view --save` does it
with the ratio log / read and the recording's seconds logged per second.
Then `--trials` trials are saved one after the other and the resident memory
(RSS) is printed along the way: it must stay flat (each stream is flushed and
disconnected, each bag closed).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from slipviz.recordings.source import open_recording  # noqa: E402
from slipviz.viz.view import save_trial  # noqa: E402
from viz_trial import TrialShape, write_trial  # noqa: E402

FULL_RATE = TrialShape(duration_s=6.0, drop_s=5.0, camera_hz=30.0, width=160, height=120, ft_hz=100.0,
                       joints_hz=50.0, audio_rate=44100, audio_chunk=4410, trial_id="bench-full-rate")


class Preloaded:
    """A recording with every stream decoded up front, so logging alone can be timed."""

    def __init__(self, recording):
        self._r = recording
        self._frames = {role: list(recording.images(role)) for role in ("head_rgb", "head_depth", "hand_rgb") if recording.has(role)}
        self._wrench = recording.wrench()
        self._joints = recording.joints()
        self._commands = recording.gripper_commands()
        self._audio = recording.audio()

    def __getattr__(self, name):
        return getattr(self._r, name)

    def images(self, role, indices=None, *, pixels=True):
        return iter(self._frames[role])

    def wrench(self):
        return self._wrench

    def weight(self):
        from slipviz.recordings.types import ScalarSeries

        return ScalarSeries(self._wrench.stamps_ns, self._wrench.weight_grams())

    def joints(self):
        return self._joints

    def gripper_commands(self):
        return self._commands

    def audio(self):
        return self._audio


def rss_mib() -> float:
    return psutil.Process().memory_info().rss / 2**20


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--trials", type=int, default=100, help="trials saved in one run for the memory check (0: skip)")
    parser.add_argument("--embed-blueprint", action="store_true",
                        help="embed the blueprint in every trial file (as a single-file save does; rerun 0.41 keeps ~1.3 MiB each)")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench_viz_"))
    bag = write_trial(work / "full_rate.bag", FULL_RATE)
    print(f"bag: {bag.stat().st_size / 2**20:.1f} MiB, {FULL_RATE.duration_s:.0f} s, 3 cameras {FULL_RATE.camera_hz:.0f} Hz "
          f"{FULL_RATE.width}x{FULL_RATE.height}, F/T {FULL_RATE.ft_hz:.0f} Hz, joints {FULL_RATE.joints_hz:.0f} Hz, "
          f"audio {FULL_RATE.audio_rate} Hz")
    save_trial(Preloaded(open_recording(bag)), work / "warm.rrd")  # librosa/numba warm-up (first MFCC ~2 s)

    reads, logs, totals, sizes = [], [], [], []
    for run in range(args.runs):
        t0 = time.perf_counter()
        pre = Preloaded(open_recording(bag))
        reads.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        save_trial(pre, work / "log.rrd")
        logs.append(time.perf_counter() - t0)
        sizes.append((work / "log.rrd").stat().st_size)
        t0 = time.perf_counter()
        recording = open_recording(bag)
        save_trial(recording, work / "total.rrd")
        recording.close()
        totals.append(time.perf_counter() - t0)
    read, log, total = (statistics.median(x) for x in (reads, logs, totals))
    print(f"read  {read * 1000:7.0f} ms  (median of {args.runs})")
    print(f"log   {log * 1000:7.0f} ms  -> {log / read:.2f} x read, {FULL_RATE.duration_s / log:.1f} s of recording per second, "
          f"{statistics.median(sizes) / 2**20:.1f} MiB .rrd")
    print(f"total {total * 1000:7.0f} ms  (read + log)")

    if args.trials:
        marks = {}
        start = rss_mib()
        t0 = time.perf_counter()
        for i in range(1, args.trials + 1):
            recording = open_recording(bag)
            save_trial(recording, work / "many.rrd", embed_blueprint=args.embed_blueprint)
            recording.close()
            del recording
            if i in (1, 10, args.trials // 2, args.trials):
                marks[i] = rss_mib()
        elapsed = time.perf_counter() - t0
        print(f"{args.trials} trials in {elapsed:.1f} s ({elapsed / args.trials * 1000:.0f} ms each); RSS MiB: start {start:.0f}, "
              + ", ".join(f"after {k}: {v:.0f}" for k, v in marks.items()))


if __name__ == "__main__":
    main()
