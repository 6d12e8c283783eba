"""RaPP scores (Kim et al., ICLR 2020): NAP, SAP and the plain reconstruction error.

d(x) = [x - x_hat, H_1(x) - H_1(x_hat), ..., H_L(x) - H_L(x_hat)], the
differences at the input and after every encoder layer (5482 values for a
1728-wide input). NAP(x) = ||(d(x) - mu)^T V S^-1||^2 with mu, V, S from the
SVD of the centred training differences (the paper's formula). The authors'
code divides each rotated coordinate by its training standard deviation
(s_j / sqrt(n)) and averages over components: that is NAP * n / k, the same
ranking. SAP(x) = ||d(x)||^2.

Shrinkage (opt-in: a number, or "auto"; the default 0 is the paper's NAP): each retained
variance s_j^2 becomes s_j^2 + lambda * mean(s^2). With fewer training rows
than differences (the demo: 600 rows, 5482 values) the smallest s_j measure
noise, so a held-out normal row scores 60-900x a training row and the score
ranks rows by those directions; "auto" takes the smallest lambda under which
held-out normal rows score like training rows (``choose_shrinkage``), which is
0, the paper's NAP, where the training rows suffice (the real tables).

Inference uses exact algebra: the Gram form V S^-2 V^T is factored as R^T R
with R upper trapezoidal (QR of (V S^-1)^T), so ||R (d - mu)||^2 needs about
half the multiply-adds and memory of the dense rotation, and R is stored by
row blocks that skip the zero lower part.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
import torch

from .autoencoder import Autoencoder, FoldedAutoencoder
from .weight_only import WEIGHT_ONLY, DeflatedFactor, quantize_autoencoder

SCORE_KINDS: tuple[str, ...] = ("nap", "sap", "recon")
#: Inference precisions -> the dtype weights are stored in. float32 is exact (the default).
#: bfloat16 (AMX / AVX512-BF16 matmuls) is an opt-in approximation for batch throughput: it
#: rounds the differences d(x), which the whitening amplifies in the low-variance directions.
#: float16 and int8 (opt-in: model/weight_only.py) store every weight in 2 or 1 bytes, for
#: batch-1 latency on the robot: float16 weight-only with float32 activations, int8 with 7-bit
#: activations and exact integer accumulation (a row scores the same in any batch). Their AUROC
#: cost: benchmarks/bench_detector.py --auroc / --real.
INFERENCE_DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16, "int8": torch.int8,
}


def default_rtol(n_samples: int, n_dims: int) -> float:
    """Relative cut-off for singular values: float32 eps * sqrt(max(n, dim)).

    The differences are computed in float32, so D carries a rounding-noise
    matrix whose largest singular value grows like eps * (sqrt(n) + sqrt(dim))
    (random-matrix bound). Measured on the paper's shapes (1500 x 5482, a
    float64 copy of the same AE) that noise was 4e-8 * max(s); this cut-off is
    about 200x above it and below the genuine spectrum (all 1499 real
    components were > 1e-5 * max(s)). numpy's matrix_rank rule,
    max(n, dim) * eps, dropped a third of the real components there. Exactly
    degenerate directions are certain: the code layer is a linear function of
    layer 4, so rank(D) <= dim - bottleneck, and rank <= n - 1 when n <= dim.
    """
    return float(np.finfo(np.float32).eps) * math.sqrt(max(n_samples, n_dims))


def differences(model: Autoencoder, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference d(x) from the module itself (eval mode expected) and x_hat."""
    hidden = model.encode_layers(x)
    x_hat = model.decode(hidden[-1])
    hidden_hat = model.encode_layers(x_hat)
    parts = [x - x_hat] + [h - g for h, g in zip(hidden, hidden_hat)]
    return torch.cat(parts, dim=1), x_hat


def difference_matrix(model: Autoencoder, x: np.ndarray, batch_size: int = 4096) -> np.ndarray:
    """d(x) for every row, float32 (n, dim), in batches under inference_mode."""
    model.eval()
    rows = []
    with torch.inference_mode():
        for start in range(0, len(x), batch_size):
            batch = torch.from_numpy(np.ascontiguousarray(x[start : start + batch_size], dtype=np.float32))
            rows.append(differences(model, batch)[0].numpy())
    return np.concatenate(rows, axis=0)


def scoring_autoencoder(folded: FoldedAutoencoder, dtype: torch.dtype) -> FoldedAutoencoder:
    """The folded AE as the scorer of ``dtype`` runs it (weight-only layers, a cast copy, or itself)."""
    if dtype in WEIGHT_ONLY:
        return quantize_autoencoder(folded, WEIGHT_ONLY[dtype])
    return folded if dtype == torch.float32 else folded.to(dtype)


def tap_scales(folded: FoldedAutoencoder) -> torch.Tensor:
    """float64 (dim,) scale from pre- to post-BatchNorm differences (ones for x - x_hat)."""
    return torch.cat([torch.ones(folded.decoder[-1].bias.shape[0]), *folded.tap_scales]).double()


def differences_pre(folded: FoldedAutoencoder, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(d with pre-BatchNorm taps, x - x_hat) through ``folded`` at whatever precision it runs."""
    taps = folded.encode_taps(x)
    x_hat = folded.decode(taps[-1])
    taps_hat = folded.encode_taps(x_hat)
    residual = x - x_hat
    return torch.cat([residual] + [t - u for t, u in zip(taps, taps_hat)], dim=1), residual


def scored_difference_matrix(folded: FoldedAutoencoder, dtype: torch.dtype, x: np.ndarray, batch_size: int = 4096) -> np.ndarray:
    """d(x) for every row as the scorer of ``dtype`` computes it (float32 (n, dim), BatchNorm scales applied).

    Why: the whitening divides by the training spread of every direction of d, down to
    ~1e-5 of the largest; a reduced-precision forward pass moves d by far more than that
    along the weak directions, so statistics fitted on float32 differences rank its
    differences by their rounding. Fitted on these rows, the rounding is part of the
    spread the whitening measures.
    """
    ae = scoring_autoencoder(folded, dtype)
    scale = tap_scales(folded).float()
    rows = []
    with torch.inference_mode():
        for start in range(0, len(x), batch_size):
            batch = torch.from_numpy(np.ascontiguousarray(x[start : start + batch_size], dtype=np.float32))
            if dtype not in WEIGHT_ONLY:
                batch = batch.to(dtype)
            rows.append((differences_pre(ae, batch)[0].float() * scale).numpy())
    return np.concatenate(rows, axis=0)


@dataclass(frozen=True)
class NAPStatistics:
    """Training statistics: mean of d, retained singular values and right singular vectors."""

    mean: np.ndarray  # (dim,) float64
    singular_values: np.ndarray  # (k,) float64, descending, all above the cut-off
    components: np.ndarray  # (dim, k) float64, columns = V
    n_samples: int
    n_dropped: int  # components removed by the tiny-singular-value guard (or the opt-in truncation)
    shrinkage: float = 0.0  # lambda: s_j^2 -> s_j^2 + lambda * mean(s^2) in the whitening (0: the paper's NAP)

    def scales(self) -> np.ndarray:
        """(k,) the divisors of the rotated coordinates: s_j, or sqrt(s_j^2 + lambda * mean(s^2)) when shrunk."""
        if not self.shrinkage:
            return self.singular_values
        squared = np.square(self.singular_values)
        return np.sqrt(squared + self.shrinkage * squared.mean())

    def with_shrinkage(self, shrinkage: float) -> "NAPStatistics":
        return dataclasses.replace(self, shrinkage=float(shrinkage))


def fit_nap(
    d: np.ndarray,
    rtol: float | None = None,
    n_components: int | None = None,
    chunk_rows: int = 8192,
) -> NAPStatistics:
    """SVD statistics of training differences ``d`` (n, dim).

    n >= dim: eigen-decomposition of the float64 Gram matrix accumulated in
    chunks (no n x dim float64 copy); n < dim: thin SVD of the centred rows.
    Components with s <= max(s) * rtol are dropped (``default_rtol`` when None).
    ``n_components`` additionally keeps only the largest ones: an approximation,
    opt-in.
    """
    n, dim = d.shape
    if n < 2:
        raise ValueError("NAP needs at least 2 training rows")
    mean = d.mean(axis=0, dtype=np.float64)
    if n >= dim:
        gram = np.zeros((dim, dim), dtype=np.float64)
        for start in range(0, n, chunk_rows):
            block = d[start : start + chunk_rows].astype(np.float64) - mean
            gram += block.T @ block
        # torch's LAPACK (MKL) is faster here than numpy's OpenBLAS; same float64 algebra.
        eigenvalues, vectors = (t.numpy() for t in torch.linalg.eigh(torch.from_numpy(gram)))
        order = np.argsort(eigenvalues)[::-1]
        singular = np.sqrt(np.clip(eigenvalues[order], 0.0, None))
        vectors = vectors[:, order]
    else:
        _, singular, vt = np.linalg.svd(d.astype(np.float64) - mean, full_matrices=False)
        vectors = vt.T
    cutoff = singular[0] * (default_rtol(n, dim) if rtol is None else rtol)
    keep = int(np.count_nonzero(singular > cutoff))
    if n_components is not None:
        keep = min(keep, int(n_components))
    if keep < 1:
        raise ValueError("all singular values of the training differences are ~0 (constant data?)")
    return NAPStatistics(
        mean=mean,
        singular_values=singular[:keep].copy(),
        components=np.ascontiguousarray(vectors[:, :keep]),
        n_samples=n,
        n_dropped=len(singular) - keep,
    )


def whitening_factor(stats: NAPStatistics) -> np.ndarray:
    """R (k, dim), upper trapezoidal, with R^T R = V S^-2 V^T (QR of (V S^-1)^T)."""
    projection = stats.components / stats.scales()  # (dim, k)
    # MKL's QR via torch: ~3x numpy's at these sizes; R^T R is the same whatever the row signs.
    r = torch.linalg.qr(torch.from_numpy(np.ascontiguousarray(projection.T)), mode="r")[1].numpy()
    return np.triu(r)


#: lambdas "auto" tries, smallest first (0 = the paper's NAP); half-decades up to 100x the mean variance
SHRINKAGE_GRID: tuple[float, ...] = (0.0,) + tuple(float(f"{10 ** (e / 2):.3g}") for e in range(-8, 5))
#: "auto": held-out normal rows may score at most this many times the training rows (medians)
HELD_OUT_RATIO = 2.0


def choose_shrinkage(stats: NAPStatistics, d_train: np.ndarray, d_val: np.ndarray, max_ratio: float = HELD_OUT_RATIO,
                     grid: tuple[float, ...] = SHRINKAGE_GRID, max_rows: int = 4096, seed: int = 0) -> tuple[float, float]:
    """(lambda, ratio): the smallest lambda of `grid` whose median NAP of the held-out normal differences `d_val`
    is at most `max_ratio` times the median NAP of the training differences `d_train` (or the grid's lowest ratio
    when none is). Why: a score that is 60x higher on any unseen normal trial than on the rows it was fitted on
    measures its own fit, not the slip; needing only normal rows, it is chosen without a single slip label.
    At most `max_rows` training rows (a seeded sample) enter the medians.
    """
    if len(d_train) > max_rows:
        d_train = d_train[np.sort(np.random.default_rng(seed).choice(len(d_train), max_rows, replace=False))]
    squared = np.square(stats.singular_values)
    rotated = [np.square((d.astype(np.float64) - stats.mean) @ stats.components) for d in (d_train, d_val)]
    ratios = []
    for lam in grid:
        variance = squared + lam * squared.mean()
        train, held_out = (np.median(r @ (1.0 / variance)) for r in rotated)
        ratios.append(held_out / train)
        if ratios[-1] <= max_ratio:
            return float(lam), float(ratios[-1])
    best = int(np.argmin(ratios))
    return float(grid[best]), float(ratios[best])


def block_bounds(n_rows: int, block_rows: int | None = None) -> list[int]:
    """Row boundaries of the stored blocks of R (about 16 blocks, at least 64 rows each)."""
    size = block_rows or max(64, math.ceil(n_rows / 16))
    return list(range(0, n_rows, size)) + [n_rows]


def pack_factor(r: np.ndarray, bounds: list[int]) -> np.ndarray:
    """Flat float64 concatenation of the blocks R[a:b, a:] (the zeros are not stored)."""
    return np.concatenate([r[a:b, a:].ravel() for a, b in zip(bounds[:-1], bounds[1:])])


def unpack_factor(packed: np.ndarray, bounds: list[int], n_dims: int) -> list[np.ndarray]:
    blocks, offset = [], 0
    for a, b in zip(bounds[:-1], bounds[1:]):
        size = (b - a) * (n_dims - a)
        blocks.append(packed[offset : offset + size].reshape(b - a, n_dims - a))
        offset += size
    if offset != packed.size:
        raise ValueError("packed NAP factor has the wrong size")
    return blocks


class FusedScorer:
    """Fast scores: folded AE and the block-triangular NAP factor, exact in float32 (default).

    ``dtype=torch.bfloat16`` (opt-in) runs every matmul in bfloat16 (AMX): several
    times the batch throughput, an approximation of the scores. ``dtype=torch.float16``
    / ``torch.int8`` (opt-in) store the AE layers and the blocks of R in 2 / 1 bytes
    (model/weight_only.py, R deflated there): half / a quarter of the bytes read per
    frame, approximations.

    The BatchNorm scales of the encoder taps are folded into the columns of R
    and R mu is precomputed, so NAP(x) = sum_blocks ||R_b d_pre(x)[a_b:] - c_b||^2.
    A reduced-precision R is deflated by the strongest training directions first
    (weight_only.DeflatedFactor).
    """

    def __init__(
        self,
        folded: FoldedAutoencoder,
        mean: np.ndarray,
        blocks: list[np.ndarray],
        bounds: list[int],
        dtype: torch.dtype = torch.float32,
        components: np.ndarray | None = None,
    ):
        if dtype not in INFERENCE_DTYPES.values():
            raise ValueError(f"inference dtype must be one of {tuple(INFERENCE_DTYPES)}, got {dtype}")
        self.dtype = dtype
        self.tap_scale = tap_scales(folded)
        self.tap_scale_f32 = self.tap_scale.float()
        self.starts = bounds[:-1]
        self.weight_only = dtype in WEIGHT_ONLY
        if self.weight_only:
            self._init_weight_only(folded, mean, blocks, WEIGHT_ONLY[dtype], components)
            return
        self.folded = scoring_autoencoder(folded, dtype)
        scale = self.tap_scale.numpy()
        # Each block (out_b, in_b) row-major, multiplied as d @ block.T: at batch 1 MKL reads it twice as fast
        # as the transposed copy (in_b, out_b) it held before (paper shapes: 4.1 against 7.8 ms for R, one
        # thread; batch 256 unchanged, 1.02x). The rounding of a score differs from that layout's (~1e-6).
        self.blocks: list[torch.Tensor] = []
        self.offsets: list[torch.Tensor] = []
        for a, block in zip(self.starts, blocks):
            # R d_post - R mu with d_post = scale * d_pre  ->  (R diag(scale)) d_pre - R mu
            scaled = block * scale[None, a:]
            self.blocks.append(torch.from_numpy(np.ascontiguousarray(scaled, dtype=np.float32)).to(dtype))
            self.offsets.append(torch.from_numpy((block @ mean[a:]).astype(np.float32)).to(dtype))

    def _init_weight_only(self, folded: FoldedAutoencoder, mean: np.ndarray, blocks: list[np.ndarray], layer_type: type,
                          components: np.ndarray | None) -> None:
        self.folded = scoring_autoencoder(folded, self.dtype)
        # R itself (not R diag(scale)) is stored, applied to d_post - mu: centring first keeps
        # the rounding error proportional to d - mu, not to d (which R mu would cancel).
        self.weight_only_r = DeflatedFactor.quantize(blocks, self.starts, components, layer_type)
        self.neg_mean_f32 = torch.from_numpy(-mean.astype(np.float32))

    def differences_pre(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(d with pre-BatchNorm taps, x - x_hat)."""
        return differences_pre(self.folded, x)

    def score(self, x: torch.Tensor, kind: str = "nap") -> torch.Tensor:
        """Scores of a float32 batch (n, n_features) as float64 (n,)."""
        if not self.weight_only:
            x = x.to(self.dtype)
        if kind == "recon":
            taps = self.folded.encode_taps(x)
            residual = x - self.folded.decode(taps[-1])
            return residual.double().square().sum(dim=1)
        d, _ = self.differences_pre(x)
        if kind == "sap":
            return (d.float() * self.tap_scale_f32).double().square().sum(dim=1)
        return self.nap(d)

    def nap(self, d: torch.Tensor) -> torch.Tensor:
        """NAP of pre-BatchNorm differences: one addmm per stored block of R, one reduction.

        Squares are taken in float32 and summed in float64, as before; one
        reduction over the concatenated blocks instead of three small ops per
        block. At batch 1 the cost is reading R (~64 MB float32 at the paper's
        shapes): memory bandwidth, not arithmetic.
        """
        if self.weight_only:
            centred = torch.addcmul(self.neg_mean_f32, d, self.tap_scale_f32)  # d_post - mu
            z = self.weight_only_r(centred)
            return z.square().sum(dim=1, dtype=torch.float64)
        z = torch.cat(
            [torch.addmm(offset, d[:, a:], block.T, beta=-1.0) for a, block, offset in zip(self.starts, self.blocks, self.offsets)],
            dim=1,
        )
        return z.float().square().sum(dim=1, dtype=torch.float64)
