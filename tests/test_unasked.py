"""Issue 26, "nothing changed unasked": each command that would merge, overwrite or apply something the user did
not ask for refuses with one line (or keeps what it replaces), on small generated data."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from slipviz.cli import run

from conftest import write_bags


def _one_line(err: str) -> str:
    """The one error line of stderr (a progress bar of work done before the problem could be seen aside)."""
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("Features ")]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def two_bags(tmp_path_factory) -> Path:
    """A folder of 2 short real trials."""
    folder = tmp_path_factory.mktemp("unasked") / "A"
    folder.mkdir()
    write_bags(folder, 2, ["book", "eraser"], seed=11)
    return folder


def test_dataset_build_refuses_the_same_recordings_twice(two_bags, tmp_path, capsys):
    copy = tmp_path / "A_copy"
    shutil.copytree(two_bags, copy)
    out = tmp_path / "ds.npz"
    code = run(["dataset", "build", str(two_bags), str(copy), "-o", str(out), "--cache", str(tmp_path / "cache"),
                "-j", "1"])
    line = _one_line(capsys.readouterr().err)
    assert code == 2 and not out.exists()
    trial = sorted(d.name for d in two_bags.iterdir())[0]
    assert trial in line and "A_copy" in line and str(two_bags / trial) in line and "once" in line
    assert "2 trials" in line  # both duplicated ids are counted
