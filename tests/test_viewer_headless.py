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


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_camera_panels_show_pixels_before_and_after_the_drop(tmp_path):
    """JPEG frames before the drop (negative drop_time) used to show Rerun's "no data" placeholder."""
    import cv2
    import numpy as np

    from slipviz.recordings.source import open_recording
    from slipviz.recordings.synth.generate import plan_trials, write_trial
    from slipviz.recordings.synth.params import SynthParams
    from slipviz.viz.view import save_trial
    from slipviz.viz.viewer import view_shots

    params = SynthParams(width=64, height=48, duration_s=4.5, hand_rate_hz=15.0, head_rate_hz=10.0)  # JPEG cameras
    spec = plan_trials(1, objects=["book"], conditions=["standing"], seed=2, params=params)[0]
    bag = tmp_path / write_trial(spec, tmp_path, "ros2-mcap").path
    recording = open_recording(bag)
    assert recording.streams["hand_rgb"].msgtype.endswith("CompressedImage")
    save_trial(recording, tmp_path / "trial.rrd")
    cameras = ("hand camera", "head RGB", "head depth")
    shots = view_shots([tmp_path / "trial.rrd"], cameras, (-3.0, -1.0, -0.2, 0.2))
    for (at, name), png in shots.items():
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(float)
        h, w = image.shape[:2]
        centre = image[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4]
        # the placeholder is a dark flat panel with one line of text: few pixels differ from its median colour
        varied = (np.abs(centre - np.median(centre.reshape(-1, 3), axis=0)).max(axis=2) > 12).mean()
        assert varied > 0.5 and centre.mean() > 40, (at, name, varied, centre.mean())
