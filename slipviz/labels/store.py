"""The label store: one human-readable TOML file per dataset, every change journaled first.

Write protocol, under the `<store>.lock` file lock:
1. read the store and roll forward any journal entries newer than its
   `journal_seq` (a writer killed between its two writes);
2. append the new changes to `<store>.journal.jsonl` and fsync;
3. write the whole store to a temp file beside it, fsync, os.replace, fsync the dir.
A reader therefore always finds the old or the new store, and the journal
alone can rebuild it (`recover`).
"""

from __future__ import annotations

import getpass
import math
import os
import tomllib
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Iterator, Mapping

import tomli_w

from slipviz.atomic import atomic_write_bytes, remove_stale_temps
from slipviz.labels.errors import RECOVER_FIX, LabelError
from slipviz.labels.journal import Change, Journal, replay
from slipviz.labels.lock import StoreLock
from slipviz.labels.record import INT64_MAX, MAX_DROP_S, LabelRecord
from slipviz.errors import warn
from slipviz.recordings.types import DROP_SOURCES, TrialLabel, TrialMeta, seconds_since, stamp_at

FORMAT = "slipviz-labels"
VERSION = 2  # 2: a record may hold end_ns (a store of version 1 has none, and loads as before)
DEFAULT_STORE = Path("labels.toml")
#: a drop given both as seconds and as a stamp must agree this closely
CONSISTENCY_NS = 1_000_000


def current_user() -> str:
    """SLIPVIZ_USER, else the login name; "unknown" where neither exists (containers)."""
    name = os.environ.get("SLIPVIZ_USER")
    if name:
        return name
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


def utc_now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


@dataclass
class _State:
    trials: dict[str, LabelRecord]
    seq: int  # last journal entry reflected in `trials`
    exists: bool
    rolled_forward: int = 0


@dataclass
class _Transaction:
    state: _State
    next_seq: int
    batch: str | None
    changes: list[Change] = field(default_factory=list)


@dataclass(frozen=True)
class RecoverResult:
    trials: int  # in the rebuilt store
    changes: int  # journal entries replayed
    kept_aside: Path | None  # where the previous store file went, when it was replaced
    already_consistent: bool


class LabelStore:
    """Engineers' labels of one dataset; every method is one locked, journaled transaction.

    `with store.batch(): ...` groups several changes into one transaction that
    `undo` reverts as a whole.
    """

    def __init__(self, path: Path | str = DEFAULT_STORE, lock_timeout_s: float = 30.0, user: str | None = None):
        self.path = Path(path)
        if self.path.is_dir():  # before anything is created beside it (a lock, a journal)
            raise LabelError(self.path, "is a directory, not a label store", "give a .toml file with --store")
        self.journal = Journal(self.path.with_name(self.path.name + ".journal.jsonl"))
        self._check_not_another_file()
        self.lock = StoreLock(self.path, lock_timeout_s)
        self.user = user or current_user()
        self._txn: _Transaction | None = None

    def _check_not_another_file(self) -> None:
        """A binary file with no journal beside it was never a label store (a dataset or a model given for
        --labels): said before a lock is made beside it, and not as a store to recover."""
        if self.journal.path.exists() or not self.path.is_file():
            return
        with open(self.path, "rb") as f:
            head = f.read(4096)
        try:
            head.decode("utf-8")
        except UnicodeDecodeError as exc:
            binary = exc.start < len(head) - 4  # not a multi-byte character cut at the end of the head
        else:
            binary = False
        if binary or b"\0" in head:
            raise LabelError(self.path, "is not a label store (binary data, not the TOML text slipviz writes)",
                             "give the label store's path (e.g. labels.toml), or a new path to start one")

    def __repr__(self) -> str:
        return f"LabelStore({str(self.path)!r})"

    @classmethod
    def existing(cls, path: Path | str, option: str = "--labels") -> "LabelStore":
        """The store at `path`, which must exist: a mistyped --labels would otherwise apply no labels at all."""
        store = cls(path)
        if not store.path.is_file():
            raise LabelError(store.path, f"no such label store ({option})",
                             "give the store your labels are in (`slipviz label list --store PATH`), or leave the option out")
        return store

    # ----------------------------------------------------------------- reading

    def get(self, trial_id: str) -> LabelRecord | None:
        return self.all().get(trial_id)

    def all(self) -> dict[str, LabelRecord]:
        """Every stored record, sorted by trial id."""
        if self._txn is not None:
            return dict(sorted(self._txn.state.trials.items()))
        with self.lock.hold(for_write=False):
            state = self._load()
        return dict(sorted(state.trials.items()))

    def __contains__(self, trial_id: str) -> bool:
        return self.get(trial_id) is not None

    def overrides(self, start_ns: Mapping[str, int] | None = None) -> dict[str, TrialLabel]:
        """What the dataset builder applies: trials with a drop time or an exclusion.

        A drop known only in seconds becomes a stamp through the record's start, or
        through `start_ns[trial_id]` when the caller knows the recording's start.
        """
        starts = start_ns or {}
        return {
            tid: record.to_label(starts.get(tid))
            for tid, record in self.all().items()
            if record.has_drop or record.excluded
        }

    def history(self, trial_id: str | None = None) -> list[Change]:
        """Journaled changes, oldest first; only one trial's when given."""
        with self.lock.hold(for_write=False):
            changes = self.journal.read()
        return [c for c in changes if trial_id is None or c.trial_id == trial_id]

    # ----------------------------------------------------------------- changes

    def check_known(self, trial_id: str, known: dict | None = None,
                    fix: str = "check the id with `slipviz label list`, or --force to store it anyway") -> None:
        """Refuse (LabelError) a trial id this store has never seen when it knows others: a typo would make a label
        that nothing ever reports (and leave the trial meant in the dataset)."""
        known = self.all() if known is None else known
        if known and trial_id not in known:
            import difflib

            close = difflib.get_close_matches(trial_id, list(known), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise LabelError(self.path, f"trial {trial_id!r} is not one of the {len(known)} trials in this store{hint}", fix)

    def _check_drop_values(self, trial_id: str, drop_s: float | None, stamp_ns: int | None) -> None:
        """Refuse a drop time that is no time at all (NaN, negative, past any recording) or a stamp out of range."""
        if drop_s is not None and (not math.isfinite(drop_s) or drop_s < 0 or drop_s > MAX_DROP_S):
            raise LabelError(self.path, f"trial {trial_id!r}: drop time {drop_s:.6g} s is not a time after the start within a recording",
                             f"give seconds from the recording start (0 to {MAX_DROP_S:.0f})")
        if stamp_ns is not None and not 0 <= stamp_ns <= INT64_MAX:
            raise LabelError(self.path, f"trial {trial_id!r}: stamp {str(stamp_ns)[:40]} is not a ROS stamp",
                             f"give a ROS stamp in ns (0 to {INT64_MAX})")

    def check_drop(self, trial_id: str, *, drop_s: float | None = None, stamp_ns: int | None = None,
                   meta: TrialMeta | None = None) -> None:
        """Refuse (LabelError) what would poison a dataset: a drop for a trial id this store has never seen
        when no recording vouches for it (a typo makes a label nothing ever reports), and a drop outside
        the recording it is given with, or of the recording the store learnt the trial's start and end from
        (a real slip would become "all normal")."""
        self._check_drop_values(trial_id, drop_s, stamp_ns)
        known = self.all()
        if meta is None:
            self.check_known(trial_id, known, "pass --recording PATH to check the id and the drop, or --force to label it anyway")
        record = known.get(trial_id)
        # a store written before it learnt ends (or a trial labelled without its recording) has no end: no check
        start, end = (meta.start_ns, meta.end_ns) if meta is not None else (
            (record.start_ns, record.end_ns) if record is not None else (None, None))
        if start is not None and end is not None:
            # seconds first: given with a stamp that disagrees, set_drop names the disagreement, the real mistake
            drop = stamp_at(start, drop_s) if drop_s is not None else stamp_ns
            if drop is not None and not start <= drop <= end:
                at = seconds_since(start, drop)
                raise LabelError(self.path, f"a drop at {at:.3f} s lies outside trial {trial_id!r} (0 to {(end - start) / 1e9:.3f} s)",
                                 "give a time inside the recording, or --force to store it anyway")

    def set_drop(
        self,
        trial_id: str,
        drop_s: float | None = None,
        stamp_ns: int | None = None,
        start_ns: int | None = None,
        source: str = "manual",
        note: str | None = None,
        meta: TrialMeta | None = None,
    ) -> Change | None:
        """Set the drop time, in seconds from the start and/or as a ROS stamp.

        The other form is derived when the recording start is known (argument,
        `meta.start_ns`, or stored). Returns None when nothing changed.
        """
        _check_source(self.path, source)
        if drop_s is None and stamp_ns is None:
            raise LabelError(self.path, f"trial {trial_id!r}: no drop time given", "give seconds from the start or a stamp")
        self._check_drop_values(trial_id, drop_s, stamp_ns)

        def change(before: LabelRecord | None) -> LabelRecord:
            base = before or LabelRecord(trial_id=trial_id)
            base = _with_meta(base, meta)
            start = start_ns if start_ns is not None else (meta.start_ns if meta is not None else base.start_ns)
            # the end is learnt with the start, from the same recording; a start from elsewhere leaves it unknown
            end = meta.end_ns if meta is not None and start == meta.start_ns else (
                base.end_ns if start == base.start_ns else None)
            new_s, new_ns = drop_s, stamp_ns
            if start is not None:
                if new_ns is not None and new_s is not None:
                    if abs(new_ns - (start + new_s * 1e9)) > CONSISTENCY_NS:
                        raise LabelError(
                            self.path,
                            f"trial {trial_id!r}: drop {new_s} s and stamp {new_ns} disagree by "
                            f"{(new_ns - start) / 1e9 - new_s:+.3f} s for start {start}",
                            "give only one of them",
                        )
                elif new_ns is not None:
                    new_s = (new_ns - start) / 1e9
                    if new_s < 0:
                        raise LabelError(self.path, f"trial {trial_id!r}: stamp {new_ns} is before the start {start}",
                                         "check the stamp (ROS time in ns)")
                else:
                    new_ns = start + round(new_s * 1e9)
                    if new_ns > INT64_MAX:
                        raise LabelError(self.path, f"trial {trial_id!r}: drop {new_s:.6g} s after start {start} is past the last ROS stamp",
                                         "give seconds within the recording")
            return replace(
                base,
                drop_s=None if new_s is None else float(new_s),
                drop_ns=new_ns,
                start_ns=start,
                end_ns=end,
                source=source,
                note=base.note if note is None else note,
            )

        return self._change(trial_id, "set_drop", change)

    def exclude(self, trial_id: str, reason: str) -> Change | None:
        """Leave a trial out of datasets (a failed trial); the drop time is kept."""
        if not reason.strip():
            raise LabelError(self.path, f"trial {trial_id!r}: no reason given for excluding it",
                             "say why, e.g. --reason 'toy caught in the gripper'")
        return self._change(
            trial_id, "exclude",
            lambda before: replace(before or LabelRecord(trial_id=trial_id), excluded=True, reason=reason.strip()),
        )

    def include(self, trial_id: str) -> Change | None:
        """Undo an exclusion (None when the trial was not excluded)."""

        def change(before: LabelRecord | None) -> LabelRecord:
            if before is None:
                raise LabelError(self.path, f"trial {trial_id!r} has no label", "see `slipviz label list` for the trial ids")
            return replace(before, excluded=False, reason="")

        return self._change(trial_id, "include", change)

    def set_meta(
        self,
        trial_id: str,
        object: str | None = None,
        pattern: str | None = None,
        condition: str | None = None,
        start_ns: int | None = None,
        note: str | None = None,
        end_ns: int | None = None,
    ) -> Change | None:
        """Set what the trial was; a new start stamp completes a drop known in one form only.

        `end_ns` (the recording's end, given with its start) lets `check_drop` refuse a drop past it later.
        """

        def change(before: LabelRecord | None) -> LabelRecord:
            base = before or LabelRecord(trial_id=trial_id)
            updates = {k: v for k, v in
                       dict(object=object, pattern=pattern, condition=condition, note=note).items() if v is not None}
            if start_ns is not None and start_ns != base.start_ns:
                if base.start_ns is not None and base.has_drop:
                    raise LabelError(
                        self.path,
                        f"trial {trial_id!r}: start {start_ns} differs from the stored start {base.start_ns}",
                        "the trial id may name another recording; set the drop again with `slipviz label set`",
                    )
                updates["start_ns"] = start_ns
                updates["end_ns"] = None  # learnt again below from the same recording, or unknown
                if base.drop_ns is None and base.drop_s is not None:
                    updates["drop_ns"] = start_ns + round(base.drop_s * 1e9)
                elif base.drop_s is None and base.drop_ns is not None:
                    updates["drop_s"] = (base.drop_ns - start_ns) / 1e9
            start = updates.get("start_ns", base.start_ns)
            if end_ns is not None and start is not None:  # an end means nothing without the start it follows
                if end_ns < start:
                    raise LabelError(self.path, f"trial {trial_id!r}: end {end_ns} is before the start {start}",
                                     "give the recording's own start and end stamps")
                updates["end_ns"] = end_ns
            return replace(base, **updates)

        return self._change(trial_id, "set_meta", change)

    def remove(self, trial_id: str) -> Change | None:
        """Forget a trial's label entirely (journaled, so `undo` brings it back)."""
        return self._change(trial_id, "remove", lambda before: None)

    def undo(self) -> list[Change]:
        """Revert the latest change not yet undone (a whole batch at once); the undo is journaled too."""
        if self._txn is not None:
            raise LabelError(self.path, "undo inside a batch", "undo after the batch has been written")
        if not self.journal.path.exists():  # said before the lock is taken: nothing is created for nothing
            raise LabelError(self.path, "nothing to undo", "see `slipviz label history`")
        with self._transaction(batch=None) as txn:
            history = self.journal.read(quiet=True)
            undone = {c.undoes for c in history if c.op == "undo"}
            open_changes = [c for c in history if c.op != "undo" and c.seq not in undone]
            if not open_changes:
                raise LabelError(self.path, "nothing to undo", "see `slipviz label history`")
            target = open_changes[-1]
            group = [target] if target.batch is None else [c for c in open_changes if c.batch == target.batch]
            if len(group) > 1:
                txn.batch = str(txn.next_seq)
            for old in reversed(group):
                restored = old.record_before(self.journal.path)
                if restored is not None:
                    restored = replace(restored, who=self.user, when=utc_now())
                self._record(txn, old.trial_id, "undo", restored, undoes=old.seq)
            return list(txn.changes)

    @contextmanager
    def batch(self) -> Iterator[LabelStore]:
        """Hold the lock and write once for many changes; `undo` reverts them together."""
        if self._txn is not None:
            yield self
            return
        with self._transaction(batch="pending") as txn:
            txn.batch = str(txn.next_seq)
            self._txn = txn
            try:
                yield self
            finally:
                self._txn = None

    def recover(self) -> RecoverResult:
        """Rebuild the store from its journal; a store that differs is kept aside first."""
        if not self.path.exists() and not self.journal.path.exists():  # before the lock: no stray .lock for a typo
            raise LabelError(self.path, f"nothing to recover: neither the store nor its journal {self.journal.path.name} "
                             "is here", "check --store or $SLIPVIZ_LABELS")
        with self.lock.hold():
            remove_stale_temps(self.path)
            self.journal.repair_tail()
            changes = self.journal.read()
            try:
                current: _State | None = self._load(quiet=True)
                problem = None
            except LabelError as exc:
                current, problem = None, exc
            if not changes:
                if problem is None:
                    trials = len(current.trials) if current else 0
                    return RecoverResult(trials, 0, None, already_consistent=True)
                raise LabelError(
                    self.path, f"cannot rebuild: the journal {self.journal.path.name} is missing or empty",
                    "restore the store from version control or a backup",
                )
            rebuilt = replay(changes, self.journal.path)
            last = changes[-1].seq
            if current is not None and current.exists and current.rolled_forward == 0 and current.seq == last \
                    and current.trials == rebuilt:
                return RecoverResult(len(rebuilt), len(changes), None, already_consistent=True)
            if problem is None and current is not None and current.exists:
                # a readable store that knows more than the journal: rebuilding would drop live labels
                lost = sorted(set(current.trials) - set(rebuilt))
                if lost or current.seq > last:
                    what = []
                    if current.seq > last:
                        what.append(f"the store reflects change {current.seq} but the journal ends at change {last}")
                    if lost:
                        shown = ", ".join(repr(t)[:40] for t in lost[:3]) + (", ..." if len(lost) > 3 else "")
                        what.append(f"{len(lost)} trial(s) of the store are not in the journal ({shown})")
                    raise LabelError(
                        self.path, f"not recovered: the journal {self.journal.path.name} is incomplete ({'; '.join(what)})",
                        "nothing was changed; the store itself is readable and is what `label list` shows: "
                        "restore the journal from a backup, or move the store aside to rebuild from the journal alone",
                    )
            kept_aside = None
            if self.path.exists() and not (current is not None and _store_matches_prefix(current, changes, self)):
                tag = "corrupt" if problem is not None else "before-recover"
                stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
                kept_aside = self.path.with_name(f"{self.path.name}.{tag}-{stamp}")
                os.replace(self.path, kept_aside)
            self._write(rebuilt, last)
            return RecoverResult(len(rebuilt), len(changes), kept_aside, already_consistent=False)

    # ----------------------------------------------------------------- internals

    def _change(self, trial_id: str, op: str, make: Callable[[LabelRecord | None], LabelRecord | None]) -> Change | None:
        _check_trial_id(self.path, trial_id)
        if self._txn is not None:
            return self._apply(self._txn, trial_id, op, make)
        with self._transaction(batch=None) as txn:
            return self._apply(txn, trial_id, op, make)

    def _apply(self, txn: _Transaction, trial_id: str, op: str,
               make: Callable[[LabelRecord | None], LabelRecord | None]) -> Change | None:
        before = txn.state.trials.get(trial_id)
        after = make(before)
        if after is None and before is None:
            return None
        if after is not None:
            if after.same_label(before):
                return None
            after = replace(after, who=self.user, when=utc_now())
        return self._record(txn, trial_id, op, after)

    def _record(self, txn: _Transaction, trial_id: str, op: str, after: LabelRecord | None,
                undoes: int | None = None) -> Change:
        before = txn.state.trials.get(trial_id)
        when = after.when if after is not None and after.when else utc_now()
        change = Change(
            seq=txn.next_seq,
            op=op,
            trial_id=trial_id,
            before=None if before is None else before.to_dict(),
            after=None if after is None else after.to_dict(),
            who=self.user,
            when=when,
            batch=txn.batch,
            undoes=undoes,
        )
        txn.next_seq += 1
        txn.changes.append(change)
        if after is None:
            txn.state.trials.pop(trial_id, None)
        else:
            txn.state.trials[trial_id] = after
        return change

    @contextmanager
    def _transaction(self, batch: str | None) -> Iterator[_Transaction]:
        with self.lock.hold():
            remove_stale_temps(self.path)
            self.journal.repair_tail()
            state = self._load()
            journal_seq = self.journal.last_seq()
            if journal_seq < state.seq:
                warn(self.journal.path, f"the journal ends at change {journal_seq} but the store is at {state.seq}",
                     "history before this change is incomplete; restore the journal from a backup if you have one")
            txn = _Transaction(state=state, next_seq=max(journal_seq, state.seq) + 1, batch=batch)
            yield txn  # an exception here leaves both files untouched
            if txn.changes:
                self.journal.append(txn.changes)
                self._write(state.trials, txn.changes[-1].seq)
            elif state.rolled_forward:
                self._write(state.trials, state.seq)

    def _load(self, quiet: bool = False) -> _State:
        state = self._read_store()
        pending = self.journal.changes_after(state.seq)
        if pending:
            if not quiet:
                what = "is missing" if not state.exists else f"is {len(pending)} change(s) behind its journal"
                warn(self.path, f"the store {what} (an interrupted write); replayed from {self.journal.path.name}",
                     "the next change saves it, or run `slipviz label recover`")
            for change in pending:
                record = change.record_after(self.journal.path)
                if record is None:
                    state.trials.pop(change.trial_id, None)
                else:
                    state.trials[change.trial_id] = record
            state.seq = pending[-1].seq
            state.rolled_forward = len(pending)
        return state

    def _read_store(self) -> _State:
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return _State(trials={}, seq=0, exists=False)
        except IsADirectoryError as exc:
            raise LabelError(self.path, "is a directory, not a label store", "give a .toml file with --store") from exc
        except OSError as exc:
            raise LabelError(self.path, f"cannot be read ({exc.strerror})", "check its permissions") from exc
        return _parse_store(self.path, raw)

    def _write(self, trials: Mapping[str, LabelRecord], seq: int) -> None:
        atomic_write_bytes(self.path, render_store(trials, seq, self.journal.path.name))


def render_store(trials: Mapping[str, LabelRecord], seq: int, journal_name: str) -> bytes:
    ordered = {tid: trials[tid].to_dict() for tid in sorted(trials)}
    body = tomli_w.dumps({
        "format": FORMAT,
        "version": VERSION,
        "journal_seq": seq,
        "trials": ordered,
        # Last in the file: a store cut short anywhere loses it, so truncation is detected.
        "summary": {"trials": len(ordered), "complete": True},
    })
    header = (
        "# slipviz label store: one table per trial, sorted by trial id.\n"
        f"# Change it with `slipviz label ...`: every change is journaled in {journal_name}.\n"
    )
    return (header + body).encode("utf-8")


def _parse_store(path: Path, raw: bytes) -> _State:
    if not raw.strip():
        raise LabelError(path, "is empty (truncated)", RECOVER_FIX)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise LabelError(path, f"is not UTF-8 text (bad byte at offset {exc.start})", RECOVER_FIX) from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise LabelError(path, f"is not valid TOML ({exc})", RECOVER_FIX) from exc
    if data.get("format") != FORMAT:
        raise LabelError(path, f"is not a slipviz label store (no format = \"{FORMAT}\")",
                         "give the right file with --store, or " + RECOVER_FIX)
    version = data.get("version")
    if not isinstance(version, int) or version > VERSION:
        raise LabelError(path, f"has store version {version!r}, this slipviz reads {VERSION}", "update slipviz")
    summary = data.get("summary")
    if not isinstance(summary, dict) or summary.get("complete") is not True:
        raise LabelError(path, "is truncated (its closing [summary] table is missing)", RECOVER_FIX)
    seq = data.get("journal_seq")
    if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
        raise LabelError(path, "has no valid journal_seq", RECOVER_FIX)
    tables = data.get("trials", {})
    if not isinstance(tables, dict):
        raise LabelError(path, "has a [trials] entry that is not a table", RECOVER_FIX)
    trials = {tid: LabelRecord.from_dict(tid, table, path) for tid, table in tables.items()}
    return _State(trials=trials, seq=seq, exists=True)


def _store_matches_prefix(current: _State, changes: list[Change], store: LabelStore) -> bool:
    """True when the store file is just the journal replayed up to its seq (behind, not divergent)."""
    if not current.exists:
        return True
    try:
        on_disk = store._read_store()
    except LabelError:
        return False
    return on_disk.trials == replay([c for c in changes if c.seq <= on_disk.seq], store.journal.path)


def _with_meta(record: LabelRecord, meta: TrialMeta | None) -> LabelRecord:
    if meta is None:
        return record
    return replace(
        record,
        object=meta.object if meta.object is not None else record.object,
        pattern=meta.pattern if meta.pattern is not None else record.pattern,
        condition=meta.condition if meta.condition is not None else record.condition,
    )


def _check_source(path: Path, source: str) -> None:
    allowed = [s for s in DROP_SOURCES if s != "none"]
    if source not in allowed:
        raise LabelError(path, f"unknown drop source {source!r}", f"use one of {', '.join(allowed)}")


def _check_trial_id(path: Path, trial_id: str) -> None:
    if not isinstance(trial_id, str) or not trial_id.strip() or any(ord(ch) < 32 for ch in trial_id):
        raise LabelError(path, f"bad trial id {trial_id!r}", "give the id that `slipviz label list` or the recording shows")
