"""Drive a real Rerun viewer from Python: spawn it headless, open .rrd files, screenshot, read view reports.

Uses rerun.experimental.ViewerClient (0.41). Headless rendering needs a Vulkan
driver; on Debian `apt-get install mesa-vulkan-drivers libvulkan1` gives
lavapipe (software). XDG_RUNTIME_DIR must point at a private folder.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from slipviz.errors import SlipvizError
from slipviz.viz import entities as E


class ViewerUnavailable(SlipvizError):
    """No viewer can run here (no Vulkan driver, no rerun binary)."""


@dataclass
class ViewCheck:
    name: str
    origin: str
    visible: bool
    reports: list[str] = field(default_factory=list)  # "severity: summary" lines


@dataclass
class Snapshot:
    png: bytes
    views: list[ViewCheck]
    current_time: object = None  # ns on current_timeline (on drop_time: from the drop)
    current_timeline: str | None = None
    store_id: str | None = None  # the active recording

    @property
    def errors(self) -> list[str]:
        return [f"{v.name} ({v.origin}): {r}" for v in self.views for r in v.reports if r.lower().startswith("error")]


def vulkan_available() -> tuple[bool, str]:
    """Whether a Vulkan ICD (e.g. lavapipe) is installed; the reason when not."""
    icd_dirs = [Path("/usr/share/vulkan/icd.d"), Path("/etc/vulkan/icd.d")]
    icds = [p for d in icd_dirs if d.is_dir() for p in d.glob("*.json")]
    if not icds:
        return False, "no Vulkan driver (install mesa-vulkan-drivers libvulkan1 for lavapipe)"
    if shutil.which("rerun") is None:
        return False, "the rerun viewer binary is not on PATH (pip install rerun-sdk)"
    return True, ", ".join(p.name for p in icds)


def _private_dir(prefix: str) -> str:
    """A 0700 temporary folder removed when this process exits (every run of a test suite left two behind)."""
    path = tempfile.mkdtemp(prefix=prefix)
    atexit.register(shutil.rmtree, path, ignore_errors=True)
    return path


def headless_env() -> str:
    """A private XDG_RUNTIME_DIR for the viewer (it refuses a shared or missing one)."""
    current = os.environ.get("XDG_RUNTIME_DIR")
    if current and Path(current).is_dir() and os.stat(current).st_uid == os.getuid():
        return current
    private = _private_dir("slipviz-xdg-")
    os.chmod(private, 0o700)
    os.environ["XDG_RUNTIME_DIR"] = private
    return private


@contextlib.contextmanager
def viewer_temp_dir(headless: bool = True):
    """TMPDIR for a viewer spawned inside: a private folder for a headless one, which dies with this process.

    The viewer makes a rerun-data-PID folder in TMPDIR and leaves it on quit (every run of the test suite left
    28 in /tmp); a detached, visible viewer outlives this process and keeps the usual TMPDIR.
    """
    if not headless:
        yield
        return
    previous = os.environ.get("TMPDIR")
    os.environ["TMPDIR"] = _shared_private_dir("slipviz-viewer-tmp-")
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("TMPDIR", None)
        else:
            os.environ["TMPDIR"] = previous


@functools.cache
def _shared_private_dir(prefix: str) -> str:
    """One private folder per prefix and process (removed when it exits)."""
    return _private_dir(prefix)


#: the screens a review must work on: a laptop's and a desktop's
SCREEN_SIZES: tuple[tuple[int, int], ...] = ((1366, 768), (1920, 1080))


def _sized_executable(window_size: tuple[int, int] | None) -> str | None:
    """A `rerun` that starts at `window_size`: ViewerClient.spawn passes no --window-size itself."""
    if window_size is None:
        return None
    rerun = shutil.which("rerun")
    if rerun is None:
        raise ViewerUnavailable("the rerun viewer binary is not on PATH (pip install rerun-sdk)")
    width, height = (int(v) for v in window_size)
    return _size_wrapper(rerun, width, height)


@functools.cache
def _size_wrapper(rerun: str, width: int, height: int) -> str:
    """The script that starts `rerun` at one size: one per size and process, in a private folder."""
    wrapper = Path(_private_dir("slipviz-rerun-")) / "rerun"
    wrapper.write_text(f'#!/bin/sh\nexec "{rerun}" --window-size {width}x{height} "$@"\n')
    wrapper.chmod(0o700)
    return str(wrapper)


def _loaded_viewer(rrd_files: Sequence[Path | str], port: int | None, load_timeout_s: float,
                   window_size: tuple[int, int] | None = None, headless: bool = True, memory_limit: str = "75%"):
    """A fresh viewer (headless by default) with the files open and loaded (the caller quits it)."""
    if headless:
        ok, why = vulkan_available()
        if not ok:
            raise ViewerUnavailable(why)
        headless_env()
    from rerun.experimental import ViewerClient

    if port is None:  # a free port: a viewer left behind by a failed run on a fixed one answered the next
        import socket

        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
    with viewer_temp_dir(headless):
        client = ViewerClient.spawn(headless=headless, port=port, hide_welcome_screen=True, memory_limit=memory_limit,
                                    executable_path=_sized_executable(window_size))
    try:
        client.open([str(Path(p).resolve()) for p in rrd_files])
        deadline = time.monotonic() + load_timeout_s
        while client.get_state().loading and time.monotonic() < deadline:
            time.sleep(0.2)
    except BaseException:
        client.quit()
        raise
    return client


def _time_shift(rrd_files: Sequence[Path | str], timeline: str | None) -> float:
    """Seconds to add to a time from the drop to reach the first file's drop_time (0 on other timelines)."""
    return drop_time_offset_s(rrd_files[0]) if timeline == E.DROP_TIME and rrd_files else 0.0


def snapshot(
    rrd_files: Sequence[Path | str],
    *,
    timeline: str | None = None,
    at: float | None = None,
    port: int | None = None,
    load_timeout_s: float = 60.0,
    settle_s: float = 1.0,
    window_size: tuple[int, int] | None = None,
) -> Snapshot:
    """Open files in a fresh headless viewer, optionally move the cursor (duration seconds), screenshot, quit.

    Without a cursor time the screenshot shows where the files open (the blueprint's playback). On
    drop_time, `at` is seconds from the drop, whichever offset the file has (drop_time_offset_s).
    """
    shift = _time_shift(rrd_files, timeline)
    client = _loaded_viewer(rrd_files, port, load_timeout_s, window_size)
    try:
        if timeline is not None:
            client.set_time(timeline, duration=(at if at is not None else 0.0) + shift, play_state="paused")
        time.sleep(settle_s)  # a few frames so views lay out and decode their images
        client.take_screenshot()  # the first paint after a time change can lag one frame
        time.sleep(0.3)
        png = client.take_screenshot()
        state = client.get_state()
        views = [
            ViewCheck(
                name=str(v.name), origin=str(v.origin), visible=bool(v.visible),
                reports=[f"{r.severity}: {r.summary}" for r in (v.reports or [])],
            )
            for v in state.views
        ]
        active = state.recordings[0] if state.recordings else None
        now = active.current_time if active else None
        if now is not None and active.current_timeline == E.DROP_TIME:  # reported from the drop, as `at` is given
            now = int(now - round(drop_time_offset_s(rrd_files[0]) * 1e9))
        return Snapshot(png, views, now,
                        active.current_timeline if active else None, str(active.store_id) if active else None)
    finally:
        client.quit()


def view_shots(
    rrd_files: Sequence[Path | str],
    views: Sequence[str],
    times_s: Sequence[float],
    *,
    timeline: str = "drop_time",
    port: int | None = None,
    load_timeout_s: float = 60.0,
    settle_s: float = 0.8,
    window_size: tuple[int, int] | None = None,
) -> dict[tuple[float, str], bytes]:
    """PNG of each named view at each cursor time (duration seconds; on drop_time: from the drop) in one fresh headless viewer."""
    shift = _time_shift(rrd_files, timeline)
    client = _loaded_viewer(rrd_files, port, load_timeout_s, window_size)
    try:
        ids = {v.name: v.view_id for v in client.get_state().views}
        missing = [name for name in views if name not in ids]
        if missing:
            raise ViewerUnavailable(f"the blueprint has no view named {missing[0]!r} (it has {', '.join(ids)})")
        shots: dict[tuple[float, str], bytes] = {}
        for at in times_s:
            client.set_time(timeline, duration=at + shift, play_state="paused")
            time.sleep(settle_s)
            client.take_screenshot()  # the first paint after a time change can lag one frame
            for name in views:
                shots[(at, name)] = _settled_screenshot(client, ids[name])
        return shots

    finally:
        client.quit()


def _settled_screenshot(client, view_id, timeout_s: float = 6.0) -> bytes:
    """A view's PNG once two in a row agree: a JPEG is decoded a few frames after the cursor reaches it."""
    previous = client.take_screenshot(view_id)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.25)
        current = client.take_screenshot(view_id)
        if current == previous:
            break
        previous = current
    return previous


def trial_ids(rrd_files: Sequence[Path | str]) -> list[str]:
    """The trials (recording ids) in saved .rrd files, in file order."""
    from rerun.chunk import RrdReader

    ids: list[str] = []
    for path in rrd_files:
        if Path(path).suffix == ".rrd":
            ids += [r.recording_id for r in RrdReader(str(path)).recordings() if r.recording_id not in ids]
    return ids


def queue_order(rrd_files: Sequence[Path | str]) -> list[str]:
    """The trials of a triage queue saved by `slipviz triage --save`, worst first (empty for other files)."""
    from rerun.chunk import RrdReader

    ranked: dict[str, int] = {}
    for path in rrd_files:
        if Path(path).suffix != ".rrd":
            continue
        reader = RrdReader(str(path))
        for store in reader.recordings():
            chunks = reader.stream(store=store).filter(content=f"/__properties/{E.TRIAGE_PROPERTY}").to_chunks()
            for chunk in chunks:
                batch = chunk.to_record_batch()
                if "rank" in batch.schema.names:
                    ranked.setdefault(store.recording_id, int(batch.column("rank").to_pylist()[0][0]))
    return sorted(ranked, key=ranked.get)


def drop_time_offset_s(rrd_file: Path | str, trial: str | None = None) -> float:
    """Where drop_time puts the drop in a saved trial (E.DROP_TIME_OFFSET_S; 0 in reviews saved before it).

    `trial`: the recording id in a many-trial file (default: its first recording).
    """
    from rerun.chunk import RrdReader

    reader = RrdReader(str(rrd_file))
    stores = [r for r in reader.recordings() if trial is None or r.recording_id == trial]
    if Path(rrd_file).suffix != ".rrd" or not stores:
        return 0.0
    chunks = reader.stream(store=stores[0]).filter(content=f"/__properties/{E.DROP_TIME_PROPERTY}").to_chunks()
    for chunk in chunks:
        batch = chunk.to_record_batch()
        if "drop_time_offset_s" in batch.schema.names:
            return float(batch.column("drop_time_offset_s").to_pylist()[0][0])
    return 0.0


def check_memory_limit(text: str) -> None:
    """ViewerUnavailable (one line) unless `text` is a size the viewer takes: 4GiB, 500MB, 50% (of this machine's)."""
    import re

    match = re.fullmatch(r"\s*(\d+(?:\.\d+)?)\s*(%|B|[kKMGT]i?B)\s*", text)
    if match is None or (match.group(2) == "%" and not 0 < float(match.group(1)) <= 100):
        raise ViewerUnavailable(f"--memory-limit {text!r} is not a size; give e.g. 4GiB, 500MB or 50% (of this machine's "
                                "memory, at most 100%)")


def open_review(
    rrd_files: Sequence[Path | str],
    *,
    trial: str | None = None,
    at: float = -2.0,
    headless: bool = False,
    port: int = 9876,
    window_size: tuple[int, int] | None = None,
    load_timeout_s: float = 120.0,
    memory_limit: str = "75%",
):
    """Open saved trials in a fresh viewer on one trial, paused `at` seconds from its drop.

    The viewer (Rerun 0.41) loads only the shown trial of the files and evicts the least recently
    seen data past `memory_limit` (e.g. "4GiB", "50%"), so many trials open in bounded memory.

    `rerun FILE.rrd` opens a many-trial file on whichever recording finished loading
    last; this names it. The trial defaults to a triage queue's worst, else the first in the files. Returns the
    ViewerClient (the caller quits a headless one; a windowed one is left running
    for the user). Raises ViewerUnavailable without a display when not headless.
    """
    from slipviz.viz.output import has_display

    missing = [str(p) for p in rrd_files if not Path(p).is_file()]
    if missing:
        raise ViewerUnavailable(f"{missing[0]}: no such file; give the .rrd written by `slipviz view --save` or `slipviz demo`")
    ids = trial_ids(rrd_files)
    if not ids:
        raise ViewerUnavailable(f"{rrd_files[0]}: holds no slipviz trial; give a .rrd written by `slipviz view --save`")
    if trial is None:
        trial = (queue_order(rrd_files) or ids)[0]  # a triage queue opens on its worst trial
    elif trial not in ids:
        import difflib

        close = difflib.get_close_matches(trial, ids, n=1)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise ViewerUnavailable(f"--trial {trial!r} is not in {', '.join(map(str, rrd_files))}; {hint}"
                                f"it holds {len(ids)} trial(s), e.g. {ids[0]!r}")
    check_memory_limit(memory_limit)  # before the display: a typo is said as itself, not as a viewer that failed
    if not headless and not has_display():
        raise ViewerUnavailable("no display here (DISPLAY / WAYLAND_DISPLAY unset); copy the .rrd to a machine with one, "
                                "or serve it: `rerun --serve-web FILE.rrd` and forward ports 9090 and 9876 over SSH")
    client = _loaded_viewer(rrd_files, port, load_timeout_s, window_size, headless=headless, memory_limit=memory_limit)
    try:
        show_trial(client, rrd_files, trial, at)
    except BaseException:
        client.quit()
        raise
    return client


def show_trial(client, rrd_files: Sequence[Path | str], trial: str, at: float = -2.0) -> None:
    """Switch a viewer that has `rrd_files` open to `trial`, paused `at` seconds from its drop."""
    from urllib.parse import quote

    at_file = at + next((drop_time_offset_s(p, trial) for p in rrd_files if trial in trial_ids([p])), 0.0)
    # Rerun 0.41 serves opened files as a dataset with one segment per recording and loads only one of them;
    # a segment URL with a #when= fragment loads the named trial with its cursor placed
    state = client.get_state()
    dataset = str(state.recordings[0].store_id).split(":")[1]
    client.open(f"{state.catalog_url}/dataset/{dataset}?segment_id={quote(trial)}#when={E.DROP_TIME}@{at_file:g}s")
    client.set_time(E.DROP_TIME, duration=at_file, play_state="paused")
