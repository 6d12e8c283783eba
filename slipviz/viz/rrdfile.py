"""Recording streams and atomic .rrd files.

Every trial is its own recording of the application "slipviz"; a saved .rrd
is written into a temp file beside its target and renamed when complete, so
no half-written file is ever left under the target's name.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Sequence

import rerun as rr
import rerun.blueprint as rrb

from slipviz.atomic import commit, temp_beside
from slipviz.errors import SlipvizError

APPLICATION_ID = "slipviz"

__all__ = ["APPLICATION_ID", "commit", "merge_rrd", "new_stream", "release_streams", "rerun_executable", "saved_stream",
           "temp_beside", "trial_file_name"]

#: names a folder of saved trials keeps for itself (the --compare overlay)
RESERVED_STEMS = frozenset({"compare"})
MAX_STEM_BYTES = 100


def trial_file_name(trial_id: str, used: set[str]) -> str:
    """`<trial_id>.rrd` made file-safe, at most ~100 bytes, and unique among `used` (which it extends).

    Two recordings with one trial id (a copy) get `<id>-2.rrd`: neither replaces the other.
    """
    import hashlib

    from slipviz.viz import entities as E

    stem = E.safe_name(trial_id)
    if len(stem.encode()) > MAX_STEM_BYTES:
        digest = hashlib.sha1(trial_id.encode("utf-8", "replace")).hexdigest()[:10]
        cut = stem
        while len(cut.encode()) > MAX_STEM_BYTES - 11:
            cut = cut[: len(cut) - max(1, (len(cut.encode()) - (MAX_STEM_BYTES - 11)) // 4)]
        stem = f"{cut}-{digest}"
    name, k = stem, 2
    while name.lower() in used or name.lower() in RESERVED_STEMS:
        name, k = f"{stem}-{k}", k + 1
    used.add(name.lower())
    return f"{name}.rrd"


def new_stream(recording_id: str, application_id: str = APPLICATION_ID) -> rr.RecordingStream:
    rec = rr.RecordingStream(application_id, recording_id=recording_id)
    rec.set_log_tick_enabled(False)  # only ros_time and drop_time: no log_tick/log_time clutter
    rec.set_log_time_enabled(False)
    return rec


def release_streams() -> None:
    """Free the native side of dropped recording streams now.

    rerun 0.41 keeps a dropped stream's native recording until the next
    sweep (rr.init does one); without this, saving many trials in one process
    grows by about 1.4 MiB per trial (measured in benchmarks/bench_viz.py).
    """
    import rerun_bindings

    cleanup = getattr(rerun_bindings, "flush_and_cleanup_orphaned_recordings", None)
    if cleanup is not None:
        try:
            cleanup()
        except RuntimeError:  # a sink whose server or viewer is gone cannot flush: nothing is left to free
            pass


@contextmanager
def saved_stream(
    target: Path | str,
    recording_id: str,
    *,
    blueprint: rrb.Blueprint | None = None,
    application_id: str = APPLICATION_ID,
) -> Iterator[rr.RecordingStream]:
    """A recording stream saving to `target` atomically: complete on success, nothing left on error."""
    target = Path(target)
    temp = temp_beside(target)
    rec = new_stream(recording_id, application_id)
    try:
        rec.save(temp, default_blueprint=blueprint)
        yield rec
        rec.flush()
        rec.disconnect()
        commit(temp, target)
    except BaseException:
        rec.disconnect()
        temp.unlink(missing_ok=True)
        raise
    finally:
        del rec
        release_streams()


def rerun_executable() -> str | None:
    """The `rerun` viewer binary: on PATH, else beside this Python (a virtual environment that is not activated)."""
    found = shutil.which("rerun")
    if found is None:
        beside = Path(sys.executable).parent / ("rerun.exe" if sys.platform == "win32" else "rerun")
        found = str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None
    return found


def merge_rrd(files: Sequence[Path], out: Path) -> Path:
    """Several .rrd/.rbl files -> one .rrd holding each recording in the order given (rerun's own merge), written
    atomically."""
    rerun_bin = rerun_executable()
    if rerun_bin is None:
        raise SlipvizError("the `rerun` command is missing from this environment; reinstall rerun-sdk")
    tmp = temp_beside(out)  # mode 0644 like every .rrd (mkstemp's 0600 kept others from reading out/demo.rrd)
    try:
        done = subprocess.run([rerun_bin, "rrd", "merge", *map(str, files), "-o", str(tmp)], capture_output=True, text=True)
        if done.returncode != 0:
            raise SlipvizError(f"{out}: rerun rrd merge failed ({done.stderr.strip().splitlines()[-1:]})")
        commit(tmp, out)
    finally:
        Path(tmp).unlink(missing_ok=True)
    return out
