"""A long session of `slipviz live` on `slipviz serve --loop` (not a test): memory, queue, ticks and latency over time.

    PYTHONPATH=. python benchmarks/live_soak.py [--minutes 60] [--model M.slipviz] [--speed 1.0] [--every-s 30]

Generates one default-size trial (160x120 cameras, 5.5 s), serves it in a loop in its own process (the
Foxglove SDK's server, real time unless --speed), and runs the live client in this process with the model
(default: the demo's hybrid under .slipviz/, from `slipviz demo`) for --minutes. Every --every-s it prints
this process's resident memory (RSS) and its growth since the first sample, the client's queue now and at
most, frames dropped, clock jumps (one per pass of the loop), the frames received, and the latency of that
interval's ticks (p50, p99: message arrival to score), the model call's share of them (score p50, p99: the
`score` stage), the CPU this process and the server used (% of one core) and the hypervisor's steal (% of
the host), and alarm lines (p99: message arrival to the line). At the end: ticks per
pass against the ticks an offline replay of the bag gives (no tick lost), and per-tick latency (message
arrival to score) p50 / p99 in the first and the last minute. Targets of issue "Live from the robot": RSS
growth < 50 MB over an hour, no tick lost, no queue growth, latency p99 unchanged from the first minute to
the last.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def cpu_s(stat: str) -> float:
    """User + system CPU seconds of a process, from its /proc/PID/stat."""
    fields = Path(stat).read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def host_ticks() -> tuple[int, int]:
    """(steal, total) jiffies of every CPU: the hypervisor's share of this host's time (/proc/stat)."""
    values = [int(v) for v in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    return values[7], sum(values[:8])


def usage(server_pid: int) -> tuple[float, float, float, int, int]:
    """(monotonic clock, this process's CPU s, the server's CPU s, host steal jiffies, host jiffies) now."""
    return (time.monotonic(), cpu_s("/proc/self/stat"), cpu_s(f"/proc/{server_pid}/stat"), *host_ticks())


def median_p99(values: list[float]) -> tuple[float, float]:
    """Median and 99th percentile, NaN for none."""
    return (float(np.median(values)), float(np.quantile(values, 0.99))) if values else (float("nan"),) * 2


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def default_model() -> Path:
    found = sorted(Path(".slipviz").glob("demo-model-*/hybrid.slipviz"), key=lambda p: p.stat().st_mtime)
    if not found:
        sys.exit("no demo hybrid under .slipviz/: run `slipviz demo` first, or give --model")
    return found[-1]


def main() -> int:
    import torch

    from slipviz.model.contract import load_model
    from slipviz.online import replay_recording
    from slipviz.online.live import LiveSession
    from slipviz.recordings.synth.generate import plan_trials, write_trial

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--model", type=Path, default=None)
    parser.add_argument("--speed", type=float, default=1.0)
    parser.add_argument("--every-s", type=float, default=30.0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    model_path = args.model or default_model()
    detector = load_model(model_path)
    work = Path(tempfile.mkdtemp(prefix="slipviz-soak-"))
    bag = work / write_trial(plan_trials(1, seed=2021)[0], work, "ros2-mcap").path
    offline = len(replay_recording(bag, detector, speed=None).ticks)
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "slipviz", "serve", str(bag), "--loop", "--port", str(port),
                               "--speed", str(args.speed)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    said: list[str] = []
    session = LiveSession(f"ws://127.0.0.1:{port}", detector, say=said.append, stop=stop, give_up_s=30.0)
    out: dict = {}
    thread = threading.Thread(target=lambda: out.setdefault("result", session.run()), daemon=True)
    print(f"model {model_path}, bag {bag.name} ({offline} ticks offline), {args.minutes:g} min at speed {args.speed:g}",
          flush=True)
    print(f"{'min':>6s} {'RSS MB':>8s} {'growth':>7s} {'queue':>6s} {'max q':>6s} {'dropped':>8s} {'jumps':>6s} "
          f"{'frames':>8s} {'tick p50':>8s} {'tick p99':>8s} {'scr p50':>7s} {'scr p99':>7s} {'cpu %':>6s} "
          f"{'srv %':>6s} {'steal':>6s} {'alarms':>6s} {'alarm p99':>9s}", flush=True)
    started = time.monotonic()
    thread.start()
    before = usage(server.pid)
    first = None
    seen_ticks = seen_alarms = 0
    intervals: list[tuple[float, float, float]] = []  # (minute, tick p99, alarm p99) of each interval
    try:
        while time.monotonic() - started < args.minutes * 60 and thread.is_alive():
            time.sleep(min(args.every_s, max(0.1, args.minutes * 60 - (time.monotonic() - started))))
            rss = rss_mb()
            first = rss if first is None else first
            c = session.counters
            # this interval's ticks and alarm lines only: the latency of the first minute against the last
            ticks, alarm_ms, seen_ticks, seen_alarms = session.ticks_since(seen_ticks, seen_alarms)
            tick_ms = [t.latency_ns / 1e6 for t in ticks]
            score_ms = [t.stages.get("score", 0) / 1e6 for t in ticks]
            (p50, p99), (s50, s99) = median_p99(tick_ms), median_p99(score_ms)
            now = usage(server.pid)
            wall, own, served, steal, total = (b - a for a, b in zip(before, now))
            cpu, srv, stolen = 100 * own / wall, 100 * served / wall, 100 * steal / max(1, total)
            before = now
            a99 = np.quantile(alarm_ms, 0.99) if alarm_ms else float("nan")
            minute = (time.monotonic() - started) / 60
            intervals.append((minute, p99, a99))
            print(f"{minute:6.1f} {rss:8.1f} {rss - first:+7.1f} {session.frames.qsize():6d} "
                  f"{c.max_queue:6d} {c.dropped:8d} {c.clock_jumps:6d} {c.frames:8d} {p50:8.1f} {p99:8.1f} "
                  f"{s50:7.1f} {s99:7.1f} {cpu:6.1f} {srv:6.1f} {stolen:6.2f} "
                  f"{len(alarm_ms):6d} {a99:9.1f}", flush=True)
    finally:
        stop.set()
        thread.join(timeout=30)
        server.terminate()
        server.wait(timeout=10)
    result = out.get("result")
    if result is None or result.replay is None:
        print("the live session gave no result:", *said[-5:], sep="\n  ")
        return 1
    ticks = list(result.replay.ticks)  # the last ones the session keeps (LiveSession keep_ticks)
    passes = result.counters.clock_jumps + 1
    scored = result.counters.ticks
    print(f"ticks {scored} scored over {passes} pass(es): {scored / passes:.1f} a pass, {offline} offline "
          f"(the first and the last pass may be partial); {len(ticks)} kept; frames dropped {result.counters.dropped}")
    if len(intervals) >= 2:
        (m0, t0, a0), (m1, t1, a1) = intervals[0], intervals[-1]
        print(f"latency p99 of the first interval (to minute {m0:.1f}) against the last (to {m1:.1f}): per tick "
              f"{t0:.1f} -> {t1:.1f} ms, alarm line {a0:.1f} -> {a1:.1f} ms")
    if ticks:
        lat = np.array([t.latency_ns for t in ticks], float) / 1e6
        n = min(len(ticks), 600)  # about a minute of ticks at 10 Hz
        for name, part in (("first kept minute", lat[:n]), ("last minute", lat[-n:])):
            p50, p99 = median_p99(list(part))
            print(f"per-tick latency, {name}: p50 {p50:.1f} ms, p99 {p99:.1f} ms ({len(part)} ticks)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
