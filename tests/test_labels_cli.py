"""`slipviz label ...` through slipviz.cli.run: exit codes 0/2 and one-line errors."""

from __future__ import annotations

import json
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import pytest

from slipviz.cli import run
from slipviz.labels import LabelStore
from slipviz.errors import RecordingWarning


@pytest.fixture
def store(tmp_path: Path, monkeypatch) -> Path:
    monkeypatch.setenv("SLIPVIZ_USER", "cli-tester")
    return tmp_path / "labels.toml"


def _run(capsys, *args: str) -> tuple[int, str, str]:
    code = run(list(args))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("error:")]


def test_set_exclude_list_undo_history(store: Path, capsys):
    s = str(store)
    code, _, err = _run(capsys, "label", "set", "t1", "--drop-at", "5.12", "--note", "late", "--store", s)
    assert code == 0 and "no start stamp" in err  # seconds alone: datasets need the stamp
    # a trial this store has not seen, without its recording: refused (a typo?) unless --force
    code, _, err = _run(capsys, "label", "set", "t2", "--stamp", "1700000000500000000", "--store", s)
    assert code == 2 and "not one of the 1 trials" in err and "--force" in err and len(err.strip().splitlines()) == 1
    code, _, err = _run(capsys, "label", "set", "t11", "--drop-at", "5.0", "--store", s)
    assert code == 2 and "did you mean 't1'" in err
    assert _run(capsys, "label", "set", "t2", "--stamp", "1700000000500000000", "--store", s, "--force")[0] == 0
    assert _run(capsys, "label", "exclude", "t2", "--reason", "toy caught", "--store", s)[0] == 0
    # so is excluding a trial this store has never seen: the one meant would stay in the dataset
    code, _, err = _run(capsys, "label", "exclude", "t22", "--reason", "toy caught", "--store", s)
    assert code == 2 and "did you mean 't2'" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert "t22" not in LabelStore(store).all()

    code, out, _ = _run(capsys, "label", "list", "--json", "--store", s)
    listed = json.loads(out)
    assert code == 0 and list(listed) == ["t1", "t2"]
    assert listed["t1"]["drop_s"] == 5.12 and listed["t1"]["note"] == "late" and listed["t1"]["who"] == "cli-tester"
    assert listed["t2"]["drop_ns"] == 1700000000500000000 and listed["t2"]["excluded"] is True

    code, out, _ = _run(capsys, "label", "list", "--excluded", "--json", "--store", s)
    assert list(json.loads(out)) == ["t2"]
    code, out, _ = _run(capsys, "label", "list", "--store", s)
    assert code == 0 and "t1" in out and "caught" in out and "5.120" in out

    code, out, _ = _run(capsys, "label", "history", "t2", "--json", "--store", s)
    assert [json.loads(line)["op"] for line in out.splitlines()] == ["set_drop", "exclude"]
    assert _run(capsys, "label", "history", "--store", s)[0] == 0

    code, out, _ = _run(capsys, "label", "undo", "--store", s)
    assert code == 0 and "undid change 3" in out
    assert _run(capsys, "label", "include", "t2", "--store", s)[1].endswith("unchanged\n")
    assert not LabelStore(store).get("t2").excluded


def test_store_from_environment(store: Path, capsys, monkeypatch):
    monkeypatch.setenv("SLIPVIZ_LABELS", str(store))
    assert _run(capsys, "label", "set", "t1", "--drop-at", "1.5")[0] == 0
    assert LabelStore(store).get("t1").drop_s == 1.5


@pytest.mark.parametrize(
    "args, expected",
    [
        (["label", "undo"], "nothing to undo"),
        (["label", "include", "ghost"], "has no label"),
        (["label", "set", "t1"], "no drop time given"),
        (["label", "set", "t1", "--drop-at", "-3"], "not a time after the start"),
        (["label", "set", "t1", "--drop-at", "nan"], "not a time after the start"),
        (["label", "exclude", "t1", "--reason", " "], "no reason"),
        (["label", "auto", "no/such/bag.bag"], "does not exist"),
    ],
)
def test_errors_are_one_line_exit_2(store: Path, capsys, args: list[str], expected: str):
    code, _, err = _run(capsys, *args, "--store", str(store))
    assert code == 2
    lines = _error_lines(err)
    assert len(lines) == 1 and expected in lines[0] and "Traceback" not in err


def test_bad_number_is_a_usage_error(store: Path, capsys):
    code, _, err = _run(capsys, "label", "set", "t1", "--drop-at", "soon", "--store", str(store))
    assert code == 2 and "--drop-at" in err and "Traceback" not in err


def test_corrupt_store_then_recover(store: Path, capsys):
    s = str(store)
    for i in range(3):
        _run(capsys, "label", "set", f"t{i}", "--drop-at", str(1 + i), "--store", s, "--force")
    store.write_bytes(store.read_bytes()[:40])
    code, _, err = _run(capsys, "label", "list", "--store", s)
    lines = _error_lines(err)
    assert code == 2 and len(lines) == 1 and "slipviz label recover" in lines[0] and s in lines[0]
    code, out, _ = _run(capsys, "label", "recover", "--store", s)
    assert code == 0 and "rebuilt 3 trial(s)" in out and ".corrupt-" in out
    code, out, _ = _run(capsys, "label", "list", "--json", "--store", s)
    assert code == 0 and list(json.loads(out)) == ["t0", "t1", "t2"]
    assert "nothing to do" in _run(capsys, "label", "recover", "--store", s)[1]


def _authors_trial(folder: Path, drop_start_s: float) -> Path:
    from slipviz.recordings.authors_export import write_trial_folder

    frame = np.zeros((8, 8, 3), np.uint8)
    depth = np.ones((8, 8), np.float32)
    return write_trial_folder(
        folder,
        hand_frames=[(0.1 * i, frame) for i in range(10)],
        depth_frames=[(0.1 * i, depth) for i in range(10)],
        weight=(np.arange(10) * 0.1, np.full(10, 100.0)),
        audio=None,
        drop_start_s=drop_start_s,
        drop_end_s=drop_start_s + 0.5,
        start_datetime=datetime(2020, 9, 15, 14, 0, 0, tzinfo=timezone.utc),
    )


def test_auto_proposes_and_applies(store: Path, tmp_path: Path, capsys):
    pytest.importorskip("slipviz.recordings.authors")
    trial = _authors_trial(tmp_path / "book_forward_1", 0.4)
    code, out, err = _run(capsys, "label", "auto", str(trial), "--json", "--store", str(store))
    assert code == 0, err
    (proposal,) = json.loads(out)
    assert proposal["action"] == "new" and proposal["proposed_s"] == pytest.approx(0.4, abs=1e-6)
    assert not store.exists()  # nothing written without --apply

    tid = proposal["trial"]
    _run(capsys, "label", "set", tid, "--drop-at", "0.55", "--store", str(store))
    code, out, _ = _run(capsys, "label", "auto", str(trial), "--apply", "--store", str(store))
    assert code == 0 and "keep" in out
    record = LabelStore(store).get(tid)
    assert record.drop_s == 0.55 and record.source == "manual" and record.start_ns is not None  # start filled in

    code, out, _ = _run(capsys, "label", "auto", str(trial), "--apply", "--force", "--json", "--store", str(store))
    assert json.loads(out)[0]["difference_s"] == pytest.approx(-0.15, abs=1e-6)
    assert LabelStore(store).get(tid).drop_s == pytest.approx(0.4, abs=1e-6)

    # nothing left to write: no undo hint, since `undo` would revert the change of the command before
    code, out, _ = _run(capsys, "label", "auto", str(trial), "--apply", "--store", str(store))
    assert code == 0 and "nothing written" in out and "undo" not in out

    # a trial whose start and end the store knows: a time that is no time is still one line (it was a traceback)
    code, _, err = _run(capsys, "label", "set", tid, "--drop-at", "nan", "--store", str(store))
    assert code == 2 and len(_error_lines(err)) == 1 and "not a time after the start" in err and "Traceback" not in err


def test_auto_on_a_folder_without_recordings_is_an_error_and_writes_nothing(store: Path, tmp_path: Path, capsys):
    (tmp_path / "empty").mkdir()
    code, out, err = _run(capsys, "label", "auto", str(tmp_path / "empty"), "--apply", "--store", str(store))
    assert code == 2 and "no recordings found under" in err and not store.exists()


def test_set_with_recording_takes_its_start(store: Path, tmp_path: Path, capsys):
    pytest.importorskip("slipviz.recordings.authors")
    from slipviz.recordings.source import open_recording

    trial = _authors_trial(tmp_path / "book_forward_2", 0.4)
    with pytest.warns(RecordingWarning):  # the test trial has no audio
        meta = open_recording(trial).meta
    code, _, err = _run(capsys, "label", "set", meta.trial_id, "--drop-at", "0.5", "--recording", str(trial),
                        "--store", str(store))
    assert code == 0 and "no start stamp" not in err
    record = LabelStore(store).get(meta.trial_id)
    assert record.drop_ns == meta.start_ns + 500_000_000 and record.object == meta.object == "book"

    code, _, err = _run(capsys, "label", "set", meta.trial_id, "--drop-at", "100", "--recording", str(trial),
                        "--store", str(store))
    assert code == 2 and "outside trial" in err and len(err.strip().splitlines()) == 1  # a drop past the end: refused
    code, _, err = _run(capsys, "label", "set", "other", "--drop-at", "0.5", "--recording", str(trial),
                        "--store", str(store))
    assert code == 2 and "not 'other'" in _error_lines(err)[0]


def test_a_binary_file_given_as_the_store_is_not_a_store_to_recover(tmp_path: Path, capsys):
    """`--labels ds.npz` said "not UTF-8 text; run `slipviz label recover`" and left ds.npz.lock beside it."""
    dataset = tmp_path / "ds.npz"
    np.savez(dataset, x=np.arange(100))
    before = dataset.read_bytes()
    code, _, err = _run(capsys, "label", "list", "--store", str(dataset))
    assert code == 2 and len(_error_lines(err)) == 1 and "is not a label store (binary data" in err
    assert "recover" not in err and dataset.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds.npz"]  # no lock, no journal
