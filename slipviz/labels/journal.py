"""The history journal: every change, appended and fsynced before the store is replaced.

One JSON object per line. The journal is the write-ahead log of the store: the
store records the sequence number it reflects, and any later journal entries
(a writer killed between the two writes) are rolled forward on the next open.
Replaying all entries from an empty store rebuilds it.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from slipviz.atomic import append_durably
from slipviz.labels.errors import LabelError
from slipviz.labels.record import LabelRecord
from slipviz.errors import warn

OPS = ("set_drop", "exclude", "include", "set_meta", "undo", "remove")


@dataclass(frozen=True)
class Change:
    """One journaled change of one trial; `before` / `after` are stored record tables (None: absent)."""

    seq: int
    op: str
    trial_id: str
    before: dict[str, Any] | None
    after: dict[str, Any] | None
    who: str
    when: str
    batch: str | None = None  # changes made by one command share it; undo reverts them together
    undoes: int | None = None  # for op "undo": the seq it reverted

    def to_json(self) -> str:
        data = {
            "seq": self.seq,
            "op": self.op,
            "trial": self.trial_id,
            "before": self.before,
            "after": self.after,
            "who": self.who,
            "when": self.when,
        }
        if self.batch is not None:
            data["batch"] = self.batch
        if self.undoes is not None:
            data["undoes"] = self.undoes
        return json.dumps(data, ensure_ascii=False, sort_keys=False)

    @classmethod
    def from_json(cls, data: Any) -> Change:
        if not isinstance(data, dict):
            raise ValueError("not an object")
        seq, op, trial = data.get("seq"), data.get("op"), data.get("trial")
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 1:
            raise ValueError("bad seq")
        if op not in OPS:
            raise ValueError(f"unknown op {op!r}")
        if not isinstance(trial, str) or not trial:
            raise ValueError("bad trial id")
        before, after = data.get("before"), data.get("after")
        for side in (before, after):
            if side is not None and not isinstance(side, dict):
                raise ValueError("before/after must be objects")
        undoes = data.get("undoes")
        if undoes is not None and not isinstance(undoes, int):
            raise ValueError("bad undoes")
        batch = data.get("batch")
        return cls(
            seq=seq,
            op=op,
            trial_id=trial,
            before=before,
            after=after,
            who=str(data.get("who", "")),
            when=str(data.get("when", "")),
            batch=str(batch) if batch is not None else None,
            undoes=undoes,
        )

    def record_after(self, path: Path | str) -> LabelRecord | None:
        return None if self.after is None else LabelRecord.from_dict(self.trial_id, self.after, path)

    def record_before(self, path: Path | str) -> LabelRecord | None:
        return None if self.before is None else LabelRecord.from_dict(self.trial_id, self.before, path)


class Journal:
    """Append-only JSONL file `<store>.journal.jsonl`."""

    def __init__(self, path: Path | str):
        self.path = Path(path)

    def exists(self) -> bool:
        return self.path.exists()

    def read(self, quiet: bool = False) -> list[Change]:
        """All readable changes in order; a torn last line or a corrupt line is skipped with a warning."""
        try:
            raw = self.path.read_bytes()
        except FileNotFoundError:
            return []
        except OSError as exc:
            raise LabelError(self.path, f"cannot read the journal ({exc.strerror})", "check its permissions") from exc
        lines = raw.split(b"\n")
        torn = lines.pop()  # b"" when the file ends with a newline, as every complete append does
        if torn.strip() and not quiet:
            warn(self.path, f"the last line is incomplete ({len(torn)} bytes, an interrupted write)",
                 "ignored; it never reached the store")
        changes: list[Change] = []
        last_seq = 0
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            try:
                change = Change.from_json(json.loads(line))
            except (ValueError, UnicodeDecodeError) as exc:
                if not quiet:
                    warn(self.path, f"line {number} is corrupt ({exc})", "skipped; later entries still replay")
                continue
            if change.seq <= last_seq:
                if not quiet:
                    warn(self.path, f"line {number} repeats sequence number {change.seq}", "skipped")
                continue
            last_seq = change.seq
            changes.append(change)
        return changes

    def changes_after(self, seq: int) -> list[Change]:
        """Changes with a sequence number above `seq`, reading only the tail of a long journal."""
        tail = self._tail(lambda changes: bool(changes) and changes[0].seq <= seq + 1)
        return [c for c in tail if c.seq > seq]

    def last_seq(self) -> int:
        tail = self._tail(bool)
        return tail[-1].seq if tail else 0

    def _tail(self, enough) -> list[Change]:
        """Complete changes of the file's tail, growing the tail until `enough(changes)` or the start."""
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return []
        block = 1 << 16
        with open(self.path, "rb") as fh:
            while True:
                start = max(0, size - block)
                fh.seek(start)
                chunk = fh.read(size - start)
                if start > 0:  # the first line of a mid-file block is partial
                    chunk = chunk[chunk.find(b"\n") + 1:] if b"\n" in chunk else b""
                changes = _parse_quiet(chunk)
                if start == 0 or enough(changes):
                    return changes
                block *= 4

    def repair_tail(self) -> None:
        """Cut an incomplete last line so the next append starts on a line of its own (hold the lock)."""
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return
        if size == 0:
            return
        with open(self.path, "rb+") as fh:
            fh.seek(size - 1)
            if fh.read(1) == b"\n":
                return
            keep = size
            step = 4096
            while keep > 0:
                begin = max(0, keep - step)
                fh.seek(begin)
                chunk = fh.read(keep - begin)
                pos = chunk.rfind(b"\n")
                if pos >= 0:
                    keep = begin + pos + 1
                    break
                keep = begin
            warn(self.path, f"cut an incomplete last line ({size - keep} bytes, an interrupted write)",
                 "nothing was lost: it never reached the store")
            fh.truncate(keep)
            fh.flush()
            os.fsync(fh.fileno())

    def append(self, changes: Iterable[Change]) -> None:
        data = "".join(c.to_json() + "\n" for c in changes).encode("utf-8")
        if data:
            append_durably(self.path, data)


def _parse_quiet(body: bytes) -> list[Change]:
    """Complete, valid lines only (the part after the last newline is an unfinished append)."""
    out: list[Change] = []
    for line in body.split(b"\n")[:-1]:
        if not line.strip():
            continue
        try:
            change = Change.from_json(json.loads(line))
        except (ValueError, UnicodeDecodeError):
            continue
        if not out or change.seq > out[-1].seq:
            out.append(change)
    return out


def replay(changes: Iterable[Change], path: Path | str) -> dict[str, LabelRecord]:
    """The store's trials after applying `changes` to an empty store."""
    state: dict[str, LabelRecord] = {}
    for change in changes:
        record = change.record_after(path)
        if record is None:
            state.pop(change.trial_id, None)
        else:
            state[change.trial_id] = record
    return state
