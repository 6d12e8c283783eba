"""The paper's integration network: a fixed, seeded, never-trained random CNN.

Each modality is compressed to channels of an 8x8 grid; the grids are
concatenated on channels in a fixed order and flattened. The weights belong to
the saved model, so inference runs exactly the network seen in training (the
authors re-created it on every call, with other random weights).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

#: Concatenation order of the modalities (only the chosen subset is used).
MODALITY_ORDER: tuple[str, ...] = ("hand_rgb", "head_depth", "ft", "mic", "head_rgb")
#: The four modalities of the paper.
PAPER_MODALITIES: tuple[str, ...] = ("hand_rgb", "head_depth", "ft", "mic")
FT_MODES: tuple[str, ...] = ("weight", "wrench")
IMAGE_SIZE = 32
GRID = 8
#: MFCC widths whose 1-D branch ends in exactly one step (16 values).
MFCC_WIDTHS = range(9, 27)


def input_shape(modality: str, ft_mode: str = "weight") -> tuple[int, ...]:
    """Per-sample shape expected for a modality (without the batch axis)."""
    if modality == "hand_rgb" or modality == "head_rgb":
        return (3, IMAGE_SIZE, IMAGE_SIZE)
    if modality == "head_depth":
        return (1, IMAGE_SIZE, IMAGE_SIZE)
    if modality == "ft":
        return (1,) if ft_mode == "weight" else (6,)
    if modality == "mic":
        return (13,)
    raise ValueError(f"unknown modality {modality!r}")


def output_channels(modality: str, ft_mode: str = "weight") -> int:
    """Channels of the 8x8 grid a modality contributes."""
    return {"hand_rgb": 16, "head_rgb": 16, "head_depth": 8, "mic": 2}.get(
        modality, 1 if ft_mode == "weight" else 6
    )


def _image_branch(in_channels: int, channels: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, channels, kernel_size=2, stride=2),
        nn.ReLU(),
        nn.Conv2d(channels, channels, kernel_size=3, stride=1, padding=1),
        nn.ReLU(),
        nn.Conv2d(channels, channels, kernel_size=2, stride=2),
        nn.ReLU(),
    )


def _mfcc_branch() -> nn.Sequential:
    return nn.Sequential(
        nn.Conv1d(1, 8, kernel_size=18, stride=9, padding=9),
        nn.ReLU(),
        nn.Conv1d(8, 16, kernel_size=2, stride=2),
        nn.ReLU(),
    )


def _seeded_init(module: nn.Module, generator: torch.Generator) -> None:
    """PyTorch's default conv init, drawn from our generator instead of the global RNG."""
    for layer in module.modules():
        if isinstance(layer, (nn.Conv1d, nn.Conv2d)):
            nn.init.kaiming_uniform_(layer.weight, a=math.sqrt(5), generator=generator)
            fan_in = layer.weight[0].numel()
            bound = 1.0 / math.sqrt(fan_in)
            nn.init.uniform_(layer.bias, -bound, bound, generator=generator)


class IntegrationNetwork(nn.Module):
    """Random conv encoder of the chosen modalities into one flat vector.

    Inputs are float32 arrays scaled to [0, 1]: "hand_rgb"/"head_rgb" (n,3,32,32),
    "head_depth" (n,1,32,32), "ft" (n,1) weight or (n,6) wrench, "mic" (n,13) MFCC.
    Output width: 1024 per RGB, 512 depth, 64 weight (384 wrench), 128 MFCC;
    1728 for the paper's four.
    """

    def __init__(self, modalities: Sequence[str] = PAPER_MODALITIES, ft_mode: str = "weight", seed: int = 0):
        super().__init__()
        unknown = [m for m in modalities if m not in MODALITY_ORDER]
        if unknown or not modalities or len(set(modalities)) != len(modalities):
            raise ValueError(f"modalities must be a non-empty subset of {MODALITY_ORDER}, got {tuple(modalities)}")
        if ft_mode not in FT_MODES:
            raise ValueError(f"ft_mode must be one of {FT_MODES}, got {ft_mode!r}")
        self.modalities = tuple(m for m in MODALITY_ORDER if m in modalities)
        self.ft_mode = ft_mode
        self.seed = int(seed)
        self.branches = nn.ModuleDict()
        for name in self.modalities:
            if name in ("hand_rgb", "head_rgb"):
                self.branches[name] = _image_branch(3, 16)
            elif name == "head_depth":
                self.branches[name] = _image_branch(1, 8)
            elif name == "mic":
                self.branches[name] = _mfcc_branch()
        generator = torch.Generator().manual_seed(self.seed)
        # Fixed order so a modality's weights depend only on the seed and the subset.
        for name in self.modalities:
            if name in self.branches:
                _seeded_init(self.branches[name], generator)
        self.requires_grad_(False)
        self.eval()

    @property
    def output_dim(self) -> int:
        return sum(output_channels(m, self.ft_mode) for m in self.modalities) * GRID * GRID

    def forward(self, inputs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        grids = []
        for name in self.modalities:
            x = inputs[name]
            n = x.shape[0]
            if name == "ft":
                grid = x.reshape(n, -1, 1, 1).expand(n, x.shape[1], GRID, GRID)
            elif name == "mic":
                code = self.branches[name](x.reshape(n, 1, -1))  # (n, 16, 1)
                grid = code.reshape(n, 2, GRID, 1).expand(n, 2, GRID, GRID)
            else:
                grid = self.branches[name](x)
            grids.append(grid)
        return torch.cat(grids, dim=1).reshape(grids[0].shape[0], -1)

    def transform(self, inputs: Mapping[str, np.ndarray], batch_size: int = 1024) -> np.ndarray:
        """Integrate numpy feature arrays in batches; returns float32 (n, output_dim).

        1024 rows per batch: the fastest size measured on 2 cores (benchmarks/bench_detector.py).
        """
        n = len(inputs[self.modalities[0]])
        if n <= batch_size:  # one batch (every online tick): no output buffer and copy
            with torch.inference_mode():
                batch = {m: torch.from_numpy(np.ascontiguousarray(inputs[m], dtype=np.float32)) for m in self.modalities}
                return self.forward(batch).numpy()
        out = np.empty((n, self.output_dim), dtype=np.float32)
        with torch.inference_mode():
            for start in range(0, n, batch_size):
                stop = min(start + batch_size, n)
                batch = {
                    m: torch.from_numpy(np.ascontiguousarray(inputs[m][start:stop], dtype=np.float32))
                    for m in self.modalities
                }
                out[start:stop] = self.forward(batch).numpy()
        return out
