"""Crash-safe file replacement and appends: a reader sees the old or the new bytes, never a mix.

The one place every layer writes files through (labels, models, caches,
reports, bags, .rrd files); it belongs to no layer and imports only slipviz.errors.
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


#: a temp file whose writer is gone and that has not changed for this long is a leftover of a killed save
STALE_TEMP_S = 60.0


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return pid > 0  # another user's live process (or a number no process has)
    return True


def remove_dead_temps(path: Path) -> list[Path]:
    """Delete temp files beside `path` left by killed writers (dead pid, untouched for a minute); returns them.

    Safe without a lock: a live writer's pid is alive, and its file keeps changing.
    """
    import time

    path = Path(path)
    removed = []
    try:
        candidates = list(path.parent.glob(f"{temp_prefix(path)}*"))
    except OSError:
        return removed
    now = time.time()
    for stale in candidates:
        pid_text = stale.name[len(temp_prefix(path)) :].split("-", 1)[0]
        if not pid_text.isdigit() or _pid_alive(int(pid_text)):
            continue
        try:
            if now - stale.lstat().st_mtime < STALE_TEMP_S:
                continue
            stale.unlink()
            removed.append(stale)
        except OSError:
            pass
    return removed


def check_output_file(path: Path | str, what: str = "output", example: str = "out", probe: bool = True) -> Path:
    """`path` as a Path if a file can be written there; else SlipvizError with one line. Call before any work.

    `probe` creates and removes an empty file in the folder that will hold it: permission bits say yes
    to root and to /proc, where nothing can be written, and a model trained for an hour would be lost.
    The writers below check without it (they create their temp file right after).
    """
    from slipviz.errors import SlipvizError

    path = Path(path)
    if path.name in ("", ".", ".."):
        raise SlipvizError(f"{path}: is not a file name for the {what}; give a file path such as {path / example}")
    if len(path.name.encode()) > 230:  # the temp file beside it adds about 20 bytes to the name
        raise SlipvizError(f"{str(path)[:80]}...: file name of {len(path.name.encode())} bytes is too long; give a shorter one")
    try:
        if path.is_dir():
            raise SlipvizError(f"{path}: is a directory; give a file name for the {what}, e.g. {path / example}")
        if path.exists() and not path.is_file():
            raise SlipvizError(f"{path}: is not a regular file; give another path for the {what}")
        parent = path.parent
        while not parent.exists() and parent != parent.parent:  # the folder that will hold the new folders
            parent = parent.parent
        if not parent.is_dir():
            raise SlipvizError(f"{parent}: is not a directory, so {path.name} cannot be written in it; give another path for the {what}")
        if not os.access(parent, os.W_OK | os.X_OK):
            raise SlipvizError(f"{parent}: is not writable, so the {what} cannot be written there; give another path")
        if probe:
            trial = parent / f"{temp_prefix(path)}{os.getpid()}-probe{secrets.token_hex(4)}"  # a killed probe is a dead temp
            try:
                os.close(os.open(trial, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
            except OSError as exc:
                raise SlipvizError(f"{parent}: nothing can be written there ({exc.strerror or exc}), so the {what} "
                                   "cannot be saved; give another path") from None
            os.unlink(trial)
    except OSError as exc:  # a path the OS refuses outright (too long, a loop, no permission)
        raise SlipvizError(f"{str(path)[:160]}: cannot be used for the {what} ({exc.strerror or exc}); give another path") from None
    return path


def check_output_folder(path: Path | str, what: str = "output") -> Path:
    """`path` as a Path if a folder can hold the output there (it exists as one, or can be made); else SlipvizError
    with one line. Call before any work: errno text after an hour's work says little and loses it."""
    from slipviz.errors import SlipvizError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise SlipvizError(f"{path}: exists and is not a folder; give a folder (new or existing) for the {what}")
    check_output_file(path / "probe", what)  # the nearest existing folder on the way: there, and writable
    return path


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write `data` to a temp file beside `path`, fsync it, os.replace it over `path`, fsync the dir."""
    path = check_output_file(path, probe=False)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_temps(path)
    tmp = path.with_name(f"{temp_prefix(path)}{os.getpid()}-{secrets.token_hex(4)}")
    try:
        # created inside the try: a stop (SystemExit from a worker's SIGTERM, KeyboardInterrupt) that lands just
        # after the file exists still removes it (CI once found one left by a Ctrl-C'd parallel build)
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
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
    target = check_output_file(target, probe=False)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_dead_temps(target)
    tmp = target.with_name(f"{temp_prefix(target)}{os.getpid()}-{secrets.token_hex(4)}")
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
    return tmp


def commit(temp: Path, target: Path) -> None:
    """fsync a finished temp file, then replace `target` with it."""
    try:
        check_output_file(target, probe=False)
        with open(temp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(temp, target)
    except BaseException:
        Path(temp).unlink(missing_ok=True)  # a failed commit leaves nothing behind
        raise
    _fsync_dir(Path(target).parent)
