"""Symmetric fully connected autoencoder of the paper, and its BatchNorm-folded form.

Widths interpolate linearly from the input width to the bottleneck (truncated
to integers): 1728-1402-1076-751-425-100 and the mirror. A hidden block is
Linear -> LeakyReLU -> BatchNorm1d; the bottleneck and the output layer are
plain Linear.

Width rules (`choose_widths`): an integer bottleneck is taken as it is (the
paper's 100, reachable as before), which builds an *expanding* network when
the input has no more than 100 features (F/T alone: 64, microphone alone:
128 -> barely shrinking). ``bottleneck=None`` ("auto") shrinks relative to
the input instead: ``min(100, max(2, n_features // 8))`` (1728 -> 100, the
paper; 192 -> 24; 128 -> 16; 64 -> 8); a float in (0, 1) is a ratio of the
input width. ``hidden_layer_sizes`` gives the encoder widths explicitly (input
and the mirror are implied; the last one is the bottleneck).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


#: The paper's bottleneck, and the cap of the automatic rule.
PAPER_BOTTLENECK = 100
#: Automatic rule: the bottleneck is this fraction of the input width (1728 // 8 = 216 -> capped at 100).
AUTO_RATIO_DIVISOR = 8


def auto_bottleneck(n_features: int) -> int:
    """Bottleneck that always shrinks from the input: min(100, max(2, n_features // 8)), < n_features."""
    return int(min(PAPER_BOTTLENECK, max(2, n_features // AUTO_RATIO_DIVISOR), max(1, n_features - 1)))


def resolve_bottleneck(n_features: int, bottleneck: int | float | None) -> int:
    """An int as it is; None = `auto_bottleneck`; a float in (0, 1) = that fraction of the input width."""
    if bottleneck is None or bottleneck == "auto":
        return auto_bottleneck(n_features)
    if isinstance(bottleneck, bool):
        raise ValueError(f"bottleneck={bottleneck!r}: give an integer width, a ratio in (0, 1) or None (auto)")
    if isinstance(bottleneck, float) and not float(bottleneck).is_integer():
        if not 0.0 < bottleneck < 1.0:
            raise ValueError(f"bottleneck={bottleneck!r}: a ratio must lie in (0, 1)")
        return max(1, int(round(n_features * bottleneck)))
    if int(bottleneck) < 1:
        raise ValueError(f"bottleneck={bottleneck!r} must be positive")
    return int(bottleneck)


def layer_widths(n_features: int, bottleneck: int | float | None = 100, n_layers: int = 5) -> list[int]:
    """Encoder widths from the input to the bottleneck, inclusive (n_layers + 1 values)."""
    return [int(w) for w in np.linspace(n_features, resolve_bottleneck(n_features, bottleneck), n_layers + 1)]


def choose_widths(
    n_features: int,
    bottleneck: int | float | None = None,
    n_layers: int = 5,
    hidden_layer_sizes: "list[int] | tuple[int, ...] | None" = None,
) -> list[int]:
    """Encoder widths input..bottleneck: explicit ``hidden_layer_sizes``, else linear to the bottleneck rule."""
    if hidden_layer_sizes is not None:
        sizes = [int(w) for w in hidden_layer_sizes]
        if not sizes or min(sizes) < 1:
            raise ValueError(f"hidden_layer_sizes={list(hidden_layer_sizes)!r}: give one or more positive widths")
        return [int(n_features), *sizes]
    return layer_widths(n_features, bottleneck, n_layers)


def _seeded_linear(in_features: int, out_features: int, generator: torch.Generator) -> nn.Linear:
    """nn.Linear with PyTorch's default init drawn from our generator (not the global RNG)."""
    layer = nn.Linear(in_features, out_features)
    with torch.no_grad():
        nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(layer.bias, -bound, bound, generator=generator)
    return layer


class HiddenBlock(nn.Module):
    def __init__(self, linear: nn.Linear, negative_slope: float):
        super().__init__()
        self.linear = linear
        self.negative_slope = negative_slope
        self.norm = nn.BatchNorm1d(linear.out_features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.norm(F.leaky_relu(self.linear(x), self.negative_slope))


class Autoencoder(nn.Module):
    """The paper's AE; ``encode_layers`` gives the encoder layer outputs RaPP needs."""

    def __init__(
        self,
        n_features: int,
        bottleneck: int | float | None = 100,
        n_layers: int = 5,
        negative_slope: float = 0.2,
        seed: int = 0,
        hidden_layer_sizes: "list[int] | tuple[int, ...] | None" = None,
    ):
        super().__init__()
        if n_layers < 1 or n_features < 1:
            raise ValueError("n_features, bottleneck and n_layers must be positive")
        self.widths = choose_widths(n_features, bottleneck, n_layers, hidden_layer_sizes)
        n_layers = len(self.widths) - 1
        self.negative_slope = float(negative_slope)
        generator = torch.Generator().manual_seed(int(seed))
        w = self.widths
        encoder: list[nn.Module] = []
        for i in range(n_layers):
            linear = _seeded_linear(w[i], w[i + 1], generator)
            encoder.append(linear if i == n_layers - 1 else HiddenBlock(linear, negative_slope))
        decoder: list[nn.Module] = []
        for i in range(n_layers, 0, -1):
            linear = _seeded_linear(w[i], w[i - 1], generator)
            decoder.append(linear if i == 1 else HiddenBlock(linear, negative_slope))
        self.encoder = nn.ModuleList(encoder)
        self.decoder = nn.ModuleList(decoder)

    def encode_layers(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Outputs H_1 .. H_L of every encoder layer (the last one is the code)."""
        outputs = []
        for layer in self.encoder:
            x = layer(x)
            outputs.append(x)
        return outputs

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        for layer in self.decoder:
            z = layer(z)
        return z

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode_layers(x)[-1])


@dataclass(frozen=True)
class FoldedLayer:
    """y = x @ weight_t + bias, then LeakyReLU when ``activation``."""

    weight_t: torch.Tensor  # (in, out), contiguous for x @ W
    bias: torch.Tensor
    activation: bool

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addmm(self.bias, x, self.weight_t)


@dataclass(frozen=True)
class FoldedAutoencoder:
    """Eval-mode AE with each BatchNorm folded into the Linear that follows it.

    BatchNorm comes after the activation, so it cannot go into its own Linear;
    in eval mode it is affine, BN(h) = h * scale + shift, which the next Linear
    absorbs exactly. The encoder taps are then the pre-BN activations;
    ``tap_scales[l]`` maps their differences to differences of the true layer
    outputs (the shift cancels in H_l(x) - H_l(x_hat)).
    """

    encoder: tuple[FoldedLayer, ...]  # or weight_only layers: any layer(x) with .activation
    decoder: tuple[FoldedLayer, ...]
    tap_scales: tuple[torch.Tensor, ...]  # one per encoder layer; ones for the code
    tap_shifts: tuple[torch.Tensor, ...]
    negative_slope: float

    def _run(self, layers: tuple[FoldedLayer, ...], x: torch.Tensor, taps: list | None) -> torch.Tensor:
        for layer in layers:
            x = layer(x)
            if layer.activation:
                x = F.leaky_relu(x, self.negative_slope, inplace=True)  # x is the layer's fresh output
            if taps is not None:
                taps.append(x)
        return x

    def encode_taps(self, x: torch.Tensor) -> list[torch.Tensor]:
        taps: list[torch.Tensor] = []
        self._run(self.encoder, x, taps)
        return taps

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self._run(self.decoder, z, None)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decode(self.encode_taps(x)[-1])

    def to(self, dtype: torch.dtype) -> "FoldedAutoencoder":
        """Copy with weights and biases cast to ``dtype`` (bfloat16 is an approximation)."""
        cast = lambda layers: tuple(FoldedLayer(l.weight_t.to(dtype), l.bias.to(dtype), l.activation) for l in layers)
        return FoldedAutoencoder(cast(self.encoder), cast(self.decoder), self.tap_scales, self.tap_shifts, self.negative_slope)

    def encode_layers(self, x: torch.Tensor) -> list[torch.Tensor]:
        """True layer outputs (BN applied), for checks against the module."""
        taps = self.encode_taps(x)
        return [t * s + b for t, s, b in zip(taps, self.tap_scales, self.tap_shifts)]


def _bn_affine(norm: nn.BatchNorm1d) -> tuple[torch.Tensor, torch.Tensor]:
    scale = norm.weight / torch.sqrt(norm.running_var + norm.eps)
    return scale, norm.bias - norm.running_mean * scale


def fold_batchnorm(model: Autoencoder) -> FoldedAutoencoder:
    """Exact eval-mode equivalent of ``model`` with BatchNorm folded away (float32)."""
    with torch.no_grad():
        layers = list(model.encoder) + list(model.decoder)
        folded: list[FoldedLayer] = []
        tap_scales: list[torch.Tensor] = []
        tap_shifts: list[torch.Tensor] = []
        pending: tuple[torch.Tensor, torch.Tensor] | None = None  # BN of the previous block
        for layer in layers:
            linear = layer.linear if isinstance(layer, HiddenBlock) else layer
            weight = linear.weight.detach().clone()
            bias = linear.bias.detach().clone()
            if pending is not None:
                scale, shift = pending
                bias = bias + weight @ shift
                weight = weight * scale[None, :]
            if isinstance(layer, HiddenBlock):
                pending = _bn_affine(layer.norm)
            else:
                pending = None
            folded.append(FoldedLayer(weight.t().contiguous(), bias.contiguous(), isinstance(layer, HiddenBlock)))
            if len(folded) <= len(model.encoder):
                if pending is not None:
                    tap_scales.append(pending[0].clone())
                    tap_shifts.append(pending[1].clone())
                else:
                    tap_scales.append(torch.ones(linear.out_features))
                    tap_shifts.append(torch.zeros(linear.out_features))
        n_enc = len(model.encoder)
        result = FoldedAutoencoder(
            encoder=tuple(folded[:n_enc]),
            decoder=tuple(folded[n_enc:]),
            tap_scales=tuple(tap_scales),
            tap_shifts=tuple(tap_shifts),
            negative_slope=model.negative_slope,
        )
        return result


def recalibrate_batchnorm(model: Autoencoder, X: "np.ndarray | torch.Tensor", batch_size: int = 4096) -> Autoencoder:
    """Replace every BatchNorm's running statistics by their exact values over ``X`` (in place).

    Why: BatchNorm's running mean / variance are an exponential average
    (momentum 0.1) over *training steps*, starting from mean 0, variance 1.
    With batch 7000 a small data set gets one step per epoch, so after e
    epochs the statistics still weigh the initial (0, 1) by 0.9^e and lag the
    weights by several steps: the eval-mode network (the one that is
    validated, saved and scored) is not the trained one. Measured on MNIST
    (2,700 rows, 784-...-100): the eval-mode validation loss went 88 -> 91 ->
    87 over 8 epochs while the same weights with exact statistics went 250 ->
    81, so early stopping kept epoch 0 (an untrained network) on several
    digits. Setting each BatchNorm's mean / unbiased variance to those of its
    input over all of ``X`` (layer by layer, no gradient) makes eval mode the
    full-data version of the trained network; training itself is unaffected
    (train mode uses batch statistics).
    """
    data = torch.as_tensor(X, dtype=torch.float32)
    was_training = model.training
    model.eval()
    with torch.no_grad():
        h = data
        for layer in list(model.encoder) + list(model.decoder):
            if isinstance(layer, HiddenBlock):
                # layer by layer over all rows: the next layer sees this layer's new statistics
                a = torch.cat([F.leaky_relu(layer.linear(h[i : i + batch_size]), layer.negative_slope)
                               for i in range(0, len(h), batch_size)])
                norm = layer.norm
                norm.running_mean.copy_(a.mean(dim=0))
                norm.running_var.copy_(a.var(dim=0, unbiased=True) if len(a) > 1 else torch.ones_like(norm.running_var))
                norm.num_batches_tracked.add_(1)
                h = norm(a)
            else:
                h = torch.cat([layer(h[i : i + batch_size]) for i in range(0, len(h), batch_size)])
    model.train(was_training)
    return model
