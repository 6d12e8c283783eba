"""Weight-only int8 storage for fast batch-1 scoring (the opt-in ``inference_dtype="int8"``).

At batch 1 a frame is bound by reading the weights (~105 MB in float32 at the
paper's shapes), not by arithmetic, so a quarter of the bytes is the lever.
Each matrix W (out, in) is stored as int8 Q with two scale vectors,
W ~ diag(row) Q diag(col): ``col`` (float32) is each input column's largest
|W|, ``row`` (bfloat16) maps the row's largest normalised value to 127. The
column scale is what makes int8 usable for the NAP whitening factor: its
columns span orders of magnitude (folded BatchNorm scales, low-variance
directions), and a per-row scale alone lost 0.09 AUROC on a trained model
while row x column scales lost none (benchmarks/bench_detector.py --auroc).

The product runs in aten's fused ``_weight_int8pack_mm`` (AVX-512: int8
weights expanded in registers, float32 accumulation); it takes bfloat16
activations and returns bfloat16, a relative rounding of 2^-9 each way, far
below the int8 step. Two constraints of that kernel are handled here, not by
callers: the input must be contiguous and, for more than one row, its width a
multiple of 16 (it reads past the end otherwise), so Q is zero-padded to a
multiple of ``ALIGN`` columns and the input padded to match.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from .autoencoder import FoldedAutoencoder

#: Column padding of Q: a multiple of the kernel's 16-wide (bf16 x 32 B) loads, whole cache lines.
ALIGN = 64


@dataclass(frozen=True)
class Int8Linear:
    """y = (x * col) @ (diag(row) Q)^T + bias: int8 Q, float32 accumulation; x and y float32."""

    q: torch.Tensor  # (out, in rounded up to ALIGN) int8, zero padding
    row: torch.Tensor  # (out,) bfloat16
    col: torch.Tensor  # (in,) float32
    bias: torch.Tensor | None  # (out,) float32
    activation: bool = False  # LeakyReLU after it, inside a FoldedAutoencoder

    @classmethod
    def quantize(cls, weight: "np.ndarray | torch.Tensor", bias: "torch.Tensor | None" = None,
                 col: "torch.Tensor | None" = None, activation: bool = False) -> "Int8Linear":
        """Symmetric int8 of ``weight`` (out, in), computed in float64; zero rows / columns stay zero.

        ``col``: column scales shared with other blocks of one matrix (None: this matrix's own).
        """
        w = torch.as_tensor(weight).double()
        if col is None:
            col = w.abs().amax(dim=0)
            col = torch.where(col > 0, col, torch.ones_like(col))
        normalised = w / col.double()
        # Row scale rounded to bfloat16 first, so Q * row is exactly what the kernel multiplies
        # (the clamp absorbs a scale rounded down).
        row = (normalised.abs().amax(dim=1) / 127.0).to(torch.bfloat16).double()
        row = torch.where(row > 0, row, torch.ones_like(row))
        q = torch.round(normalised / row[:, None]).clamp_(-127, 127).to(torch.int8)
        q = F.pad(q, (0, -w.shape[1] % ALIGN)).contiguous()
        return cls(q, row.to(torch.bfloat16), col.float(), None if bias is None else bias.float().contiguous(), activation)

    @property
    def in_features(self) -> int:
        return self.col.shape[0]

    def dequantized(self) -> torch.Tensor:
        """The float64 (out, in) matrix this layer multiplies by (for tests and error checks)."""
        return self.q[:, : self.in_features].double() * self.row.double()[:, None] * self.col.double()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        y = self.product(scaled_input(x, self.col, self.q.shape[1]))
        return y.float() if self.bias is None else torch.add(self.bias, y)  # promotes to float32

    def product(self, a: torch.Tensor) -> torch.Tensor:
        """(Q diag(row)^T applied to) an already column-scaled bfloat16 input padded to Q's width: bfloat16 out."""
        return torch.ops.aten._weight_int8pack_mm(a.contiguous(), self.q, self.row)


def scaled_input(x: torch.Tensor, col: torch.Tensor, width: int) -> torch.Tensor:
    """x * col as bfloat16, zero-padded to ``width`` columns: the kernel's input (a fresh contiguous copy)."""
    return F.pad((x * col).to(torch.bfloat16), (0, width - x.shape[1]))


def aligned_width(n: int) -> int:
    return n + (-n % ALIGN)


def quantize_autoencoder(folded: FoldedAutoencoder) -> FoldedAutoencoder:
    """The same folded AE with every layer in int8 (taps, scales and activations unchanged)."""
    layer = lambda l: Int8Linear.quantize(l.weight_t.t(), l.bias, activation=l.activation)  # noqa: E731
    return dataclasses.replace(folded, encoder=tuple(map(layer, folded.encoder)), decoder=tuple(map(layer, folded.decoder)))
