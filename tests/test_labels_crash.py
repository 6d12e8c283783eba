"""Writers killed at random points and writers racing: no label is ever lost or half-written."""

from __future__ import annotations

import multiprocessing
import os
import random
import signal
import time
import tomllib
import warnings
from pathlib import Path

import pytest

from slipviz.labels import LabelError, LabelStore
from slipviz.labels.journal import replay
from slipviz.labels.store import _parse_store

START = 1_700_000_000_000_000_000
FORK = multiprocessing.get_context("fork")  # children inherit the imports: a writer starts in ms

pytestmark = pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")


def _writer_forever(store_path: str, seed: int, ack_fd: int) -> None:
    """Loop over every kind of change; after each one returns, report its seq on the pipe."""
    warnings.simplefilter("ignore")
    store = LabelStore(store_path, user=f"writer{seed}")
    rng = random.Random(seed)
    while True:
        trial = f"trial-{rng.randrange(12):02d}"
        kind = rng.random()
        if kind < 0.5:
            change = store.set_drop(trial, drop_s=round(rng.uniform(3, 7), 3), start_ns=START, note=f"n{rng.random()}")
            changes = [change] if change else []
        elif kind < 0.65:
            change = store.exclude(trial, f"reason {rng.random()}")
            changes = [change] if change else []
        elif kind < 0.75 and store.get(trial) is not None:
            change = store.include(trial)
            changes = [change] if change else []
        elif kind < 0.85:
            with store.batch():
                changes = [c for c in (store.set_drop(f"batch-{i}", drop_s=rng.uniform(1, 2)) for i in range(3)) if c]
        else:
            try:
                changes = store.undo()
            except LabelError:  # nothing to undo
                changes = []
        for change in changes:
            os.write(ack_fd, f"{change.seq}\n".encode())


def _check_consistent(path: Path) -> dict:
    """The store on disk parses and is a replay of a journal prefix; the store as read equals the full replay."""
    store = LabelStore(path)
    on_disk = _parse_store(path, path.read_bytes())  # raises when half-written
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a torn last line or a roll-forward are expected here
        changes = store.journal.read()
        assert on_disk.trials == replay([c for c in changes if c.seq <= on_disk.seq], store.journal.path)
        current = store.all()
    assert current == replay(changes, store.journal.path)
    seqs = [c.seq for c in changes]
    assert seqs == list(range(1, len(seqs) + 1)), "journal sequence has gaps"
    return {"seqs": set(seqs), "store_seq": on_disk.seq, "journal_seq": seqs[-1] if seqs else 0}


def test_sigkill_during_writes_never_breaks_the_store(tmp_path: Path):
    path = tmp_path / "labels.toml"
    LabelStore(path).set_drop("seed", drop_s=1.0)
    rng = random.Random(1234)
    acked: set[int] = set()
    behind = 0
    deadline = time.monotonic() + 20
    kills = 0
    while kills < 40 and time.monotonic() < deadline:
        read_fd, write_fd = os.pipe()
        proc = FORK.Process(target=_writer_forever, args=(str(path), kills, write_fd))
        proc.start()
        os.close(write_fd)
        time.sleep(rng.uniform(0.005, 0.12))
        os.kill(proc.pid, signal.SIGKILL)
        proc.join()
        kills += 1
        with os.fdopen(read_fd, "rb") as fh:
            acked |= {int(x) for x in fh.read().split()}
        state = _check_consistent(path)
        assert acked <= state["seqs"], "an acknowledged change is missing from the journal"
        behind += state["journal_seq"] > state["store_seq"]
    assert kills >= 30 and len(acked) > 50
    # The next write (here: the parent) rolls any journal-ahead state into the store and cleans temp files.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        LabelStore(path).set_drop("final", drop_s=2.0)
    final = _check_consistent(path)
    assert final["store_seq"] == final["journal_seq"]
    assert not list(tmp_path.glob(".labels.toml.tmp-*"))
    print(f"kills={kills} acked={len(acked)} journal={final['journal_seq']} kills-with-journal-ahead={behind}")


def _writer_n(store_path: str, prefix: str, n: int) -> None:
    store = LabelStore(store_path, user=prefix)
    for i in range(n):
        store.set_drop(f"{prefix}-{i:03d}", drop_s=1.0 + i / 100, start_ns=START)


def test_two_writers_at_once_lose_nothing(tmp_path: Path):
    path = tmp_path / "labels.toml"
    writers = [FORK.Process(target=_writer_n, args=(str(path), name, 50)) for name in ("alice", "bob")]
    for w in writers:
        w.start()
    for w in writers:
        w.join(timeout=60)
        assert w.exitcode == 0
    store = LabelStore(path)
    trials = store.all()
    assert len(trials) == 100
    assert {r.who for r in trials.values()} == {"alice", "bob"}
    assert trials["bob-049"].drop_s == pytest.approx(1.49)
    state = _check_consistent(path)
    assert state["store_seq"] == state["journal_seq"] == 100
    assert tomllib.loads(path.read_text())["summary"]["trials"] == 100
