"""Weight-only reduced-precision storage for fast batch-1 scoring (opt-in ``inference_dtype``).

At batch 1 a frame is bound by reading the weights (~105 MB in float32 at the
paper's shapes), not by arithmetic, so fewer bytes per weight is the lever.
Both layers below keep float32 inputs and outputs and run in a fused library
kernel that expands the stored weights in registers and accumulates in float32:

* ``Float16Linear`` ("float16", half the bytes): FBGEMM's fp16 GEMM
  (``quantized.linear_dynamic_fp16``): float32 activations, float16 weights
  (11 significant bits). Each row is divided by its largest |w| first, so
  weights of any magnitude fit float16's range; the scale is applied to the
  float32 output.
* ``Int8Linear`` ("int8", a quarter of the bytes): aten's
  ``_weight_int8pack_mm``. W ~ diag(row) Q diag(col) with int8 Q: ``col``
  (float32) is each input column's largest |W|, ``row`` (bfloat16) maps the
  row's largest normalised value to 127; without the column scale the NAP
  whitening factor (columns spanning orders of magnitude) lost 0.09 AUROC.
  The kernel takes and returns bfloat16, so activations and outputs are also
  rounded to 8 significant bits. Its input must be contiguous and, for more
  than one row, a multiple of 16 wide (it reads past the end otherwise): Q is
  zero-padded to a multiple of ``ALIGN`` columns and the input padded to match.

What each costs in AUROC (the whitening amplifies errors of d(x) in its
low-variance directions): benchmarks/bench_detector.py --auroc / --real.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from .autoencoder import FoldedAutoencoder

#: Strongest principal directions of the training differences taken out of the NAP input
#: in float32 before the weight-only R multiplies it (nap.FusedScorer): 64 x 5482 x 4 B x 3
#: (V_m, V_m^T, R V_m) = 4.2 MB at the paper's shapes. On a real table 20 left 0.001 AUROC
#: of R's int8 cost, 64-100 left <= 0.0006.
DEFLATION = 64

#: Column padding of int8 Q: a multiple of the kernel's 16-wide loads, whole cache lines.
ALIGN = 64


def _nonzero(scale: torch.Tensor) -> torch.Tensor:
    """Scales of all-zero rows / columns set to 1 (their weights stay 0)."""
    return torch.where(scale > 0, scale, torch.ones_like(scale))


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
                 activation: bool = False) -> "Int8Linear":
        """Symmetric int8 of ``weight`` (out, in), computed in float64; zero rows / columns stay zero."""
        w = torch.as_tensor(weight).double()
        col = _nonzero(w.abs().amax(dim=0))
        normalised = w / col
        # Row scale rounded to bfloat16 first, so Q * row is exactly what the kernel multiplies
        # (the clamp absorbs a scale rounded down).
        row = _nonzero((normalised.abs().amax(dim=1) / 127.0).to(torch.bfloat16).double())
        q = torch.round(normalised / row[:, None]).clamp_(-127, 127).to(torch.int8)
        q = F.pad(q, (0, -w.shape[1] % ALIGN)).contiguous()
        return cls(q, row.to(torch.bfloat16), col.float(), None if bias is None else bias.float().contiguous(), activation)

    @staticmethod
    def unsupported() -> str | None:
        return None  # aten has a generic (slower) path where AVX-512 is missing

    @property
    def weight_bytes(self) -> int:
        return self.q.numel()

    def dequantized(self) -> torch.Tensor:
        """The float64 (out, in) matrix this layer multiplies by (for tests and error checks)."""
        return self.q[:, : self.col.shape[0]].double() * self.row.double()[:, None] * self.col.double()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        a = F.pad((x * self.col).to(torch.bfloat16), (0, self.q.shape[1] - x.shape[1]))  # a fresh contiguous copy
        y = torch.ops.aten._weight_int8pack_mm(a, self.q, self.row)
        return y.float() if self.bias is None else torch.add(self.bias, y)  # promotes to float32


@dataclass(frozen=True)
class Float16Linear:
    """y = (x @ (W / row)^T) * row + bias with W / row stored as float16; x, y and the accumulation float32."""

    packed: Any  # FBGEMM's packed float16 weight (a torch ScriptObject)
    row: torch.Tensor  # (out,) float32
    bias: torch.Tensor | None  # (out,) float32
    shape: tuple[int, int]  # (out, in)
    activation: bool = False

    @staticmethod
    def unsupported() -> str | None:
        """Why this machine cannot run it, or None."""
        if "fbgemm" not in torch.backends.quantized.supported_engines:
            return "float16 needs FBGEMM (an x86 build of torch), which this torch lacks; use float32"
        return None

    @classmethod
    def quantize(cls, weight: "np.ndarray | torch.Tensor", bias: "torch.Tensor | None" = None,
                 activation: bool = False) -> "Float16Linear":
        w = torch.as_tensor(weight).double()
        row = _nonzero(w.abs().amax(dim=1))
        packed = torch.ops.quantized.linear_prepack_fp16((w / row[:, None]).float().contiguous(), None)
        return cls(packed, row.float(), None if bias is None else bias.float().contiguous(), tuple(w.shape), activation)

    @property
    def weight_bytes(self) -> int:
        return 2 * self.shape[0] * self.shape[1]

    def dequantized(self) -> torch.Tensor:
        weight, _ = torch.ops.quantized.linear_unpack_fp16(self.packed)
        return weight.double() * self.row.double()[:, None]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        y = torch.ops.quantized.linear_dynamic_fp16(x, self.packed)
        return y.mul_(self.row) if self.bias is None else torch.addcmul(self.bias, y, self.row)


#: storage dtype of an inference_dtype -> its weight-only layer
WEIGHT_ONLY: dict[torch.dtype, type] = {torch.int8: Int8Linear, torch.float16: Float16Linear}


def quantize_autoencoder(folded: FoldedAutoencoder, layer_type: type) -> FoldedAutoencoder:
    """The same folded AE with every layer stored by ``layer_type`` (taps, scales and activations unchanged)."""
    layer = lambda l: layer_type.quantize(l.weight_t.t(), l.bias, activation=l.activation)  # noqa: E731
    return dataclasses.replace(folded, encoder=tuple(map(layer, folded.encoder)), decoder=tuple(map(layer, folded.decoder)))
