"""Calibrate the synthetic generator against the paper: generate, build, ablate, compare with Table II.

    python benchmarks/calibrate.py /tmp/calib --trials 96 --seed 7 --protocols trial --epochs 10
    python benchmarks/calibrate.py /tmp/paper --trials 288 --seed 2021 --protocols trial,paper
    python benchmarks/calibrate.py /tmp/book --trials 120 --objects book --seed 2021 --protocols paper,trial
    python benchmarks/calibrate.py /tmp/ks --ks-only          # weight / MFCC vs the real tables only
    python benchmarks/calibrate.py /tmp/ks --fit-mic 7,3      # refit the microphone's fine response to the real MFCCs
    python benchmarks/calibrate.py /tmp/dist --trials 40 --objects book --conditions disturbance --protocols paper,trial

Trials and models are per condition (each trial's content comes from its own id), so --conditions reruns one
row of Table II's cells with the same trials a full run generates.

The reference run is the book-only set (40 trials per condition), compared cell
by cell with Table II: every cell within 0.07 of the paper, mean |gap| <= 0.03,
multimodal not below the best single sensor by more than 0.01.

With the authors' real tables at ../shared/real/hsr_yoo2021 (never copied into
the repository: skipped when absent), it also compares generated weight traces
and MFCCs with the real ones: a two-sample Kolmogorov-Smirnov distance per
feature, beside the real files' own file-to-file distance (the floor; target
at most 1.5x). Generated trials are rendered without cameras at the authors'
44.1 kHz and turned into table rows the authors' way (their sync, their MFCC
with the per-trial maximum as dB reference): see slipviz.recordings.synth.calibration.

Runs the project's own commands (so the figures are what a user gets), times
each step, and prints AUROC per sensor set x condition beside the paper's book
numbers, per-object multimodal AUROC and the goal checks of the calibration:
multimodal beats every single sensor, standing is easiest, disturbance hurts
depth and microphone more than motion, light objects are hardest.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

SENSORS = ("multimodal", "force-torque", "RGB", "depth", "microphone")
CONDITIONS = ("standing", "moving", "disturbance")
LIGHT = ("eraser", "cookies", "plastic_plate")
HEAVY = ("cracker_box", "plastic_bottle", "book")
PAPER_AUROC = {  # Table II, book only
    "multimodal": (0.9904, 0.9323, 0.9199),
    "force-torque": (0.9867, 0.6589, 0.6681),
    "RGB": (0.9580, 0.8762, 0.7826),
    "depth": (0.9309, 0.8456, 0.5207),
    "microphone": (0.9188, 0.7264, 0.6490),
}


def step(name: str, args: list[str], timings: dict) -> None:
    command = [sys.executable, "-m", "slipviz", *args]
    print(f"$ {shlex.join(command)}", flush=True)
    start = time.perf_counter()
    done = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    timings[name] = time.perf_counter() - start
    if done.returncode:
        sys.exit(f"{name} failed ({done.returncode}): {done.stderr.strip().splitlines()[-1:]}")
    print(f"  {name}: {timings[name]:.0f} s", flush=True)


def table(report: dict, protocol: str) -> dict:
    """(sensor, condition) -> result entry of one protocol: the paper's early-fused detectors, as Table II has them
    (a report of `ablate --fusion both` also holds late-fused rows under the same sensor set; they are left out)."""
    return {(r["sensor_set"], r["condition"]): r for r in report["results"]
            if r["protocol"] == protocol and r.get("fusion", "early") != "late"}


def summarise(report: dict, protocols: list[str]) -> list[str]:
    lines = []
    for protocol in protocols:
        cells = table(report, protocol)
        lines.append(f"\nAUROC, split by {protocol} (paper, book only, in brackets)")
        lines.append(f"{'sensors':13s}" + "".join(f"{c:>22s}" for c in CONDITIONS))
        for sensor in SENSORS:
            row = ""
            for k, condition in enumerate(CONDITIONS):
                r = cells.get((sensor, condition))
                value = f"{r['overall']['auroc']:.3f}" if r else "  -  "
                row += f"{value:>13s} ({PAPER_AUROC[sensor][k]:.3f})"
            lines.append(f"{sensor:13s}{row}")
        objects = sorted({o for r in cells.values() for o in r["by"]["object"]})
        lines.append(f"\nper-object AUROC ({protocol}), mean over conditions")
        lines.append(f"{'object':15s}" + "".join(f"{s[:10]:>11s}" for s in SENSORS))
        means = {}
        for obj in objects:
            row = ""
            for sensor in SENSORS:
                values = [cells[(sensor, c)]["by"]["object"][obj]["auroc"] for c in CONDITIONS
                          if (sensor, c) in cells and obj in cells[(sensor, c)]["by"]["object"]]
                values = [v for v in values if v is not None]
                means[(sensor, obj)] = sum(values) / len(values) if values else float("nan")
                row += f"{means[(sensor, obj)]:11.3f}"
            lines.append(f"{obj:15s}{row}")
        multi = [means[("multimodal", o)] for o in objects]
        lines.append(f"mean multimodal AUROC over objects: {sum(multi) / len(multi):.3f} (paper .833)")
        lines.extend(goal_checks(cells, means, objects))
    return lines


def table_gaps(cells: dict) -> list[str]:
    """Gap to Table II per cell and the calibration targets (meaningful on a book-only set)."""
    gaps = {}
    for sensor in SENSORS:
        for k, condition in enumerate(CONDITIONS):
            r = cells.get((sensor, condition))
            if r and r["overall"]["auroc"] is not None:
                gaps[(sensor, condition)] = r["overall"]["auroc"] - PAPER_AUROC[sensor][k]
    if not gaps:
        return []
    lines = ["gap to Table II (generated - paper)"]
    for sensor in SENSORS:
        lines.append(f"{sensor:13s}" + "".join(f"{gaps[(sensor, c)]:+22.3f}" if (sensor, c) in gaps else f"{'-':>22s}" for c in CONDITIONS))
    worst = max(abs(g) for g in gaps.values())
    mean = sum(abs(g) for g in gaps.values()) / len(gaps)
    lines.append(f"[{'ok' if worst <= 0.07 else '--'}] every cell within 0.07: worst |gap| {worst:.3f}")
    lines.append(f"[{'ok' if mean <= 0.03 else '--'}] mean |gap| {mean:.3f} (target <= 0.03)")
    return lines


def goal_checks(cells: dict, means: dict, objects: list[str]) -> list[str]:
    auc = {key: r["overall"]["auroc"] for key, r in cells.items()}
    out = table_gaps(cells)
    for c in CONDITIONS:
        singles = {s: auc.get((s, c), 0.0) for s in SENSORS[1:]}
        best = max(singles, key=singles.get)
        ok = auc.get(("multimodal", c), 0.0) >= singles[best] - 0.01
        out.append(f"[{'ok' if ok else '--'}] {c}: multimodal {auc.get(('multimodal', c), 0):.3f} vs best single {best} {singles[best]:.3f}")
    ok = all(auc.get(("multimodal", "standing"), 0) >= auc.get(("multimodal", c), 1) for c in CONDITIONS[1:])
    out.append(f"[{'ok' if ok else '--'}] standing is the multimodal model's easiest condition")
    for s in ("depth", "microphone"):
        ok = auc.get((s, "disturbance"), 1) < auc.get((s, "moving"), 0)
        out.append(f"[{'ok' if ok else '--'}] disturbance hurts {s} more than moving")
    light = [means[("multimodal", o)] for o in objects if o in LIGHT]
    rest = [means[("multimodal", o)] for o in objects if o not in LIGHT]
    if light and rest:
        ok = sum(light) / len(light) < sum(rest) / len(rest)
        out.append(f"[{'ok' if ok else '--'}] light objects hardest: {sum(light) / len(light):.3f} vs others {sum(rest) / len(rest):.3f}")
    ft_heavy = [means[("force-torque", o)] for o in objects if o in HEAVY]
    ft_light = [means[("force-torque", o)] for o in objects if o in LIGHT]
    if ft_heavy and ft_light:
        ok = sum(ft_heavy) / len(ft_heavy) > sum(ft_light) / len(ft_light)
        out.append(f"[{'ok' if ok else '--'}] F/T strong for heavy objects: {sum(ft_heavy) / len(ft_heavy):.3f} vs light {sum(ft_light) / len(ft_light):.3f}")
    return out


def real_tables(real_dir: Path) -> list:
    """The episodes of each authors' table in `real_dir` (data_sum*.csv, in name order); [] when there are none."""
    from slipviz.recordings.synth import calibration

    return [calibration.read_real_table(f) for f in sorted(real_dir.glob("data_sum*.csv"))]


def ks_report(real_dir: Path, trials: int, seed: int) -> list[str]:
    """KS distance per weight / MFCC feature: generated vs each real table (mean), and the real tables' floor."""
    from slipviz.recordings.synth import calibration
    from slipviz.recordings.synth.generate import plan_trials
    from slipviz.recordings.synth.params import SynthParams

    if trials <= 0:
        return []
    start = time.perf_counter()
    real_episodes = real_tables(real_dir)
    if not real_episodes:
        return [f"\n(no real tables in {real_dir}: weight / MFCC comparison skipped)"]
    real = [calibration.episode_features(episodes) for episodes in real_episodes]
    # the real files mix objects, patterns and conditions: compare with a balanced mix at the authors' 44.1 kHz
    specs = plan_trials(trials, seed=seed, params=SynthParams(audio_rate=44_100))
    episodes = [calibration.synth_episode(s) for s in specs]
    generated = calibration.episode_features(episodes)
    result = calibration.compare(real, generated)
    lines = [f"\nKS distance, generated ({trials} trials, all objects/conditions) vs {len(real)} real tables "
             f"(mean over files) and the real files' own file-to-file distance (mean / max over pairs)",
             f"{'feature':17s}{'generated':>10s}{'floor':>8s}{'max':>7s}{'ratio':>7s}   median gen / real"]
    within = 0
    for name, r in result.items():
        ratio = r["generated"] / max(r["floor"], 1e-9)
        within += ratio <= 1.5
        pooled = np.concatenate([x[name] for x in real])
        lines.append(f"{name:17s}{r['generated']:10.3f}{r['floor']:8.3f}{r['floor_max']:7.3f}{ratio:7.1f}   "
                     f"{np.median(generated[name]):8.1f} / {np.median(pooled):8.1f}")
    lines.append(f"{within} of {len(result)} features within 1.5x of the floor ({time.perf_counter() - start:.0f} s)")
    by_condition = {c: [e for e, s in zip(episodes, specs) if s.condition == c] for c in CONDITIONS}
    lines.append("bare weight scalar's per-row AUROC (no detector): real per file "
                 + " ".join(f"{calibration.weight_auroc(e):.3f}" for e in real_episodes)
                 + f"; generated {calibration.weight_auroc(episodes):.3f} ("
                 + ", ".join(f"{c} {calibration.weight_auroc(e):.3f}" for c, e in by_condition.items() if e) + ")")
    return lines


def fit_mic(real_dir: Path, trials: int, seeds: list[int]) -> str:
    """One fixed-point step of mic_cepstrum_db: today's value plus the MFCC shifts the real tables ask for.

    The shift a response adds is exact (tests/test_synth.py), so one step converges; check the result
    with --ks-only on a seed not fitted, and Table II with a full run: the detector is not blind to it (the
    first fit moved the microphone's cell under disturbance by -.05).
    """
    from slipviz.recordings.synth import calibration
    from slipviz.recordings.synth.generate import plan_trials
    from slipviz.recordings.synth.params import SynthParams

    real = [calibration.episode_features(episodes) for episodes in real_tables(real_dir)]
    if not real:
        sys.exit(f"no real tables in {real_dir}: nothing to fit to")
    params = SynthParams(audio_rate=44_100)
    generated = [calibration.episode_features(calibration.synth_episode(s) for s in plan_trials(trials, seed=seed, params=params))
                 for seed in seeds]
    shifts = calibration.mfcc_shifts(real, generated)
    now = list(params.mic_cepstrum_db) + [0.0] * (len(shifts) - len(params.mic_cepstrum_db))
    return f"mic_cepstrum_db = {tuple(round(a + b, 2) for a, b in zip(now, shifts))}  (shifts {tuple(shifts)}, seeds {seeds})"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="work folder (bags, cache, dataset, results, report)")
    parser.add_argument("--trials", type=int, default=96)
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--resolution", default="160x120")
    parser.add_argument("--objects", default="", help="comma-separated objects (default all 8); book alone for Table II")
    parser.add_argument("--protocols", default="trial")
    parser.add_argument("--conditions", default="", help="comma-separated conditions (default all 3): one cell row at a time while iterating")
    parser.add_argument("--epochs", type=int, default=20)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--keep-bags", action="store_true", help="keep the generated bags (large) when done")
    parser.add_argument("--real", type=Path, default=Path(__file__).resolve().parents[1] / ".." / "shared" / "real" / "hsr_yoo2021",
                        help="folder of the authors' real tables (data_sum*.csv); skipped when absent")
    parser.add_argument("--ks-trials", type=int, default=96, help="generated trials for the weight / MFCC comparison")
    parser.add_argument("--ks-only", action="store_true", help="only the weight / MFCC comparison with the real tables")
    parser.add_argument("--fit-mic", default="", help="comma-separated seeds: fit the microphone's fine response "
                        "(mic_cepstrum_db) to the real MFCCs on --ks-trials trials of each, print it and stop")
    args = parser.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.fit_mic:
        print(fit_mic(args.real, args.ks_trials, [int(x) for x in args.fit_mic.split(",")]))
        return
    if args.ks_only:
        text = "\n".join(ks_report(args.real, args.ks_trials, args.seed))
        print(text)
        (out / "ks.txt").write_text(text + "\n")
        return
    timings: dict[str, float] = {}
    bags, cache, dataset, results, report = out / "bags", out / "cache", out / "ds.npz", out / "abl", out / "rep"
    step("synth", ["synth", str(bags), "--trials", str(args.trials), "--seed", str(args.seed),
                   "--resolution", args.resolution, "--workers", str(args.workers),
                   *(["--objects", args.objects] if args.objects else []),
                   *(["--conditions", args.conditions] if args.conditions else [])], timings)
    step("dataset", ["dataset", "build", str(bags), "-o", str(dataset), "--cache", str(cache)], timings)
    if not args.keep_bags:  # the cache holds the features: the bags are not needed any more
        subprocess.run(["rm", "-rf", str(bags), str(cache)], check=True)
    step("ablate", ["ablate", str(dataset), "-o", str(results), "--protocols", args.protocols,
                    "--epochs", str(args.epochs), "--seed", "0"], timings)
    step("evaluate", ["evaluate", str(results), "-o", str(report)], timings)
    lines = summarise(json.loads((report / "report.json").read_text()), args.protocols.split(","))
    lines.extend(ks_report(args.real, args.ks_trials, args.seed))
    lines.append("\nseconds: " + ", ".join(f"{k} {v:.0f}" for k, v in timings.items()))
    text = "\n".join(lines)
    print(text)
    (out / "calibration.txt").write_text(text + "\n")


if __name__ == "__main__":
    main()
