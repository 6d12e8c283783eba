"""Recording streams and atomic .rrd files.

Every trial is its own recording of the application "slipviz"; a saved .rrd
is written into a temp file beside its target and renamed when complete, so
no half-written file is ever left under the target's name.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

import rerun as rr
import rerun.blueprint as rrb

from slipviz.atomic import commit, temp_beside

APPLICATION_ID = "slipviz"

__all__ = ["APPLICATION_ID", "commit", "new_stream", "release_streams", "saved_stream", "temp_beside"]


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
        cleanup()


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
