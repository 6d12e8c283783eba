"""Scale: `slipviz dataset build` and `slipviz score` at 1 and N local workers and on a 2-node Ray cluster.

    python benchmarks/bench_scale.py [--trials 100] [--workers 2] [--runs 3] [--no-ray]

Generates a set once (160x120), trains a small model on it, then times the
real commands (a fresh feature cache for every build, so every recording is
decoded), median of --runs, interleaved so drifting machine load hits all
alike. The Ray cluster is two nodes on this machine (ray.cluster_utils, one CPU
each), the command joins it with --address. Prints wall times, speed-ups,
whether the outputs are identical, Ray's per-trial overhead against the
local pool, and a model of the wall time of 10^4 trials on N nodes:

    T(N) = S + n * a + n * (c + o) / (N * k)

S: start (CLI, imports; with Ray plus R, joining the cluster and starting its workers), a: per-trial serial work in the caller (cache reads,
table assembly, writing the dataset), c: per-trial work of a worker (decoding,
features), o: Ray's per-trial overhead, k: cores per node. S + n*a is
measured with a warm cache, c from the one-worker run, o from the Ray run. Not a test.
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


CPU: dict[str, list[float]] = {}  # CPU seconds of the command and its worker processes (not Ray's), by label


def slipviz(*args: str, label: str | None = None) -> float:
    import resource

    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "slipviz", *args], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - start
    if proc.returncode:
        raise SystemExit(f"slipviz {' '.join(args)} failed: {proc.stderr.strip().splitlines()[-1:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if label:
        CPU.setdefault(label, []).append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
    return elapsed


def start_cluster():
    """Head + one node on this machine, one CPU and 200 MB of object store each; None without Ray."""
    try:
        import ray
        from ray.cluster_utils import Cluster
    except ImportError:
        return None
    node = dict(num_cpus=1, object_store_memory=200 * 2**20)
    cluster = Cluster(initialize_head=True, head_node_args={**node, "include_dashboard": False})
    cluster.add_node(**node)
    cluster.wait_for_nodes()
    ray.init(address=cluster.address, log_to_driver=False, logging_level="error")  # to check both nodes are up
    assert len([n for n in ray.nodes() if n["Alive"]]) == 2
    ray.shutdown()
    return cluster


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--no-ray", action="store_true", help="Leave the Ray cluster out.")
    args = parser.parse_args()
    n, w = args.trials, args.workers
    work = Path(tempfile.mkdtemp(prefix="slipviz-scale-"))
    cluster = None
    try:
        bags, model = work / "bags", work / "m.slipviz"
        slipviz("synth", str(bags), "--trials", str(n), "--seed", "3", "--resolution", "160x120")
        slipviz("dataset", "build", str(bags), "-o", str(work / "train.npz"), "--cache", str(work / "warm"), "-j", str(w))
        slipviz("train", str(work / "train.npz"), "-o", str(model), "--epochs", "3")
        cluster = None if args.no_ray else start_cluster()
        configs = {"1 worker": ["-j", "1"], f"{w} workers": ["-j", str(w)]}
        if cluster is not None:
            configs["ray 2 nodes"] = ["--engine", "ray", "--address", cluster.address]
        build: dict[str, list[float]] = {c: [] for c in configs}
        score: dict[str, list[float]] = {c: [] for c in configs}
        warm: list[float] = []
        start: list[float] = []
        two = sorted(p for p in bags.iterdir() if p.is_dir())[:2]  # Ray's fixed cost: join, start workers, 2 trials
        ray_start: list[float] = []
        for _ in range(args.runs):
            for k, (name, opts) in enumerate(configs.items()):
                cache = work / f"cache{k}"
                shutil.rmtree(cache, ignore_errors=True)
                build[name].append(slipviz("dataset", "build", str(bags), "-o", str(work / f"ds{k}.npz"), "--cache", str(cache), *opts,
                                           label=name))
                score[name].append(slipviz("score", str(model), str(work / "ds0.npz"), "-o", str(work / f"s{k}.csv"), *opts))
            warm.append(slipviz("dataset", "build", str(bags), "-o", str(work / "warm.npz"), "--cache", str(work / "cache0"), "-j", "1"))
            start.append(slipviz("--version"))
            if cluster is not None:
                shutil.rmtree(work / "cache2t", ignore_errors=True)
                local2 = slipviz("dataset", "build", *map(str, two), "-o", str(work / "two.npz"), "--cache", str(work / "cache2t"), "-j", "1")
                shutil.rmtree(work / "cache2t", ignore_errors=True)
                ray2 = slipviz("dataset", "build", *map(str, two), "-o", str(work / "two.npz"), "--cache", str(work / "cache2t"),
                               *configs["ray 2 nodes"])
                ray_start.append(ray2 - local2)
        load = os.getloadavg()
        med = {name: statistics.median(v) for name, v in build.items()}
        smed = {name: statistics.median(v) for name, v in score.items()}
        same_ds = {name: (work / f"ds{k}.npz").read_bytes() == (work / "ds0.npz").read_bytes() for k, name in enumerate(configs)}
        same_sc = {name: (work / f"s{k}.csv").read_bytes() == (work / "s0.csv").read_bytes() for k, name in enumerate(configs)}
        one = med["1 worker"]
        print(f"{n} trials (160x120), median of {args.runs} runs; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f} "
              f"(other sessions share the {os.cpu_count()} cores)")
        print("dataset build (fresh cache: every recording decoded):")
        for name, t in med.items():
            cpu = statistics.median(CPU[name])
            print(f"  {name:12s} {t:7.2f} s  speed-up {one / t:4.2f}x  {t / n * 1000:5.0f} ms/trial  CPU {cpu:6.2f} s"
                  f"{'' if name.startswith('ray') else f' (= {cpu / t:.2f} cores busy)'}  dataset byte-identical: {same_ds[name]}")
        serial_part = statistics.median(warm)  # S + n*a: what no worker takes over
        predicted = serial_part + (one - serial_part) / w
        print(f"  {w} idle cores, by the model below: {predicted:.2f} s = {one / predicted:.2f}x (CPU-bound work "
              f"{one - serial_part:.2f} s split {w} ways, {serial_part:.2f} s serial)")
        print("score (one model, every frame):")
        for name, t in smed.items():
            print(f"  {name:12s} {t:7.2f} s  speed-up {smed['1 worker'] / t:4.2f}x  scores identical: {same_sc[name]}")
        s, w0 = statistics.median(start), statistics.median(warm)
        a = max(0.0, (w0 - s) / n)
        c = max(1e-6, (one - w0) / n)
        print(f"model: S = {s:.2f} s (CLI start), a = {a * 1000:.1f} ms/trial (warm-cache build: {w0:.2f} s), "
              f"c = {c * 1000:.0f} ms/trial of a worker's core")
        local = med[f"{w} workers"]
        o = 0.0
        if "ray 2 nodes" in med:
            ray_t = med["ray 2 nodes"]
            r = statistics.median(ray_start)  # joining the cluster, starting its workers (a 2-trial build's extra)
            o = max(0.0, (ray_t - local - r) * w / n)  # core-seconds per trial beyond the local pool's
            print(f"  Ray: fixed start R = {r:.2f} s (join the cluster, start its workers); per-trial overhead vs the "
                  f"local pool o = {o * 1000:.0f} ms/trial = {o / c:.0%} of c ({ray_t - local:+.2f} s in all)")
            s += r
        k = max(1, w)
        big = 10_000
        print(f"  T(N) = S + n*a + n*(c + o)/(N*k) for n = {big}, k = {k} cores per node{' (Ray: S includes R)' if o else ''}:")
        for nodes in (1, 2, 4, 8, 16, 64):
            t = s + big * a + big * (c + o) / (nodes * k)
            print(f"    N = {nodes:3d}: {t / 60:7.1f} min  (serial part S + n*a = {(s + big * a) / 60:.1f} min)")
        ok = all(same_ds.values()) and all(same_sc.values())
        return 0 if ok else 1
    finally:
        if cluster is not None:
            cluster.shutdown()
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
