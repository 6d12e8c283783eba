"""Detector latency, throughput and training-time benchmark (prints a table; not a test).

    PYTHONPATH=. python benchmarks/bench_detector.py [--frames 200] [--runs 3] [--skip-training] [--precisions-only]
        [--auroc DATASET.npz [--auroc-model MODEL]] [--real [ROOT]] [--skip-timing]

Latency and throughput use a detector with the paper's shapes (1728 integrated
inputs, AE 1728-1402-1076-751-425-100, 5482 NAP differences, 5382 NAP
components: the rank at 30.8K training rows) built without training: the cost
of these steps does not depend on the weight values, and training first would
take minutes on this machine. Exactness of the fast paths is checked by
tests/test_model*.py, not here.

Every figure is compared with a straightforward version of the authors'
approach timed in the same run, interleaved with ours: one frame at a time
through the unfused modules in eval mode (BatchNorm as a separate op), float64
differences, the dense SVD rotation with every component, (d - mu) @ V / std,
then the mean of squares. For the NAP fit the baseline is the SVD of the tall
centred matrix. Each figure is the median over --runs runs.

Precisions (inference_dtype): per-frame p50 / p99 at batch 1 on 1 thread and
batch throughput of each opt-in precision (int8: int8 weights and 7-bit
activations, integer accumulation; float16: weight-only; bfloat16) as ratios against exact float32 timed in the same run,
interleaved (also as the thread's CPU time, for a machine shared with other work).
--auroc / --real measure what each precision costs in AUROC: the test rows of a
by-trial split of a dataset (a model trained on it, or --auroc-model; also per
condition), and each of the authors' real tables (F/T + mic, by trial, today's
defaults). "P switched" scores a float32-fitted model at P; "P fitted" refits its
NAP statistics and threshold at P (= training with inference_dtype P).
"""

from __future__ import annotations

import argparse
import copy
import os
import time
from pathlib import Path

import numpy as np
import torch
from threadpoolctl import threadpool_limits

from slipviz.model import NAPDetector, SlipDetector
from slipviz.model.autoencoder import Autoencoder
from slipviz.features.modalities import PAPER_MODALITIES
from slipviz.model.pipeline import integration_network
from slipviz.model.nap import NAPStatistics, block_bounds, difference_matrix, differences, fit_nap, whitening_factor
from slipviz.model.weight_only import DEFLATION
from real_tables import ROOT as REAL_ROOT, rows as table_rows  # benchmarks/ is the script's folder

DIM, COMPONENTS = 5482, 5382
#: The precisions compared against float32 (the exact default, first).
PRECISIONS = ("float32", "float16", "int8", "bfloat16")


def random_features(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "hand_rgb": rng.random((n, 3, 32, 32), dtype=np.float32),
        "head_depth": rng.random((n, 1, 32, 32), dtype=np.float32),
        "ft": rng.random((n, 1), dtype=np.float32) * 400,
        "mic": rng.random((n, 13), dtype=np.float32) * 80 - 60,
    }


def paper_shaped_detector(seed: int = 0) -> SlipDetector:
    """A SlipDetector with paper shapes and untrained weights (timing only)."""
    rng = np.random.default_rng(seed)
    model = SlipDetector(seed=seed)
    model.integration_ = integration_network(PAPER_MODALITIES, seed=seed)
    model.scaler_min_ = {"ft": np.zeros(1, np.float32), "mic": np.full(13, -60, np.float32)}
    model.scaler_range_ = {"ft": np.full(1, 400, np.float32), "mic": np.full(13, 80, np.float32)}
    model.n_features_in_ = 1728
    det = NAPDetector(seed=seed)
    det.n_features_in_ = 1728
    det.autoencoder_ = Autoencoder(1728, seed=seed).eval()
    # orthonormal leading directions: the weight-only scorers deflate R by DEFLATION of them
    directions = np.linalg.qr(rng.standard_normal((DIM, DEFLATION)))[0]
    stats = NAPStatistics(rng.normal(size=DIM), np.ones(COMPONENTS), directions, 30_800, DIM - COMPONENTS)
    bounds = block_bounds(COMPONENTS)
    size = sum((b - a) * (DIM - a) for a, b in zip(bounds[:-1], bounds[1:]))
    det._set_nap(stats, rng.standard_normal(size, dtype=np.float32) * 0.01, bounds)
    det.threshold_, det.threshold_history_, det.nap_precision_ = 1.0, [], "float32"
    model.detector_ = det
    return model


class AuthorsStyle:
    """Per frame: unfused modules, float64 d, dense rotation with all components, mean of squares."""

    def __init__(self, model: SlipDetector, seed: int = 1):
        self.model = model
        rng = np.random.default_rng(seed)
        self.mean = rng.normal(size=DIM)
        self.rotation = rng.normal(size=(DIM, COMPONENTS))  # dense float64, same shape as their V
        self.std = rng.random(COMPONENTS) + 0.5

    def integrate(self, single: dict[str, np.ndarray]) -> torch.Tensor:
        scaled = self.model._scaled(self.model._arrays(single, "frame"))
        with torch.no_grad():
            return self.model.integration_({k: torch.from_numpy(v) for k, v in scaled.items()})

    def differences(self, x: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            return differences(self.model.detector_.autoencoder_, x)[0].numpy().astype(np.float64)

    def nap(self, d: np.ndarray) -> float:
        return float(np.mean((((d - self.mean) @ self.rotation) / self.std) ** 2))

    def score(self, single: dict[str, np.ndarray]) -> float:
        return self.nap(self.differences(self.integrate(single)))


def frame(features: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {k: v[i : i + 1] for k, v in features.items()}


def timed_ms(fn, n: int, clock=time.perf_counter) -> np.ndarray:
    for i in range(min(5, n)):
        fn(i)
    out = np.empty(n)
    for i in range(n):
        start = clock()
        fn(i)
        out[i] = clock() - start
    return out * 1e3


def load() -> str:
    return "/".join(f"{v:.2f}" for v in os.getloadavg())


def row(name: str, ours: float, base: float | None, unit: str, better: str = "lower") -> str:
    ratio = "" if base is None else f"{(base / ours if better == 'lower' else ours / base):8.1f}x"
    base_text = "" if base is None else f"{base:12.2f}"
    return f"{name:<48}{ours:12.2f}{base_text:>12} {unit:<9}{ratio}"


def latency(model: SlipDetector, authors: AuthorsStyle, frames: int, runs: int) -> list[str]:
    test = random_features(frames, 2)
    scorer = model.detector_._scorer
    torch.set_num_threads(1)
    limit = threadpool_limits(1)  # numpy's BLAS too: the baseline's rotation is a numpy matmul
    keys = ("integration", "autoencoder d(x)", "NAP", "total dict -> score")
    ours: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    base: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    with torch.inference_mode():
        x1 = [torch.from_numpy(model.transform(frame(test, i))) for i in range(frames)]
        d1 = [scorer.differences_pre(x)[0] for x in x1]
        da = [authors.differences(x) for x in x1]
        for _ in range(runs):  # interleaved: load changes hit both sides
            ours["integration"].append(timed_ms(lambda i: model.transform(frame(test, i)), frames))
            base["integration"].append(timed_ms(lambda i: authors.integrate(frame(test, i)), frames))
            ours["autoencoder d(x)"].append(timed_ms(lambda i: scorer.differences_pre(x1[i]), frames))
            base["autoencoder d(x)"].append(timed_ms(lambda i: authors.differences(x1[i]), frames))
            ours["NAP"].append(timed_ms(lambda i: scorer.nap(d1[i]), frames))
            base["NAP"].append(timed_ms(lambda i: authors.nap(da[i]), frames))
            ours["total dict -> score"].append(timed_ms(lambda i: model.score_samples(frame(test, i)), frames))
            base["total dict -> score"].append(timed_ms(lambda i: authors.score(frame(test, i)), frames))
    lines = [f"{'per frame, batch 1, 1 thread':<48}{'slipviz':>12}{'authors':>12} {'unit':<9}speed-up"]
    for key in keys:
        for stat, q in (("p50", 50), ("p99", 99)):
            mine = np.median([np.percentile(a, q) for a in ours[key]])
            theirs = np.median([np.percentile(a, q) for a in base[key]])
            lines.append(row(f"  {key} {stat}", mine, theirs, "ms"))
    limit.restore_original_limits()
    # Same frames on both cores: the memory bandwidth of one core is the limit at batch 1.
    torch.set_num_threads(2)
    with torch.inference_mode():
        two = [np.median(timed_ms(lambda i: model.score_samples(frame(test, i)), frames)) for _ in range(runs)]
    lines.append(row("  total p50 on 2 threads (for reference)", float(np.median(two)), None, "ms"))
    return lines


def weight_megabytes(scorer) -> float:
    """Weight bytes one frame reads: the encoder twice (x and x_hat), the decoder once, every block of R
    (and the float32 deflation V_m, V_m^T, R V_m of the weight-only scorers)."""
    size = lambda t: t.numel() * t.element_size()  # noqa: E731
    layer = lambda l: l.weight_bytes if hasattr(l, "weight_bytes") else size(l.weight_t)  # noqa: E731
    ae = 2 * sum(map(layer, scorer.folded.encoder)) + sum(map(layer, scorer.folded.decoder))
    if scorer.weight_only:
        nap = scorer.weight_only_r.weight_bytes
    else:
        nap = sum(map(size, scorer.blocks))
    return (ae + nap) / 1e6


def precision_models(precisions: tuple[str, ...] = PRECISIONS) -> dict[str, SlipDetector]:
    """One paper-shaped detector per precision, the same weights (same seed)."""
    models = {}
    for name in precisions:
        models[name] = paper_shaped_detector()
        models[name].set_inference_dtype(name)
    return models


def precision_latency(models: dict[str, SlipDetector], frames: int, runs: int) -> list[str]:
    """Per frame at batch 1 on 1 thread, each precision against float32 in the same run (interleaved)."""
    test = random_features(frames, 2)
    torch.set_num_threads(1)
    limit = threadpool_limits(1)
    keys = ("autoencoder d(x)", "NAP", "total dict -> score", "total, thread CPU time")
    times: dict[tuple[str, str], list[np.ndarray]] = {}
    with torch.inference_mode():
        x32 = [torch.from_numpy(models["float32"].transform(frame(test, i))) for i in range(frames)]
        scorers = {n: m.detector_._scorer for n, m in models.items()}
        # the AE's input as FusedScorer.score passes it (bfloat16 runs in bfloat16)
        x1 = {n: [x if s.weight_only else x.to(s.dtype) for x in x32] for n, s in scorers.items()}
        d1 = {n: [s.differences_pre(x)[0] for x in x1[n]] for n, s in scorers.items()}
        for _ in range(runs):
            for name, model in models.items():  # interleaved: load changes hit every precision
                scorer = scorers[name]
                times.setdefault((name, keys[0]), []).append(timed_ms(lambda i: scorer.differences_pre(x1[name][i]), frames))
                times.setdefault((name, keys[1]), []).append(timed_ms(lambda i: scorer.nap(d1[name][i]), frames))
                times.setdefault((name, keys[2]), []).append(timed_ms(lambda i: model.score_samples(frame(test, i)), frames))
                # the thread's CPU time: on a shared, oversubscribed machine the wall time also counts waiting for a core
                times.setdefault((name, keys[3]), []).append(
                    timed_ms(lambda i: model.score_samples(frame(test, i)), frames, time.thread_time))
    limit.restore_original_limits()
    lines = [f"{'per frame by precision, batch 1, 1 thread':<48}{'this':>12}{'float32':>12} {'unit':<9}speed-up"]
    for name in models:
        mb = weight_megabytes(models[name].detector_._scorer)
        lines.append(f"  {name} (weights read per frame: {mb:.1f} MB)")
        for key in keys:
            for stat, q in (("p50", 50), ("p99", 99)):
                mine = float(np.median([np.percentile(a, q) for a in times[(name, key)]]))
                base = float(np.median([np.percentile(a, q) for a in times[("float32", key)]]))
                lines.append(row(f"    {key} {stat}", mine, base, "ms"))
    return lines


def throughput(models: dict[str, SlipDetector], authors: AuthorsStyle, runs: int) -> list[str]:
    torch.set_num_threads(2)
    test = random_features(4096, 3)
    lines = [f"{'throughput, 2 threads (dict -> score)':<48}"]
    loop_n = 100
    base_fps = []
    with torch.inference_mode():
        for _ in range(runs):
            t0 = time.perf_counter()
            for i in range(loop_n):
                authors.score(frame(test, i))
            base_fps.append(loop_n / (time.perf_counter() - t0))
    base = float(np.median(base_fps))
    lines.append(row("  authors-style per-frame loop", base, base, "frames/s", "higher"))
    for batch in (256, 1024, 4096):
        chunk = {k: v[:batch] for k, v in test.items()}
        fps: dict[str, list[float]] = {name: [] for name in models}
        for model in models.values():
            model.score_samples(chunk)
        for _ in range(runs):
            for name, model in models.items():  # interleaved with float32
                t0 = time.perf_counter()
                model.score_samples(chunk)
                fps[name].append(batch / (time.perf_counter() - t0))
        exact = float(np.median(fps["float32"]))
        for name in models:
            mine = float(np.median(fps[name]))
            tag = "" if name == "float32" else f" (opt-in, approx.; {mine / exact:.2f}x float32)"
            lines.append(row(f"  batch {batch} {name}{tag}", mine, base, "frames/s", "higher"))
    return lines


def authors_nap_fit(d: np.ndarray) -> None:
    centred = d.astype(np.float64) - d.mean(axis=0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    (centred @ vt.T).std(axis=0)


def training(fit_rows: int, paper_baseline: bool) -> list[str]:
    torch.set_num_threads(2)
    lines = [f"{'training, 2 threads':<48}"]
    n_paper, epochs = 30_800, 20
    rng = np.random.default_rng(3)
    X = rng.random((n_paper, 1728), dtype=np.float32)
    det = NAPDetector(max_epochs=1, seed=0)
    ae = Autoencoder(1728, seed=0)
    t0 = time.perf_counter()
    det._train(ae, X, X[:2000], np.random.default_rng(0))
    epoch_s = time.perf_counter() - t0
    lines.append(row("  one epoch at 30.8K x 1728, batch 7000", epoch_s, epoch_s, "s"))
    ae.eval()

    d_small = difference_matrix(ae, X[:fit_rows])
    t0 = time.perf_counter()
    whitening_factor(fit_nap(d_small))
    ours_small = time.perf_counter() - t0
    t0 = time.perf_counter()
    authors_nap_fit(d_small)
    base_small = time.perf_counter() - t0
    lines.append(row(f"  NAP statistics at {fit_rows} x {DIM} (gram+eigh+QR vs SVD)", ours_small, base_small, "s"))
    del d_small

    t0 = time.perf_counter()
    d = difference_matrix(ae, X)
    stats = fit_nap(d)
    whitening_factor(stats)
    nap_s = time.perf_counter() - t0
    base_nap = None
    if paper_baseline:
        t0 = time.perf_counter()
        authors_nap_fit(difference_matrix(ae, X))
        base_nap = time.perf_counter() - t0
    lines.append(row("  NAP fit at 30.8K (d(x) + gram + eigh + QR)", nap_s, base_nap, "s"))
    lines.append(row(f"  20 epochs + NAP fit (extrapolated from 1 epoch)", epochs * epoch_s + nap_s,
                     None if base_nap is None else epochs * epoch_s + base_nap, "s"))
    return lines


def auroc_rows(label: np.ndarray, scores: dict[str, np.ndarray], title: str) -> list[str]:
    """AUROC of each precision beside float32's, the difference and the rank correlation of the scores."""
    from sklearn.metrics import roc_auc_score

    ranks = lambda v: np.argsort(np.argsort(v))  # noqa: E731
    exact = roc_auc_score(label, scores["float32"])
    lines = [f"  {title}: float32 AUROC {exact:.4f}"]
    for name, score in scores.items():
        if name != "float32":
            auc = roc_auc_score(label, score)
            rho = np.corrcoef(ranks(scores["float32"]), ranks(score))[0, 1]
            rel = np.median(np.abs(score - scores["float32"]) / np.abs(scores["float32"]))
            lines.append(f"    {name:<9} AUROC {auc:.4f} ({auc - exact:+.4f}), rank rho {rho:.5f}, median |rel. score error| {rel:.2e}")
    return lines


def scores_by_precision(model: SlipDetector, features: dict, train: dict | None = None, val: dict | None = None
                        ) -> dict[str, np.ndarray]:
    """Scores at each precision with the float32 statistics ("switched": a float32 model run at P), and with
    train / val given also with the statistics and threshold refitted at P ("fitted": what training with
    inference_dtype=P gives, the autoencoder being trained in float32 either way)."""
    out = {}
    for name in PRECISIONS:
        model.set_inference_dtype(name)
        out[name if name == "float32" else f"{name} switched"] = model.score_samples(features)
    model.set_inference_dtype("float32")
    if train is not None:
        for name in PRECISIONS[1:]:
            fitted = copy.deepcopy(model)
            fitted.set_inference_dtype(name)
            fitted.refit_nap(train, val)
            out[f"{name} fitted"] = fitted.score_samples(features)
    return out


def precision_auroc(dataset: str, model_path: str | None, seeds: tuple[int, ...] = (0,)) -> list[str]:
    """AUROC cost of each precision on the test rows of a by-trial split (the model's own split when given)."""
    from slipviz.evaluation.experiment import TrainConfig, run
    from slipviz.evaluation.split import make_split
    from slipviz.features.dataset import FeatureTable

    torch.set_num_threads(2)
    table = FeatureTable.load(dataset)
    lines = [f"precision cost on {dataset} (test rows, by trial)"]
    for seed in seeds:
        if model_path:
            model = SlipDetector.load(model_path)
            context = model.training_context_
            split = make_split(table, context["protocol"], context["seed"])
        else:
            model, _, split = run(table, TrainConfig(seed=seed, max_false_alarms_per_min=None))
        table_m = table.with_modalities(model.modalities)
        sub = table_m.select(split.test)
        n_comp = len(model.detector_.nap_.singular_values)
        title = f"seed {split.seed}, {int(split.test.sum())} rows, {n_comp} NAP components"
        train, val = (table_rows(table_m, mask, model.modalities) for mask in (split.train, split.val))
        scores = scores_by_precision(model, sub.features, train, val)
        lines += auroc_rows(sub.label, scores, title)
        for condition in sorted(set(sub.condition)):
            mask = np.asarray(sub.condition) == condition
            if 0 < sub.label[mask].sum() < mask.sum():
                lines += auroc_rows(sub.label[mask], {k: v[mask] for k, v in scores.items()}, f"  condition {condition}")
        if model_path:
            break
    return lines


def real_auroc(root: Path, seeds: tuple[int, ...] = (0,)) -> list[str]:
    """AUROC cost of each precision on each real table (F/T + mic, by trial, today's defaults)."""
    from slipviz.evaluation.experiment import TrainConfig, fit_detector
    from slipviz.evaluation.split import make_split
    from slipviz.features.dataset import table_from_authors

    torch.set_num_threads(2)
    paths = sorted(root.glob("data_sum*.csv"))
    if not paths:
        return [f"real tables not found under {root}; skipped"]
    lines = [f"precision cost on the real tables under {root} (F/T + mic, test rows, by trial)"]
    for path in paths:
        table = table_from_authors(path)
        for seed in seeds:
            split = make_split(table, "trial", seed)
            model = fit_detector(table, split, TrainConfig(seed=seed), ("ft", "mic"))
            features, train, val = (table_rows(table, mask, model.modalities) for mask in (split.test, split.train, split.val))
            scores = scores_by_precision(model, features, train, val)
            lines += auroc_rows(table.label[split.test], scores, f"{path.name} seed {seed}")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=200)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--fit-rows", type=int, default=8000, help="rows for the NAP-fit comparison (> 5482: gram path)")
    parser.add_argument("--skip-training", action="store_true")
    parser.add_argument("--auroc", metavar="DATASET.npz", help="also measure each precision's AUROC cost on a dataset")
    parser.add_argument("--auroc-model", metavar="MODEL", help="with --auroc: a model trained on it (its split), not a new one")
    parser.add_argument("--real", nargs="?", const=str(REAL_ROOT), metavar="ROOT",
                        help="also measure each precision's AUROC cost on the authors' real tables")
    parser.add_argument("--seeds", default="0", help="comma-separated training seeds of --auroc (without a model) and --real")
    parser.add_argument("--skip-timing", action="store_true", help="only the AUROC measurements")
    parser.add_argument("--precisions-only", action="store_true",
                        help="of the timings only the per-frame precisions against float32 (no authors' baseline, throughput, training)")
    parser.add_argument("--precisions", default=",".join(PRECISIONS[1:]), help="with --precisions-only: which, comma-separated")
    parser.add_argument("--paper-baseline", action="store_true", help="also time the tall SVD at 30.8K rows (minutes)")
    args = parser.parse_args()
    start_load = load()
    print(f"load average at start (1/5/15 min): {start_load}; torch {torch.__version__}, {os.cpu_count()} CPUs")
    lines = []
    if args.precisions_only and not args.skip_timing:
        chosen = ("float32",) + tuple(p for p in args.precisions.split(",") if p != "float32")
        lines += precision_latency(precision_models(chosen), args.frames, args.runs)
    elif not args.skip_timing:
        models = precision_models()
        authors = AuthorsStyle(models["float32"])
        lines += latency(models["float32"], authors, args.frames, args.runs)
        lines += precision_latency(models, args.frames, args.runs)
        lines += throughput(models, authors, args.runs)
        del models
    if not args.skip_training and not args.skip_timing and not args.precisions_only:
        lines += training(args.fit_rows, args.paper_baseline)
    seeds = tuple(int(s) for s in args.seeds.split(","))
    if args.auroc:
        lines += precision_auroc(args.auroc, args.auroc_model, seeds)
    if args.real:
        lines += real_auroc(Path(args.real), seeds)
    print("\n".join(lines))
    print(f"load average at end (1/5/15 min): {load()}")


if __name__ == "__main__":
    main()
