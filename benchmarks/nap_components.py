"""What truncating the NAP components (opt-in `nap_components`) costs in AUROC and buys in latency.

    python benchmarks/nap_components.py DATASET.npz [--ks 0,2000,1000,500,200] [--frames 200]

Trains the multimodal detector once on the dataset (split by trial, seed 0),
then refits only the NAP statistics with the k largest components and reports
test AUROC / AP and the per-frame latency at batch 1 on one thread (median of
3 runs) for each k; k = 0 is the exact default (every component above the
rounding cut-off). Prints a table; not a test.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from slipviz.evaluation.experiment import TrainConfig, fit_detector
from slipviz.evaluation.metrics import frame_metrics
from slipviz.evaluation.split import make_split
from slipviz.features.dataset import FeatureTable
from slipviz.features.modalities import PAPER_MODALITIES
from slipviz.model.nap import difference_matrix, fit_nap


def latency_ms(detector, features: dict, frames: int, runs: int = 3) -> tuple[float, float]:
    rows = [{m: v[i : i + 1] for m, v in features.items()} for i in range(frames)]
    for row in rows[:10]:
        detector.score_samples(row)
    medians, p99s = [], []
    for _ in range(runs):
        times = []
        for row in rows:
            started = time.perf_counter()
            detector.score_samples(row)
            times.append((time.perf_counter() - started) * 1e3)
        medians.append(np.median(times))
        p99s.append(np.percentile(times, 99))
    return float(np.median(medians)), float(np.median(p99s))


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("dataset")
    parser.add_argument("--ks", default="0,2000,1000,500,200")
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--epochs", type=int, default=20)
    args = parser.parse_args()
    table = FeatureTable.load(args.dataset).with_modalities(PAPER_MODALITIES)
    split = make_split(table, "trial", 0)
    torch.set_num_threads(2)
    started = time.perf_counter()
    detector = fit_detector(table, split, TrainConfig(seed=0, max_epochs=args.epochs), PAPER_MODALITIES)
    print(f"trained on {int(split.train.sum())} rows in {time.perf_counter() - started:.0f} s; "
          f"exact NAP keeps {len(detector.detector_.nap_.singular_values)} components")
    train = {m: v[split.train] for m, v in table.features.items()}
    test = {m: v[split.test] for m, v in table.features.items()}
    differences = difference_matrix(detector.detector_.autoencoder_, detector.transform(train))
    exact = None
    print(f"{'components':>11} {'AUROC':>7} {'AP':>7} {'rank corr':>9} {'p50 ms':>7} {'p99 ms':>7}")
    for k in (int(x) for x in args.ks.split(",")):
        torch.set_num_threads(2)
        detector.detector_._set_nap(fit_nap(differences, n_components=k or None))
        score = detector.score_samples(test)
        if exact is None:
            exact = score
        corr = np.corrcoef(np.argsort(np.argsort(score)), np.argsort(np.argsort(exact)))[0, 1]
        m = frame_metrics(table.label[split.test], score, np.inf)
        torch.set_num_threads(1)
        p50, p99 = latency_ms(detector, test, args.frames)
        name = "all (exact)" if k == 0 else str(k)
        print(f"{name:>11} {m.auroc:7.4f} {m.auprc_ap:7.4f} {corr:9.4f} {p50:7.2f} {p99:7.2f}")


if __name__ == "__main__":
    main()
