"""Shared fixtures: a small set of real generated bags, its features and a quickly trained model."""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from slipviz.recordings.synth.generate import plan_trials, write_trial
from slipviz.recordings.synth.params import SynthParams

# A suite started as a background job or under nohup inherits SIGINT ignored, and an ignored signal stays
# ignored across exec: every slipviz process the Ctrl-C tests start would then ignore their SIGINT (exit 0
# instead of 130). A handler (not SIG_IGN) here gives those children a terminal's default SIGINT.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

#: small and short: 64x48 cameras, 2.5 s trials (the gripper opens at about 2 s)
TINY_PARAMS = SynthParams(width=64, height=48, duration_s=2.5, hand_rate_hz=15.0, head_rate_hz=10.0)


@pytest.fixture(scope="session")
def tiny_bags(tmp_path_factory) -> list[Path]:
    """12 real ROS 2 MCAP trials over 4 objects x 3 conditions, one failed."""
    out = tmp_path_factory.mktemp("tiny_bags")
    specs = plan_trials(
        12, objects=["book", "eraser", "metal_cup", "plastic_bottle"], seed=5, failed_fraction=1 / 12, params=TINY_PARAMS
    )
    return [out / write_trial(spec, out, "ros2-mcap").path for spec in specs]


@pytest.fixture(scope="session")
def tiny_trials(tiny_bags):
    from slipviz.features.dataset import load_trials

    return load_trials(tiny_bags)


@pytest.fixture(scope="session")
def tiny_table(tiny_trials):
    from slipviz.features.dataset import assemble

    return assemble(tiny_trials)


def write_bags(out: Path, n: int, objects: list[str], seed: int, extra: tuple[str, ...] = ()) -> list[Path]:
    """n short real ROS 2 MCAP trials of the given objects (TINY_PARAMS), with the opt-in sensors `extra`."""
    specs = plan_trials(n, objects=objects, seed=seed, params=TINY_PARAMS)
    return [out / write_trial(spec, out, "ros2-mcap", extra).path for spec in specs]


def build_dataset(bags: list[Path], work: Path, *options: str) -> Path:
    """Copies of the bags under work/bags, built by `slipviz dataset build` into work/ds.npz (cache in work/cache)."""
    import shutil

    from slipviz.cli import run

    folder = work / "bags"
    folder.mkdir()
    for bag in bags:
        shutil.copytree(bag, folder / bag.name)
    assert run(["dataset", "build", str(folder), "-o", str(work / "ds.npz"), "--cache", str(work / "cache"), *options]) == 0
    return work


@pytest.fixture(scope="module")
def one_torch_thread():
    """Batch-of-1 scoring on a shared 2-core machine: extra torch threads only spin (30x slower under load)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
