"""The paper's integration network: a fixed, seeded, never-trained random CNN.

Each modality is compressed to channels of an 8x8 grid (its branch, described
by the modality table); the grids are concatenated on channels in the table's
order and flattened. The weights belong to
the saved model, so inference runs exactly the network seen in training (the
authors re-created it on every call, with other random weights).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from slipviz.features.modalities.spec import BRANCH_KINDS, Branch

GRID = 8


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

    ``branches`` say per modality how it is compressed (kind, input channels or
    width, grid channels: the modality table's `Branch`), in concatenation
    order. Inputs are float32 arrays scaled to [0, 1]; "conv2d" takes
    (n, c, 32, 32) images, "tile" (n, w) values repeated over the 8x8 grid,
    "conv1d" (n, w) MFCCs. The paper's four give 1024 + 512 + 64 + 128 = 1728.
    Weights are drawn from one generator seeded with ``seed``, branch by branch
    in this order, so a modality's weights depend only on the seed and the subset.
    """

    def __init__(self, branches: Sequence[Branch], seed: int = 0):
        super().__init__()
        names = [b.name for b in branches]
        if not branches or len(set(names)) != len(names):
            raise ValueError(f"branches must name distinct modalities, got {tuple(names)}")
        bad = [b.name for b in branches if b.kind not in BRANCH_KINDS]
        if bad:
            raise ValueError(f"unknown branch kind for {bad}; kinds are {BRANCH_KINDS}")
        self.branch_specs = tuple(branches)
        self.modalities = tuple(names)
        self.seed = int(seed)
        self.branches = nn.ModuleDict()
        for branch in self.branch_specs:
            if branch.kind == "conv2d":
                self.branches[branch.name] = _image_branch(branch.in_channels, branch.channels)
            elif branch.kind == "conv1d":
                self.branches[branch.name] = _mfcc_branch()
        generator = torch.Generator().manual_seed(self.seed)
        for name in self.modalities:
            if name in self.branches:
                _seeded_init(self.branches[name], generator)
        self.requires_grad_(False)
        self.eval()

    @property
    def output_dim(self) -> int:
        return sum(self.block_width(name) for name in self.modalities)

    def block_width(self, name: str) -> int:
        """Width of one modality's block of the integrated row (its branch's channels x the 8x8 grid)."""
        return self.branch_specs[self.modalities.index(name)].channels * GRID * GRID

    def branch_output(self, name: str, x: torch.Tensor) -> torch.Tensor:
        """One modality's block of the integrated row: its branch's 8x8 grid, flattened, (n, block_width)."""
        branch = self.branch_specs[self.modalities.index(name)]
        n = x.shape[0]
        if branch.kind == "tile":
            grid = x.reshape(n, -1, 1, 1).expand(n, x.shape[1], GRID, GRID)
        elif branch.kind == "conv1d":
            code = self.branches[branch.name](x.reshape(n, 1, -1))  # (n, 16, 1)
            grid = code.reshape(n, branch.channels, GRID, -1).expand(n, branch.channels, GRID, GRID)
        else:
            grid = self.branches[branch.name](x)
        return grid.reshape(n, -1)

    def forward(self, inputs: Mapping[str, torch.Tensor], given: Mapping[str, torch.Tensor] | None = None) -> torch.Tensor:
        """The integrated rows (n, output_dim); `given`: blocks already computed (branch_output), used as they are."""
        given = given or {}
        # the grids concatenated on channels and flattened = the flattened grids concatenated (channel-major)
        return torch.cat([given[b.name] if b.name in given else self.branch_output(b.name, inputs[b.name])
                          for b in self.branch_specs], dim=1)

    @property
    def image_modalities(self) -> tuple[str, ...]:
        """The modalities whose branch is a 2-D conv network (the costly ones: camera frames)."""
        return tuple(b.name for b in self.branch_specs if b.kind == "conv2d")

    def transform(self, inputs: Mapping[str, np.ndarray], batch_size: int = 1024,
                  given: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Integrate numpy feature arrays in batches; returns float32 (n, output_dim).

        1024 rows per batch: the fastest size measured on 2 cores (benchmarks/bench_detector.py).
        `given`: float32 (n, width) blocks of some modalities already integrated (`branch_output`).
        """
        given = dict(given or {})
        n = len(given[next(iter(given))]) if given else len(inputs[self.modalities[0]])
        if n <= batch_size:  # one batch (every online tick): no output buffer and copy
            with torch.inference_mode():
                batch = {m: torch.from_numpy(np.ascontiguousarray(inputs[m], dtype=np.float32))
                         for m in self.modalities if m not in given}
                blocks = {m: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for m, v in given.items()}
                return self.forward(batch, blocks).numpy()
        if given:
            raise ValueError("integrated blocks are taken for one batch (<= batch_size rows) only")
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
