"""Detector latency, throughput and training-time benchmark (prints a table; not a test).

    PYTHONPATH=. python benchmarks/bench_detector.py [--n-train 6000] [--frames 300] [--skip-paper-scale]

A SlipDetector is trained briefly on random data of the paper's four
modalities (1728 integrated inputs, 5482 NAP differences). Every figure is
compared with a straightforward version of the authors' approach timed in the
same run: one frame at a time through the unfused modules in eval mode, and
the dense SVD rotation with every component in float64, (d - mu) @ V / s,
then the mean of squares.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from slipviz.model import SlipDetector
from slipviz.model.autoencoder import Autoencoder
from slipviz.model.nap import FusedScorer, NAPStatistics, block_bounds, difference_matrix, differences, fit_nap, whitening_factor


def random_features(n: int, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "hand_rgb": rng.random((n, 3, 32, 32), dtype=np.float32),
        "head_depth": rng.random((n, 1, 32, 32), dtype=np.float32),
        "ft": rng.random((n, 1), dtype=np.float32) * 400,
        "mic": rng.random((n, 13), dtype=np.float32) * 80 - 60,
    }


def frame(features: dict[str, np.ndarray], i: int) -> dict[str, np.ndarray]:
    return {k: v[i : i + 1] for k, v in features.items()}


def timed(fn, repeats: int) -> np.ndarray:
    for _ in range(min(10, repeats)):
        fn(0)
    out = np.empty(repeats)
    for i in range(repeats):
        start = time.perf_counter()
        fn(i)
        out[i] = time.perf_counter() - start
    return out * 1e3


class AuthorsStyle:
    """Unfused modules per frame, dense float64 rotation with all components, mean of squares."""

    def __init__(self, model: SlipDetector, d_train: np.ndarray):
        self.model = model
        full = fit_nap(d_train, rtol=0.0)  # no guard, as in their code
        z = (d_train.astype(np.float64) - full.mean) @ full.components
        self.mean, self.rotation, self.std = full.mean, full.components, z.std(axis=0)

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


def row(name: str, ours: float, base: float | None, unit: str, better: str = "lower") -> str:
    ratio = "" if base is None else f"{(base / ours if better == 'lower' else ours / base):8.1f}x"
    base_text = "" if base is None else f"{base:12.2f}"
    return f"{name:<44}{ours:12.2f}{base_text:>12} {unit:<9}{ratio}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-train", type=int, default=6000)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--skip-paper-scale", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(2)
    lines = []

    train, val, test = random_features(args.n_train, 0), random_features(1000, 1), random_features(2048, 2)
    t0 = time.perf_counter()
    model = SlipDetector(max_epochs=2).fit(train, val)
    fit_s = time.perf_counter() - t0
    det = model.detector_
    X_train = model.transform(train)
    d_train = difference_matrix(det.autoencoder_, X_train)
    kept = len(det.nap_.singular_values)
    print(f"trained on {args.n_train} random frames in {fit_s:.1f} s; NAP keeps {kept} of {d_train.shape[1]} components")

    t0 = time.perf_counter()
    fit_nap(d_train)
    whitening_factor(det.nap_)
    ours_nap_fit = time.perf_counter() - t0
    t0 = time.perf_counter()
    np.linalg.svd(d_train.astype(np.float64) - d_train.mean(axis=0), full_matrices=False)
    base_nap_fit = time.perf_counter() - t0

    authors = AuthorsStyle(model, d_train)
    scorer = det._scorer
    torch.set_num_threads(1)
    with torch.inference_mode():
        x1 = [torch.from_numpy(model.transform(frame(test, i))) for i in range(args.frames)]
        d1 = [scorer.differences_pre(x)[0] for x in x1]
        ours = {
            "integration": timed(lambda i: model.transform(frame(test, i)), args.frames),
            "autoencoder (d(x))": timed(lambda i: scorer.differences_pre(x1[i]), args.frames),
            "NAP": timed(lambda i: nap_only(scorer, d1[i]), args.frames),
            "total (dict -> score)": timed(lambda i: model.score_samples(frame(test, i)), args.frames),
        }
        da = [authors.differences(x) for x in x1]
        base = {
            "integration": timed(lambda i: authors.integrate(frame(test, i)), args.frames),
            "autoencoder (d(x))": timed(lambda i: authors.differences(x1[i]), args.frames),
            "NAP": timed(lambda i: authors.nap(da[i]), args.frames),
            "total (dict -> score)": timed(lambda i: authors.score(frame(test, i)), args.frames),
        }
    lines.append(f"{'per frame, batch 1, 1 thread':<44}{'slipviz':>12}{'authors':>12} {'unit':<9}speed-up")
    for key in ours:
        for stat, fn in (("p50", np.median), ("p99", lambda a: np.percentile(a, 99))):
            lines.append(row(f"  {key} {stat}", fn(ours[key]), fn(base[key]), "ms"))

    # Opt-in approximation: keep only the largest components.
    for k in (1000, 2000):
        if k < kept:
            stats = det.nap_
            cut = NAPStatistics(stats.mean, stats.singular_values[:k], stats.components[:, :k], stats.n_samples, 0)
            bounds = block_bounds(k)
            r = whitening_factor(cut)
            approx = FusedScorer(scorer.folded, stats.mean, [r[a:b, a:] for a, b in zip(bounds[:-1], bounds[1:])], bounds)
            X_test = model.transform(test)
            with torch.inference_mode():
                t = timed(lambda i: nap_only(approx, d1[i]), args.frames)
                exact_s = scorer.score(torch.from_numpy(X_test)).numpy()
                approx_s = approx.score(torch.from_numpy(X_test)).numpy()
            rho = np.corrcoef(np.argsort(np.argsort(exact_s)), np.argsort(np.argsort(approx_s)))[0, 1]
            lines.append(row(f"  NAP p50, opt-in top {k} comps (rank rho {rho:.3f})", np.median(t), np.median(base["NAP"]), "ms"))

    torch.set_num_threads(2)
    lines.append(f"{'throughput, 2 threads':<44}")
    loop_n = 200
    t0 = time.perf_counter()
    with torch.inference_mode():
        for i in range(loop_n):
            authors.score(frame(test, i))
    base_fps = loop_n / (time.perf_counter() - t0)
    for batch in (256, 1024):
        chunk = {k: v[:batch] for k, v in test.items()}
        model.score_samples(chunk)
        t0 = time.perf_counter()
        reps = 3
        for _ in range(reps):
            model.score_samples(chunk)
        fps = reps * batch / (time.perf_counter() - t0)
        lines.append(row(f"  batch {batch} (dict -> score) vs per-frame loop", fps, base_fps, "frames/s", "higher"))

    lines.append(f"{'training':<44}")
    lines.append(row(f"  NAP fit at n={args.n_train} (gram+eigh+QR vs SVD)", ours_nap_fit, base_nap_fit, "s"))
    if not args.skip_paper_scale:
        n_paper, epochs = 30_800, 20
        X = np.random.default_rng(3).random((n_paper, 1728), dtype=np.float32)
        ae = Autoencoder(1728, seed=0)
        opt = torch.optim.Adam(ae.parameters(), lr=1e-3)
        t0 = time.perf_counter()
        ae.train()
        data = torch.from_numpy(X)
        for index in np.array_split(np.random.default_rng(0).permutation(n_paper), 5):
            batch = data[torch.from_numpy(index)]
            loss = (ae(batch) - batch).square().sum()
            opt.zero_grad()
            loss.backward()
            opt.step()
        epoch_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        stats = fit_nap(difference_matrix(ae.eval(), X))
        whitening_factor(stats)
        nap_s = time.perf_counter() - t0
        total = epochs * epoch_s + nap_s
        lines.append(row(f"  one epoch at 30.8K x 1728 (batch 7000)", epoch_s, None, "s"))
        lines.append(row(f"  NAP fit at 30.8K (d(x) + gram + eigh + QR)", nap_s, None, "s"))
        lines.append(row(f"  estimated 20 epochs + NAP fit (measured 1 epoch)", total, None, "s"))
    print("\n".join(lines))


def nap_only(scorer: FusedScorer, d: torch.Tensor) -> torch.Tensor:
    total = torch.zeros(d.shape[0], dtype=torch.float64)
    for a, block_t, offset in zip(scorer.starts, scorer.blocks, scorer.offsets):
        total += torch.addmm(offset, d[:, a:], block_t, alpha=1.0, beta=-1.0).square().sum(dim=1, dtype=torch.float64)
    return total


if __name__ == "__main__":
    main()
