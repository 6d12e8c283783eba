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


def test_a_drop_past_the_end_is_refused_without_the_recording_once_the_store_knows_it(two_bags, tmp_path, capsys):
    from slipviz.labels.store import LabelStore

    bag = sorted(two_bags.iterdir())[0]
    store = tmp_path / "labels.toml"
    assert run(["label", "set", bag.name, "--drop-at", "1.0", "--recording", str(bag), "--store", str(store)]) == 0
    record = LabelStore(store).get(bag.name)
    assert record.end_ns is not None and record.end_ns > record.start_ns  # learnt with the start
    before = (store.read_bytes(), (tmp_path / "labels.toml.journal.jsonl").read_bytes())
    capsys.readouterr()
    assert run(["label", "set", bag.name, "--drop-at", "99", "--store", str(store)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "99.000 s lies outside" in line and "--force" in line and str(store) in line
    assert (store.read_bytes(), (tmp_path / "labels.toml.journal.jsonl").read_bytes()) == before  # nothing journaled
    assert run(["label", "set", bag.name, "--drop-at", "2.0", "--store", str(store)]) == 0  # inside: as before
    assert run(["label", "set", bag.name, "--drop-at", "99", "--store", str(store), "--force"]) == 0


def test_auto_labels_teach_the_store_the_end_too(tmp_path):
    from slipviz.labels.errors import LabelError
    from slipviz.labels.store import LabelStore

    store = LabelStore(tmp_path / "labels.toml")
    store.set_meta("t1", start_ns=10**18, end_ns=10**18 + 5_500_000_000)  # what `label auto --apply` fills in
    with pytest.raises(LabelError, match="outside trial 't1' \\(0 to 5.500 s\\)"):
        store.check_drop("t1", drop_s=99.0)
    store.check_drop("t1", drop_s=5.0)


def test_a_store_written_before_ends_were_learnt_loads_and_checks_as_before(tmp_path):
    from slipviz.labels.store import LabelStore

    path = tmp_path / "old.toml"
    path.write_text('format = "slipviz-labels"\nversion = 1\njournal_seq = 0\n\n[trials.t1]\ndrop_s = 1.0\n'
                    'start_ns = 1000000000000000000\nsource = "manual"\nwho = "a"\nwhen = "2024-01-01T00:00:00.000Z"\n\n'
                    '[summary]\ntrials = 1\ncomplete = true\n')
    store = LabelStore(path)
    assert store.get("t1").end_ns is None
    store.check_drop("t1", drop_s=99.0)  # no end known: stored, as before
    store.set_drop("t1", drop_s=99.0)
    assert store.get("t1").drop_s == 99.0 and store.get("t1").end_ns is None
