"""Drive a real Rerun viewer from Python: spawn it headless, open .rrd files, screenshot, read view reports.

Uses rerun.experimental.ViewerClient (0.41). Headless rendering needs a Vulkan
driver; on Debian `apt-get install mesa-vulkan-drivers libvulkan1` gives
lavapipe (software). XDG_RUNTIME_DIR must point at a private folder.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from slipviz.errors import SlipvizError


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
    current_time: object = None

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


def headless_env() -> str:
    """A private XDG_RUNTIME_DIR for the viewer (it refuses a shared or missing one)."""
    current = os.environ.get("XDG_RUNTIME_DIR")
    if current and Path(current).is_dir() and os.stat(current).st_uid == os.getuid():
        return current
    private = tempfile.mkdtemp(prefix="slipviz-xdg-")
    os.chmod(private, 0o700)
    os.environ["XDG_RUNTIME_DIR"] = private
    return private


def _loaded_viewer(rrd_files: Sequence[Path | str], port: int, load_timeout_s: float):
    """A fresh headless viewer with the files open and loaded (the caller quits it)."""
    ok, why = vulkan_available()
    if not ok:
        raise ViewerUnavailable(why)
    headless_env()
    from rerun.experimental import ViewerClient

    client = ViewerClient.spawn(headless=True, port=port, hide_welcome_screen=True)
    try:
        client.open([str(Path(p).resolve()) for p in rrd_files])
        deadline = time.monotonic() + load_timeout_s
        while client.get_state().loading and time.monotonic() < deadline:
            time.sleep(0.2)
    except BaseException:
        client.quit()
        raise
    return client


def snapshot(
    rrd_files: Sequence[Path | str],
    *,
    timeline: str | None = None,
    at: float | None = None,
    port: int = 9877,
    load_timeout_s: float = 60.0,
    settle_s: float = 1.0,
) -> Snapshot:
    """Open files in a fresh headless viewer, optionally move the cursor (duration seconds), screenshot, quit."""
    client = _loaded_viewer(rrd_files, port, load_timeout_s)
    try:
        if timeline is not None:
            client.set_time(timeline, duration=at if at is not None else 0.0, play_state="paused")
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
        current = state.recordings[0].current_time if state.recordings else None
        return Snapshot(png, views, current)
    finally:
        client.quit()


def view_shots(
    rrd_files: Sequence[Path | str],
    views: Sequence[str],
    times_s: Sequence[float],
    *,
    timeline: str = "drop_time",
    port: int = 9878,
    load_timeout_s: float = 60.0,
    settle_s: float = 0.8,
) -> dict[tuple[float, str], bytes]:
    """PNG of each named view at each cursor time (duration seconds) in one fresh headless viewer."""
    client = _loaded_viewer(rrd_files, port, load_timeout_s)
    try:
        ids = {v.name: v.view_id for v in client.get_state().views}
        missing = [name for name in views if name not in ids]
        if missing:
            raise ViewerUnavailable(f"the blueprint has no view named {missing[0]!r} (it has {', '.join(ids)})")
        shots: dict[tuple[float, str], bytes] = {}
        for at in times_s:
            client.set_time(timeline, duration=at, play_state="paused")
            time.sleep(settle_s)
            client.take_screenshot()  # the first paint after a time change can lag one frame
            for name in views:
                shots[(at, name)] = client.take_screenshot(ids[name])
        return shots
    finally:
        client.quit()
