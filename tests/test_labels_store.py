"""Label store: round trips, undo/history, corruption and recovery, journal replay."""

from __future__ import annotations

import json
import tomllib
import warnings
from pathlib import Path

import pytest

from slipviz.labels import LabelError, LabelStore
from slipviz.labels.auto import apply, propose
from slipviz.labels.journal import replay
from slipviz.errors import RecordingWarning
from slipviz.recordings.types import TrialLabel, TrialMeta

START = 1_700_000_000_000_000_000


@pytest.fixture
def store(tmp_path: Path) -> LabelStore:
    return LabelStore(tmp_path / "labels.toml", user="tester")


def _journal_lines(store: LabelStore) -> list[dict]:
    return [json.loads(line) for line in store.journal.path.read_text().splitlines()]


def test_set_drop_converts_seconds_and_stamps(store: LabelStore):
    store.set_drop("b", drop_s=5.12, start_ns=START)
    rec = store.get("b")
    assert rec.drop_ns == START + 5_120_000_000 and rec.drop_s == 5.12 and rec.source == "manual"
    assert rec.who == "tester" and rec.when.endswith("Z")

    store.set_drop("a", stamp_ns=START + 2_500_000_000, start_ns=START, source="gripper_command")
    assert store.get("a").drop_s == 2.5

    store.set_drop("c", drop_s=1.0)  # no start known: seconds only
    assert store.get("c").drop_ns is None
    store.set_meta("c", start_ns=START, object="book")  # a later start completes it
    assert store.get("c").drop_ns == START + 1_000_000_000

    # Reopening from disk gives the same records; the file is sorted and plain TOML.
    again = LabelStore(store.path)
    assert again.all() == store.all()
    data = tomllib.loads(store.path.read_text())
    assert list(data["trials"]) == ["a", "b", "c"]
    assert data["journal_seq"] == 4 and data["summary"]["complete"] is True


def test_set_drop_rejects_bad_input(store: LabelStore):
    with pytest.raises(LabelError, match="no drop time"):
        store.set_drop("t")
    with pytest.raises(LabelError, match="not a time after the start"):
        store.set_drop("t", drop_s=-1.0)
    with pytest.raises(LabelError, match="disagree"):
        store.set_drop("t", drop_s=1.0, stamp_ns=START + 2_000_000_000, start_ns=START)
    with pytest.raises(LabelError, match="unknown drop source"):
        store.set_drop("t", drop_s=1.0, source="guess")
    with pytest.raises(LabelError, match="bad trial id"):
        store.set_drop("", drop_s=1.0)
    assert not store.path.exists() and not store.journal.path.exists()  # failed changes write nothing


def test_exclude_include_undo_history(store: LabelStore):
    store.set_drop("t1", drop_s=5.0, start_ns=START)
    store.exclude("t1", "toy caught in the gripper")
    assert store.get("t1").excluded and store.get("t1").drop_s == 5.0  # the drop survives exclusion
    assert store.overrides()["t1"] == TrialLabel(
        "t1", START + 5_000_000_000, True, "toy caught in the gripper", "manual", drop_s=5.0
    )
    store.include("t1")
    assert not store.get("t1").excluded and store.get("t1").reason == ""
    assert store.include("t1") is None  # nothing to change: not journaled
    assert store.set_drop("t1", drop_s=5.0) is None
    with pytest.raises(LabelError, match="no label"):
        store.include("nobody")
    with pytest.raises(LabelError, match="give|reason"):
        store.exclude("t1", "  ")

    assert [c.op for c in store.history()] == ["set_drop", "exclude", "include"]
    undone = store.undo()
    assert undone[0].undoes == 3 and store.get("t1").excluded
    store.undo()
    assert not store.get("t1").excluded
    store.undo()
    assert store.get("t1") is None
    with pytest.raises(LabelError, match="nothing to undo"):
        store.undo()
    ops = [(c.seq, c.op, c.undoes) for c in store.history("t1")]
    assert ops == [(1, "set_drop", None), (2, "exclude", None), (3, "include", None),
                   (4, "undo", 3), (5, "undo", 2), (6, "undo", 1)]
    assert store.history("other") == []


def test_batch_is_one_undo(store: LabelStore):
    store.set_drop("keep", drop_s=1.0)
    with store.batch():
        for i in range(5):
            store.set_drop(f"t{i}", drop_s=float(i))
    assert len(store.all()) == 6
    assert len(store.undo()) == 5
    assert list(store.all()) == ["keep"]


def test_batch_error_writes_nothing(store: LabelStore):
    store.set_drop("keep", drop_s=1.0)
    before = store.path.read_bytes()
    with pytest.raises(LabelError):
        with store.batch():
            store.set_drop("t0", drop_s=2.0)
            store.set_drop("t1", drop_s=-2.0)
    assert store.path.read_bytes() == before and len(store.history()) == 1


@pytest.mark.parametrize("damage", ["garbage", "truncated", "empty", "not_utf8", "wrong_type"])
def test_corrupt_store_is_one_line_error_and_recover_rebuilds(store: LabelStore, damage: str):
    for i in range(6):
        store.set_drop(f"trial-{i}", drop_s=1.0 + i, start_ns=START)
    store.exclude("trial-2", "failed grasp")
    good = store.all()
    raw = store.path.read_bytes()
    broken = {
        "garbage": b"\x00\x13 garbage [[[ = \n",
        "truncated": raw[: len(raw) * 2 // 3],
        "empty": b"",
        "not_utf8": raw[:50] + b"\xff\xfe" + raw[50:],
        "wrong_type": raw.replace(b"drop_s = 1.0", b'drop_s = "soon"'),
    }[damage]
    store.path.write_bytes(broken)
    with pytest.raises(LabelError) as info:
        store.all()
    message = str(info.value)
    assert "\n" not in message and str(store.path) in message and "slipviz label recover" in message
    with pytest.raises(LabelError):
        store.set_drop("new", drop_s=1.0)  # no write over a broken store

    result = store.recover()
    assert result.trials == 6 and not result.already_consistent
    assert result.kept_aside is not None and result.kept_aside.read_bytes() == broken
    assert ".corrupt-" in result.kept_aside.name
    assert store.all() == good
    assert store.recover().already_consistent


def test_recover_without_journal_says_what_to_do(store: LabelStore):
    store.set_drop("t", drop_s=1.0)
    store.journal.path.unlink()
    store.path.write_bytes(b"junk")
    with pytest.raises(LabelError, match="version control or a backup"):
        store.recover()


def test_recover_of_a_store_that_is_not_there_creates_nothing(tmp_path):
    store = LabelStore(tmp_path / "typo.toml")
    with pytest.raises(LabelError, match="nothing to recover"):
        store.recover()
    assert list(tmp_path.iterdir()) == []  # no stray .lock beside a mistyped --store


def test_missing_store_replays_from_journal(store: LabelStore):
    store.set_drop("a", drop_s=1.0)
    store.set_drop("b", drop_s=2.0)
    expected = store.all()
    store.path.unlink()
    with pytest.warns(RecordingWarning, match="missing"):
        assert store.all() == expected
    store.recover()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert LabelStore(store.path).all() == expected


def test_journal_ahead_of_store_rolls_forward(store: LabelStore):
    """A writer killed after the journal fsync but before os.replace."""
    store.set_drop("a", drop_s=1.0)
    old_store = store.path.read_bytes()
    store.set_drop("a", drop_s=3.0)
    store.path.write_bytes(old_store)  # as if the replace never happened
    with pytest.warns(RecordingWarning, match="behind its journal"):
        assert store.get("a").drop_s == 3.0
    with pytest.warns(RecordingWarning):
        store.set_drop("b", drop_s=2.0)  # the next write saves the rolled-forward state
    assert tomllib.loads(store.path.read_text())["trials"]["a"]["drop_s"] == 3.0
    assert [c["seq"] for c in _journal_lines(store)] == [1, 2, 3]


def test_torn_journal_line_is_ignored_and_cut(store: LabelStore):
    store.set_drop("a", drop_s=1.0)
    with open(store.journal.path, "ab") as fh:
        fh.write(b'{"seq": 2, "op": "set_drop", "trial": "a", "bef')
    with pytest.warns(RecordingWarning, match="incomplete"):
        assert len(store.history()) == 1
    with pytest.warns(RecordingWarning, match="cut an incomplete"):
        store.set_drop("b", drop_s=2.0)
    assert [c["seq"] for c in _journal_lines(store)] == [1, 2]
    assert replay(store.journal.read(), store.journal.path) == store.all()


def test_overrides_resolve_seconds_with_given_starts(store: LabelStore):
    store.set_drop("s", drop_s=2.0)
    store.set_meta("m", object="book")  # facts only: no override
    # without a start the drop stays in seconds: the dataset resolves it with the recording's start
    assert store.overrides() == {"s": TrialLabel("s", None, False, "", "manual", drop_s=2.0)}
    assert store.overrides({"s": START})["s"].drop_ns == START + 2_000_000_000


def _meta(tid: str, drop_s: float | None, source: str = "gripper_command", start: int = START) -> TrialMeta:
    return TrialMeta(trial_id=tid, source=f"/bags/{tid}.bag", format="ros1", start_ns=start, end_ns=start + 10**10,
                     object="book", pattern="forward", condition="moving",
                     drop_ns=None if drop_s is None else start + round(drop_s * 1e9), drop_source=source)


def test_auto_proposals_respect_manual_labels(store: LabelStore):
    store.set_drop("manual", drop_s=5.0)  # no start yet
    store.set_drop("detected", drop_s=4.0, start_ns=START, source="ft_weight")
    store.set_drop("better", drop_s=4.0, start_ns=START, source="gripper_command")
    metas = [_meta("manual", 5.2), _meta("detected", 4.1), _meta("better", 4.3, "ft_weight"),
             _meta("fresh", 3.0), _meta("nodrop", None, "none")]
    proposals = {p.trial_id: p for p in propose(metas, store.all())}
    assert {k: p.action for k, p in proposals.items()} == {
        "manual": "keep", "detected": "update", "better": "keep", "fresh": "new", "nodrop": "no-drop"}
    assert proposals["manual"].difference_s == pytest.approx(0.2)
    assert proposals["detected"].difference_s == pytest.approx(0.1)

    changes = apply(store, list(proposals.values()))
    assert store.get("manual").drop_s == 5.0 and store.get("manual").drop_ns == START + 5_000_000_000  # start filled in
    assert store.get("manual").object == "book"
    assert store.get("detected").drop_s == pytest.approx(4.1) and store.get("detected").source == "gripper_command"
    assert store.get("fresh").drop_ns == START + 3_000_000_000
    assert store.get("better").drop_s == 4.0
    assert len(store.undo()) == len(changes)  # one batch
    assert store.get("fresh") is None and store.get("manual").drop_ns is None

    forced = {p.trial_id: p.action for p in propose(metas, store.all(), force=True)}
    assert forced["manual"] == "update" and forced["better"] == "update"
