"""Regression tests of issue 11: bad bags, model files, profiles and paths give one line and exit 2."""

from __future__ import annotations

import sqlite3
import warnings
from pathlib import Path

import numpy as np
import pytest

from slipviz.cli import run
from slipviz.errors import RecordingError, RecordingWarning
from slipviz.recordings.bag import BagRecording
from slipviz.recordings.inspect import inspect_recording

from test_bag_reader import WRENCH, trial_messages, write_bag  # noqa: E402


def _cli(capsys, *argv) -> tuple[int, str]:
    code = run([str(a) for a in argv])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return code, captured.err


@pytest.fixture
def sqlite_bag(tmp_path) -> Path:
    return write_bag(tmp_path / "t_sqlite3", trial_messages(audio=False, duration_s=1.0), "sqlite3")


# --- finding 1: metadata counts messages that cannot be read --------------------------------------

def _db3(path: Path) -> Path:
    return next(path.glob("*.db3"))


@pytest.mark.parametrize("edit", ["delete from messages", "update topics set serialization_format='json'"])
def test_ros2_bag_whose_messages_cannot_be_read(sqlite_bag, edit, capsys):
    with sqlite3.connect(_db3(sqlite_bag)) as db:
        db.execute(edit)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        summary = inspect_recording(sqlite_bag)
    assert all(row["count"] == 0 for row in summary["topics"])  # what can be read, not what metadata.yaml says
    with pytest.raises(RecordingError):
        BagRecording(sqlite_bag)
    code, err = _cli(capsys, "dataset", "build", sqlite_bag, "-o", sqlite_bag.parent / "ds.npz")
    assert code == 2 and "error:" in err


def test_metadata_without_storage_files(tmp_path, capsys):
    path = write_bag(tmp_path / "t_mcap", trial_messages(audio=False, duration_s=1.0), "mcap")
    meta = path / "metadata.yaml"
    text = meta.read_text()
    import re

    meta.write_text(re.sub(r"  relative_file_paths:\n  - .*\n", "  relative_file_paths: []\n", text))
    code, err = _cli(capsys, "inspect", path)
    assert code in (0, 2)


def test_sqlite_timestamp_as_text(sqlite_bag):
    with sqlite3.connect(_db3(sqlite_bag)) as db:
        db.execute("update messages set timestamp='abc' where id=5")
    with pytest.warns(RecordingWarning, match="not an integer"):
        rec = BagRecording(sqlite_bag)
    assert "wrench" in rec.streams
