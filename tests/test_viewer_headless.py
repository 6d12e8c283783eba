"""The review blueprint in a real headless Rerun viewer (lavapipe): every view loads without error."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from slipviz.viz.viewer import snapshot, vulkan_available

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

AVAILABLE, WHY = vulkan_available()


@pytest.mark.viewer
@pytest.mark.timeout(120)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_every_view_loads_without_error(tmp_path):
    from screenshot import make_rrd

    shot = snapshot([make_rrd(tmp_path)], timeline="drop_time", at=0.2)
    assert shot.png.startswith(b"\x89PNG")
    names = {v.name for v in shot.views}
    assert {"hand camera", "head RGB", "head depth", "MFCC (last 3 s)", "NAP score vs threshold", "labels", "force [N]"} <= names
    assert not shot.errors, shot.errors
    assert shot.current_time == 200_000_000  # the cursor sits where we put it: 0.2 s after the drop
    (ROOT / "out").mkdir(exist_ok=True)
    (ROOT / "out" / "screenshot.png").write_bytes(shot.png)
