"""Cross-process lock of a label store (`<store>.lock`), held for every read-modify-write."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from filelock import FileLock, Timeout

from slipviz.labels.errors import LabelError


class StoreLock:
    """flock-based, so a killed holder releases it; re-entrant within one process and thread."""

    def __init__(self, store_path: Path, timeout_s: float = 30.0):
        self.store_path = Path(store_path)
        self.path = self.store_path.with_name(self.store_path.name + ".lock")
        self.timeout_s = timeout_s
        self._lock = FileLock(str(self.path), timeout=timeout_s)

    @contextmanager
    def hold(self, for_write: bool = True) -> Iterator[None]:
        if not for_write and not self.store_path.exists() and not self.path.exists():
            # reading a store nobody has written: nothing to guard, and no stray .lock left behind a typo
            yield
            return
        try:
            self._lock.acquire()
        except Timeout as exc:
            raise LabelError(
                self.store_path,
                f"another process has held the lock {self.path.name} for over {self.timeout_s:g} s",
                "wait for the other slipviz command to finish and retry",
            ) from exc
        except OSError as exc:
            if for_write:
                raise LabelError(
                    self.store_path, f"cannot create the lock file {self.path} ({exc.strerror})",
                    "make the store's directory writable",
                ) from exc
            # Reading a store in a read-only place: nobody can be writing it through us.
            yield
            return
        try:
            yield
        finally:
            self._lock.release()
