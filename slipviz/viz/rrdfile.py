"""Atomic .rrd files: a recording stream saves into a temp file in the target's folder, then renames."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def temp_beside(target: Path) -> Path:
    """An empty temp file in the same folder as `target` (so the final rename is atomic)."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    os.close(fd)
    return Path(name)


def commit(temp: Path, target: Path) -> None:
    """fsync the finished temp file, then replace the target with it."""
    with open(temp, "rb+") as fh:
        os.fsync(fh.fileno())
    os.replace(temp, target)
