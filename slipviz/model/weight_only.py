"""Reduced-precision storage for fast batch-1 scoring (opt-in ``inference_dtype``).

At batch 1 a frame is bound by reading the weights (~105 MB in float32 at the
paper's shapes), not by arithmetic, so fewer bytes per weight is the lever.
Both layers below keep float32 inputs and outputs and run in FBGEMM kernels:

* ``Float16Linear`` ("float16", half the bytes, weight-only): FBGEMM's fp16
  GEMM (``quantized.linear_dynamic_fp16``): float32 activations, float16
  weights (11 significant bits), float32 accumulation. Each row is divided by
  its largest |w| first, so weights of any magnitude fit float16's range; the
  scale is applied to the float32 output.
* ``Int8Linear`` ("int8", a quarter of the bytes): FBGEMM's dynamic int8 GEMM
  (``quantized.linear_dynamic``): int8 weights and 7-bit activations, int32
  accumulation. W ~ diag(row) Q diag(col) with int8 Q: ``col`` is each input
  column's largest |W| (without it the NAP whitening factor, whose columns
  span orders of magnitude, lost 0.09 AUROC), ``row`` maps the row's largest
  normalised value to 127. Each input row is mapped onto [0, 1] before the
  kernel sees it, so a row's result does not depend on the batch it is scored
  in (see the class). About twice as fast per frame as aten's
  ``_weight_int8pack_mm`` (bfloat16 activations) that it replaced, whose
  statistics a model file then recorded with no kernel marker (``KERNELS``).

What each costs in AUROC (the whitening amplifies errors of d(x) in its
low-variance directions): benchmarks/bench_detector.py --auroc / --real.
"""

from __future__ import annotations

import dataclasses
import warnings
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

def _nonzero(scale: torch.Tensor) -> torch.Tensor:
    """Scales of all-zero rows / columns set to 1 (their weights stay 0)."""
    return torch.where(scale > 0, scale, torch.ones_like(scale))


@dataclass(frozen=True)
class Int8Linear:
    """y = (diag(row) Q) (x * col) + bias: int8 Q and int8 activations, int32 accumulation; x and y float32.

    FBGEMM's dynamic int8 GEMM quantises its input with one scale per call, taken
    from the whole batch, which would make a row's output depend on the rows
    scored with it. Each row a = x * col is therefore mapped onto [0, 1] first,
    u = (a - lo) / (hi - lo) with its own lo / hi: every row then holds an exact
    0 and 1, so the kernel picks the same scale for any batch (1/127, zero point
    0; 7-bit activations, ``reduce_range``, so AVX2's 16-bit pair sums cannot
    saturate). The integer product is exact, so a row scores the same alone or
    in any batch. y = (hi - lo) (Q_s u) + lo (Q_s 1) + bias restores the offset.
    """

    packed: Any  # FBGEMM's packed int8 weight, per-row scales (a torch ScriptObject)
    q: torch.Tensor  # (out, in) int8: what was packed (dequantized(), weight_bytes)
    row: torch.Tensor  # (out,) float64 per-row scale of the normalised weights
    col: torch.Tensor  # (in,) float32
    row_sums: torch.Tensor  # (out,) float32: the packed matrix times a row of ones
    bias: torch.Tensor | None  # (out,) float32
    activation: bool = False  # LeakyReLU after it, inside a FoldedAutoencoder

    @staticmethod
    def unsupported() -> str | None:
        """Why this machine cannot run it, or None."""
        if "fbgemm" not in torch.backends.quantized.supported_engines:
            return "int8 needs FBGEMM (an x86 build of torch), which this torch lacks; use float32"
        return None

    @classmethod
    def quantize(cls, weight: "np.ndarray | torch.Tensor", bias: "torch.Tensor | None" = None,
                 activation: bool = False, column_scale: bool = True) -> "Int8Linear":
        """Symmetric int8 of ``weight`` (out, in), computed in float64; zero rows / columns stay zero.

        ``column_scale=False`` keeps col = 1, so an input already on the kernel's grid reaches it unchanged.
        """
        w = torch.as_tensor(weight).double()
        col = _nonzero(w.abs().amax(dim=0)) if column_scale else torch.ones(w.shape[1], dtype=torch.float64)
        q, row, row_sums = _int8_rows(w / col)
        return cls(_prepack(q, row), q, row, col.float(), row_sums.float(),
                   None if bias is None else bias.float().contiguous(), activation)

    @property
    def weight_bytes(self) -> int:
        return self.q.numel()

    def dequantized(self) -> torch.Tensor:
        """The float64 (out, in) matrix this layer multiplies by (for tests and error checks)."""
        return self.q.double() * self.row[:, None] * self.col.double()

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.on_unit_rows(*_unit_rows(x * self.col))

    def on_unit_rows(self, lo: torch.Tensor, u: torch.Tensor, span: torch.Tensor) -> torch.Tensor:
        """The layer's output for the input lo + span u, given as `_unit_rows` maps it (u in [0, 1] per row)."""
        y = torch.ops.quantized.linear_dynamic(u, self.packed, True)
        # + lo (Q_s 1) + bias: what the [0, 1] mapping of the input took out, and the bias
        offset = lo * self.row_sums if self.bias is None else torch.addcmul(self.bias, lo, self.row_sums)
        return torch.addcmul(offset, y, span)


def _unit_rows(a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(lo, (a - lo) / span, span) per row: each row of the middle one spans exactly [0, 1].

    x / x is exactly 1 in IEEE arithmetic, so a row's largest value maps to 1 and
    its smallest to 0. A constant row maps to 0 (span clamped away from 0).
    """
    lo, hi = torch.aminmax(a, dim=1, keepdim=True)
    span = (hi - lo).clamp_min_(torch.finfo(torch.float32).tiny)
    return lo, (a - lo).div_(span), span


@dataclass(frozen=True)
class Int8SuffixBlocks:
    """z = [R_b c[a_b:] for each row block b of R], R_b int8 as in Int8Linear, one input mapping for all.

    The blocks of the NAP factor read suffixes c[a_b:] of one vector, so c is
    mapped onto [0, 1] once for all of them, with two anchor columns (0 and 1,
    zero weights) appended: every suffix then holds an exact 0 and 1 and the
    kernel picks the same scale for every block and any batch. A per-block
    mapping cost ~50 us of small ops per block, as much as its GEMM at batch 1.
    """

    packed: tuple[Any, ...]  # per block: FBGEMM's packed int8 weight, (out_b, in - a_b + 2)
    q: tuple[torch.Tensor, ...]  # per block (out_b, in - a_b) int8, what was packed without the anchors
    row: tuple[torch.Tensor, ...]  # per block (out_b,) float64
    col: torch.Tensor  # (in,) float32, shared: each column's largest |R| over all blocks
    row_sums: torch.Tensor  # (sum out_b,) float32
    starts: tuple[int, ...]

    @classmethod
    def quantize(cls, blocks: "list[np.ndarray]", starts: "list[int]") -> "Int8SuffixBlocks":
        width = blocks[0].shape[1] + starts[0]
        col = torch.zeros(width, dtype=torch.float64)
        for a, block in zip(starts, blocks):
            col[a:] = torch.maximum(col[a:], torch.as_tensor(block).double().abs().amax(dim=0))
        col = _nonzero(col)
        packed, qs, rows, sums = [], [], [], []
        for a, block in zip(starts, blocks):
            q, row, row_sums = _int8_rows(torch.as_tensor(block).double() / col[a:])
            packed.append(_prepack(F.pad(q, (0, 2)), row))  # the anchors' weights: zero
            qs.append(q)
            rows.append(row)
            sums.append(row_sums)
        return cls(tuple(packed), tuple(qs), tuple(rows), col.float(), torch.cat(sums).float(), tuple(starts))

    @property
    def weight_bytes(self) -> int:
        return sum(q.numel() for q in self.q)

    def dequantized(self) -> list[torch.Tensor]:
        """The float64 blocks this multiplies by (for tests and error checks)."""
        return [q.double() * row[:, None] * self.col[a:].double() for q, row, a in zip(self.q, self.row, self.starts)]

    def __call__(self, c: torch.Tensor) -> torch.Tensor:
        lo, u, span = _unit_rows(c * self.col)
        u = torch.cat([u, torch.zeros_like(lo), torch.ones_like(lo)], dim=1)
        z = torch.cat([torch.ops.quantized.linear_dynamic(u[:, a:], p, True) for a, p in zip(self.starts, self.packed)], dim=1)
        return torch.addcmul(lo * self.row_sums, z, span)


@dataclass(frozen=True)
class SuffixBlocks:
    """z = [layer_b(c[a_b:]) for each row block b]: any weight-only layer, one call per block."""

    layers: tuple[Any, ...]
    starts: tuple[int, ...]

    @classmethod
    def quantize(cls, blocks: "list[np.ndarray]", starts: "list[int]", layer_type: type) -> "SuffixBlocks":
        return cls(tuple(layer_type.quantize(block) for block in blocks), tuple(starts))

    @property
    def weight_bytes(self) -> int:
        return sum(layer.weight_bytes for layer in self.layers)

    def dequantized(self) -> list[torch.Tensor]:
        return [layer.dequantized() for layer in self.layers]

    def __call__(self, c: torch.Tensor) -> torch.Tensor:
        return torch.cat([layer(c[:, a:]) for a, layer in zip(self.starts, self.layers)], dim=1)


def _int8_rows(normalised: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Symmetric int8 rows Q of a float64 matrix, their scales (float32 values held in float64, as FBGEMM keeps
    them) and the float64 row sums of diag(scale) Q: the matrix times a row of ones, which the [0, 1] input
    mapping needs to restore its offset."""
    row = _nonzero(normalised.abs().amax(dim=1) / 127.0).float().double()
    q = torch.round(normalised / row[:, None]).clamp_(-127, 127).to(torch.int8).contiguous()
    return q, row, (q.double() * row[:, None]).sum(dim=1)


def _prepack(q: torch.Tensor, row: torch.Tensor) -> Any:
    """FBGEMM's packed form of int8 Q with per-row scales (zero points 0)."""
    with warnings.catch_warnings():  # the quantized-tensor constructors warn of their deprecation
        warnings.simplefilter("ignore")
        return torch.ops.quantized.linear_prepack(
            torch._make_per_channel_quantized_tensor(q, row, torch.zeros(q.shape[0], dtype=torch.long), 0), None)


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


@dataclass(frozen=True)
class DeflatedFactor:
    """z(c) ~ R c for the row blocks of the NAP factor R, weight-only, deflated by V_m.

    With V_m the m strongest directions of the training differences,
    R c = R (c - V_m y) + (R V_m) y holds for any y; y ~ V_m^T c and R V_m is
    kept in float32, so the quantised R only multiplies the residual c - V_m y,
    a few per cent of c. Quantised directly, R's rounding leaked the strong
    directions of c into the weak ones that the whitening magnifies (-0.05
    AUROC on a real table; deflated, within 0.001).

    float16: V_m and its products in float32 (MKL). int8: the two products with
    V_m are int8 GEMMs too (V_m quantised, R V_m computed from the quantised
    values, so the identity still holds), and the y they share is rounded to the
    kernel's 7-bit grid first: every step before a quantisation is then exact per
    row, and a row scores the same alone or in any batch (online == offline).
    """

    blocks: "Int8SuffixBlocks | SuffixBlocks"
    project: Any  # y = V_m^T c: Int8Linear, or the float32 (dim, m) matrix V_m
    expand: Any  # V_m y: Int8Linear without column scale, or the float32 (m, dim) matrix V_m^T
    rv_t: torch.Tensor | None  # (m, sum out_b) float32: (R V_m)^T; None: no deflation

    @classmethod
    def quantize(cls, blocks: "list[np.ndarray]", starts: "list[int]", components: "np.ndarray | None",
                 layer_type: type) -> "DeflatedFactor":
        stored = quantize_suffix_blocks(blocks, starts, layer_type)
        if components is None or components.shape[1] == 0:
            return cls(stored, None, None, None)
        # float32 first: the model file keeps V in float32, and a loaded model must quantise the same values
        v = np.asarray(components[:, :DEFLATION], dtype=np.float32).astype(np.float64)
        if layer_type is Int8Linear:
            project = Int8Linear.quantize(v.T)
            expand = Int8Linear.quantize(v, column_scale=False)
            v = expand.dequantized().numpy()  # the V_m that c - V_m y subtracts
        else:
            project = torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32))
            expand = torch.from_numpy(np.ascontiguousarray(v.T, dtype=np.float32))
        rv = np.concatenate([block @ v[a:] for a, block in zip(starts, blocks)])
        return cls(stored, project, expand, torch.from_numpy(np.ascontiguousarray(rv.T, dtype=np.float32)))

    @property
    def weight_bytes(self) -> int:
        """Bytes one frame reads: the blocks, both products with V_m and R V_m."""
        if self.rv_t is None:
            return self.blocks.weight_bytes
        size = lambda p: p.weight_bytes if isinstance(p, Int8Linear) else p.numel() * p.element_size()  # noqa: E731
        return self.blocks.weight_bytes + size(self.project) + size(self.expand) + self.rv_t.numel() * 4

    def __call__(self, c: torch.Tensor) -> torch.Tensor:
        if self.rv_t is None:
            return self.blocks(c)
        if isinstance(self.expand, Int8Linear):
            lo, u, span = _unit_rows(self.project(c))
            u = torch.round(u.mul_(127.0)).div_(127.0)  # on the kernel's grid: it reads these values exactly
            y = torch.addcmul(lo, u, span)
            residual = c - self.expand.on_unit_rows(lo, u, span)  # c - V_m y
        else:
            y = c @ self.project
            residual = torch.addmm(c, y, self.expand, alpha=-1.0)
        return torch.addmm(self.blocks(residual), y, self.rv_t)  # + (R V_m) y, in float32


#: storage dtype of an inference_dtype -> its weight-only layer
WEIGHT_ONLY: dict[torch.dtype, type] = {torch.int8: Int8Linear, torch.float16: Float16Linear}

#: The forward pass each precision's NAP statistics were fitted with, saved beside them: statistics
#: fitted with another kernel rank its rounding, not the data (an int8 model of slipviz 0.x before
#: this marker used aten's bfloat16-activation kernel and has none).
KERNELS: dict[str, str] = {"int8": "fbgemm-int8-unit-rows"}


def quantize_suffix_blocks(blocks: "list[np.ndarray]", starts: "list[int]", layer_type: type) -> "Int8SuffixBlocks | SuffixBlocks":
    """The row blocks of the NAP factor stored by ``layer_type``: z(c) = [R_b c[a_b:] for each block b]."""
    if layer_type is Int8Linear:
        return Int8SuffixBlocks.quantize(blocks, starts)
    return SuffixBlocks.quantize(blocks, starts, layer_type)


def quantize_autoencoder(folded: FoldedAutoencoder, layer_type: type) -> FoldedAutoencoder:
    """The same folded AE with every layer stored by ``layer_type`` (taps, scales and activations unchanged)."""
    layer = lambda l: layer_type.quantize(l.weight_t.t(), l.bias, activation=l.activation)  # noqa: E731
    return dataclasses.replace(folded, encoder=tuple(map(layer, folded.encoder)), decoder=tuple(map(layer, folded.decoder)))
