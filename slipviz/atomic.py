"""Crash-safe file replacement and appends: a reader sees the old or the new bytes, never a mix.

The one place every layer writes files through (labels, models, caches,
reports, bags, .rrd files); it belongs to no layer and imports nothing of slipviz.
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path


def _fsync_dir(directory: Path) -> None:
    # The rename itself lives in the directory entry: sync it so it survives power loss.
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # some filesystems do not allow opening directories
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_prefix(path: Path) -> str:
    return f".{path.name}.tmp-"


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to a temp file beside `path`, fsync it, os.replace it over `path`, fsync the dir."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{temp_prefix(path)}{os.getpid()}-{secrets.token_hex(4)}")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        try:  # keep the permissions someone gave the old file (a group-writable shared store)
            os.fchmod(fd, os.stat(path).st_mode & 0o7777)
        except FileNotFoundError:
            pass
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def remove_stale_temps(path: Path) -> None:
    """Delete temp files left by writers that were killed (call only while holding the store lock)."""
    path = Path(path)
    for stale in path.parent.glob(f"{temp_prefix(path)}*"):
        stale.unlink(missing_ok=True)


def append_durably(path: Path, data: bytes) -> None:
    """Append `data` in one write and fsync; creates the file (and syncs its dir entry) when new."""
    path = Path(path)
    created = not path.exists()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        view = memoryview(data)
        while view:
            written = os.write(fd, view)
            view = view[written:]
        os.fsync(fd)
    finally:
        os.close(fd)
    if created:
        _fsync_dir(path.parent)


def temp_beside(target: Path) -> Path:
    """An empty temp file in the same folder as `target`, for writers that need a path (so the rename is atomic)."""
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f"{temp_prefix(target)}{os.getpid()}-{secrets.token_hex(4)}")
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
    return tmp


def commit(temp: Path, target: Path) -> None:
    """fsync a finished temp file, then replace `target` with it."""
    with open(temp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(temp, target)
    _fsync_dir(Path(target).parent)
