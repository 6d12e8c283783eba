"""The review blueprint in a real headless Rerun viewer (lavapipe): every view loads without error."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from slipviz.viz import blueprint as B
from slipviz.viz.entities import DROP_TIME_OFFSET_NS
from slipviz.viz.viewer import SCREEN_SIZES, snapshot, vulkan_available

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
    assert {"hand camera", "head RGB", B.DEPTH_TITLE, B.MFCC_TITLE, B.LABELS_TITLE, B.FORCE_TITLE} <= names
    # the score view says its model and, where the model has one, the alarm rule its grey line is the level of
    assert any(n.startswith(B.nap_title(["multimodal"]).split(" · ")[0]) for n in names), names
    assert not shot.errors, shot.errors
    assert shot.current_time == 200_000_000  # the cursor sits where we put it: 0.2 s after the drop
    (ROOT / "out").mkdir(exist_ok=True)
    (ROOT / "out" / "screenshot.png").write_bytes(shot.png)


def _cursor_column(png: bytes) -> int:
    """x of the time cursor in a plot or lane screenshot: the column with the most light-grey pixels."""
    import cv2
    import numpy as np

    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(int)
    grey = (image.min(axis=2) > 130) & (image.max(axis=2) - image.min(axis=2) < 20)  # the cursor: ~(158, 158, 158)
    return int(grey[image.shape[0] // 4:].sum(axis=0).argmax())


def _colour_share(png: bytes, rgb: int) -> float:
    import cv2
    import numpy as np

    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)
    target = np.array([(rgb >> 24) & 255, (rgb >> 16) & 255, (rgb >> 8) & 255])
    return float((np.abs(image - target).max(axis=2) < 70).mean())  # lanes are drawn dimmed: (239, 83, 80) -> (187, 65, 63)


@pytest.fixture(scope="module")
def jpeg_trial_rrd(tmp_path_factory):
    from slipviz.recordings.source import open_recording
    from slipviz.recordings.synth.generate import plan_trials, write_trial
    from slipviz.recordings.synth.params import SynthParams
    from slipviz.viz.view import save_trial

    folder = tmp_path_factory.mktemp("jpeg-trial")
    params = SynthParams(width=64, height=48, duration_s=6.0, hand_rate_hz=15.0, head_rate_hz=10.0)  # JPEG cameras
    spec = plan_trials(1, objects=["book"], conditions=["standing"], seed=2, params=params)[0]
    bag = folder / write_trial(spec, folder, "ros2-mcap").path
    recording = open_recording(bag)
    assert recording.streams["hand_rgb"].msgtype.endswith("CompressedImage")
    save_trial(recording, folder / "trial.rrd")
    return folder / "trial.rrd"


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
@pytest.mark.parametrize("size", SCREEN_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_review_at_laptop_and_desktop_size(jpeg_trial_rrd, size):
    """Every camera shows pixels before and after the drop, the label lanes stay visible and line up with the NAP plot.

    JPEG frames before the drop (negative drop_time) used to show Rerun's "no data"
    placeholder; at 1366x768 the state lane was cut off; the lanes showed the whole
    trial under plots showing 4 s.
    """
    import cv2
    import numpy as np

    from slipviz.viz.log import STATE_COLORS
    from slipviz.viz.viewer import view_shots

    cameras = ("hand camera", "head RGB", B.DEPTH_TITLE)
    nap, lanes = B.nap_title([]), B.LABELS_TITLE
    times = (-3.0, -1.0, -0.2, 0.2)
    shots = view_shots([jpeg_trial_rrd], (*cameras, nap, lanes), times, window_size=size)
    for at in times:
        for name in cameras:
            image = cv2.imdecode(np.frombuffer(shots[(at, name)], np.uint8), cv2.IMREAD_COLOR).astype(float)
            h, w = image.shape[:2]
            centre = image[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4]
            # the placeholder is a dark flat panel with one line of text: few pixels differ from its median colour
            varied = (np.abs(centre - np.median(centre.reshape(-1, 3), axis=0)).max(axis=2) > 12).mean()
            assert varied > 0.5 and centre.mean() > 40, (size, at, name, varied, centre.mean())
        # the state lane is on screen: before the drop it is "holding" green, just after it "slip window" red
        state = "holding" if at < 0 else "slip window"
        assert _colour_share(shots[(at, lanes)], STATE_COLORS[state]) > 0.005, (size, at, state)
        # one time axis: the cursor stands at the same x in the NAP plot and in the lanes below it
        assert abs(_cursor_column(shots[(at, nap)]) - _cursor_column(shots[(at, lanes)])) <= 12, (size, at)


@pytest.mark.viewer
@pytest.mark.timeout(120)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_a_saved_trial_opens_on_the_drop(jpeg_trial_rrd):
    """Not on wall-clock time at the trial's end: on drop_time, replaying the window around the drop."""
    shot = snapshot([jpeg_trial_rrd], window_size=SCREEN_SIZES[0])
    assert shot.current_timeline == "drop_time"
    assert -3_000_000_000 <= shot.current_time <= 1_000_000_000, shot.current_time


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_open_review_shows_the_named_trial_before_its_drop(tmp_path):
    """A many-trial .rrd (like out/demo.rrd) opens on the trial asked for, paused before its drop."""
    import subprocess

    from screenshot import make_rrd
    from slipviz.viz.viewer import open_review, trial_ids

    files = []
    for name in ("a", "b"):
        folder = tmp_path / name
        folder.mkdir()
        files.append(make_rrd(folder, trial_id=f"trial-{name}"))
    merged = tmp_path / "merged.rrd"
    subprocess.run(["rerun", "rrd", "merge", *map(str, files), "-o", str(merged)], check=True, capture_output=True)
    assert sorted(trial_ids([merged])) == ["trial-a", "trial-b"]
    for trial in ("trial-b", "trial-a"):
        client = open_review([merged], trial=trial, at=-1.5, headless=True, port=9879)
        try:
            state = client.get_state()
            active = next(r for r in state.recordings if str(r.store_id) == str(state.active_recording))
            assert str(active.store_id).endswith(f":{trial}")
            assert active.current_timeline == "drop_time" and active.current_time == -1_500_000_000 + DROP_TIME_OFFSET_NS
        finally:
            client.quit()


def _camera_shows_pixels(png: bytes) -> tuple[bool, float, float]:
    """A camera panel shows a frame, not Rerun's flat "no data" placeholder (see the laptop/desktop test)."""
    import cv2
    import numpy as np

    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).astype(float)
    h, w = image.shape[:2]
    centre = image[h // 4 : 3 * h // 4, w // 4 : 3 * w // 4]
    varied = float((np.abs(centre - np.median(centre.reshape(-1, 3), axis=0)).max(axis=2) > 12).mean())
    return varied > 0.5 and centre.mean() > 40, varied, float(centre.mean())


@pytest.fixture(scope="module", params=[(160, 120), (640, 480)], ids=["160x120", "640x480"])
def camera_size_trial(request, tmp_path_factory):
    """A synthetic trial at the demo's camera size and at a real one (30 Hz hand camera), saved as a review."""
    from slipviz.recordings.source import open_recording
    from slipviz.recordings.synth.generate import plan_trials, write_trial
    from slipviz.recordings.synth.params import SynthParams
    from slipviz.viz.view import save_trial

    width, height = request.param
    folder = tmp_path_factory.mktemp(f"camera-{width}x{height}")
    params = SynthParams(width=width, height=height, duration_s=4.0, hand_rate_hz=30.0, head_rate_hz=15.0)
    spec = plan_trials(1, objects=["book"], conditions=["standing"], seed=3, params=params)[0]
    recording = open_recording(folder / write_trial(spec, folder, "ros2-mcap").path)
    assert (recording.meta.drop_ns - recording.meta.start_ns) / 1e9 > 2.1  # there is a frame 2 s before the drop
    save_trial(recording, folder / "trial.rrd", audio=False)
    return request.param, recording, folder / "trial.rrd"


def test_every_frame_is_one_compressed_blob(camera_size_trial):
    """Read back: one EncodedImage / EncodedDepthImage per camera frame, at its stamp; no decoded pixels anywhere."""
    import numpy as np
    from rerun.chunk import RrdReader

    from slipviz.recordings.profile import IMAGE_ROLES
    from slipviz.viz import entities as E

    _, recording, path = camera_size_trial
    for role in IMAGE_ROLES:
        if not recording.has(role):
            continue
        entity = E.IMAGE_ENTITIES[role]
        batches = [c.to_record_batch() for c in RrdReader(str(path)).stream().filter(content=entity, is_static=False).to_chunks()]
        names = {n for b in batches for n in b.schema.names}
        assert not names & {"Image:buffer", "DepthImage:buffer"}, (role, names)
        blob = "EncodedDepthImage:blob" if "depth" in role else "EncodedImage:blob"
        rows = sum(sum(1 for v in b.column(blob).to_pylist() if v) for b in batches)
        stamps = np.sort(np.concatenate([b.column(E.ROS_TIME).cast("int64").to_numpy() for b in batches]))
        assert rows == len(recording.stamps(role)) and (stamps == recording.stamps(role)).all(), role


@pytest.mark.viewer
@pytest.mark.timeout(240)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_every_camera_shows_its_frame_before_and_after_the_drop(camera_size_trial):
    """At -2 s and +0.2 s from the drop each camera panel shows its compressed frame (screenshots under out/issue28)."""
    from slipviz.viz.viewer import view_shots

    (width, height), _, path = camera_size_trial
    cameras = ("hand camera", "head RGB", B.DEPTH_TITLE)
    times = (-2.0, 0.2)
    shots = view_shots([path], cameras, times, window_size=SCREEN_SIZES[0])
    folder = ROOT / "out" / "issue28"
    folder.mkdir(parents=True, exist_ok=True)
    for (at, name), png in shots.items():
        (folder / f"{width}x{height}_{at:+g}s_{name.replace(' ', '-')}.png").write_bytes(png)
    for at in times:
        for name in cameras:
            ok, varied, mean = _camera_shows_pixels(shots[(at, name)])
            assert ok, (width, height, at, name, varied, mean)


OLD_REVIEW = ROOT / "tests" / "data" / "rrd" / "saved-before-issue28.rrd"  # drop at 0 on drop_time, frames decoded before it


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_a_review_saved_before_the_offset_still_opens_before_its_drop():
    """Written by slipviz before drop_time moved the drop to 1000 s: opened 1.5 s before its drop, its cameras shown."""
    from slipviz.viz.viewer import drop_time_offset_s, open_review, view_shots

    assert drop_time_offset_s(OLD_REVIEW) == 0.0
    client = open_review([OLD_REVIEW], at=-1.5, headless=True, port=9880, memory_limit="1GiB")  # `open --memory-limit`
    try:
        state = client.get_state()
        active = next(r for r in state.recordings if str(r.store_id) == str(state.active_recording))
        assert active.current_timeline == "drop_time" and active.current_time == -1_500_000_000
    finally:
        client.quit()
    shots = view_shots([OLD_REVIEW], ("hand camera",), (-1.5, 0.2), window_size=SCREEN_SIZES[0])
    assert all(_camera_shows_pixels(png)[0] for png in shots.values())


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_the_viewer_still_draws_no_compressed_frame_at_a_negative_time(tmp_path):
    """Why drop_time puts the drop at 1000 s, pinned: a compressed frame is blank at -2 s, drawn at +0.2 s.

    When this fails on a newer Rerun, it draws compressed frames before 0: put the drop back at 0
    (E.DROP_TIME_OFFSET_S) and the time labels read seconds from the drop. benchmarks/negative_time.py
    prints the whole table (measured the same on rerun-sdk 0.41.0 to 0.47.0).
    """
    from negative_time import measure

    shown = measure(tmp_path, kinds=("EncodedImage", "EncodedDepthImage", "Image"), port=9882)
    assert shown[("Image", -2.0)][0] and shown[("Image", 0.2)][0], shown  # the viewer draws at -2 s at all
    for kind in ("EncodedImage", "EncodedDepthImage"):
        assert shown[(kind, 0.2)][0], (kind, shown)
        assert not shown[(kind, -2.0)][0], f"{kind} is drawn at -2 s now: drop_time can put the drop at 0 ({shown})"


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
@pytest.mark.parametrize("size", SCREEN_SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_depth_and_mfcc_colour_bars_show_at_laptop_and_desktop_size(jpeg_trial_rrd, size):
    """Issue 26: a colour scale beside the depth image and under the MFCC image, on screen at both sizes.

    In each view the viridis-coloured pixels form two bands with a dark gap between: the image, then the bar
    (right of the depth image, under the MFCC one), which runs from purple to yellow. Screenshots:
    out/issue26/<size>-<view>.png.
    """
    import cv2
    import numpy as np

    from slipviz.viz.viewer import view_shots

    shots = view_shots([jpeg_trial_rrd], (B.DEPTH_TITLE, B.MFCC_TITLE, "trial"), (0.2,), window_size=size)
    folder = ROOT / "out" / "issue26"
    folder.mkdir(parents=True, exist_ok=True)
    for (_, name), png in shots.items():
        (folder / f"{size[0]}x{size[1]}-{name.split(' ')[0].lower()}.png").write_bytes(png)
    for name, axis in ((B.DEPTH_TITLE, 0), (B.MFCC_TITLE, 1)):  # depth: bands of columns; MFCC: bands of rows
        image = cv2.imdecode(np.frombuffer(shots[(0.2, name)], np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)
        colourful = image.max(axis=2) - image.min(axis=2) > 40  # viridis everywhere; labels and background grey
        profile = colourful.sum(axis=axis) > 0.05 * image.shape[axis]
        edges = np.flatnonzero(np.diff(np.concatenate([[0], profile.astype(int), [0]])))
        bands = list(zip(edges[::2], edges[1::2]))
        assert len(bands) >= 2, (size, name, bands)
        (a, b), (c, d) = bands[0], bands[-1]
        assert d - c < (b - a) / 2, (size, name, bands)  # the bar is the narrow band after the image
        bar = image[:, c:d] if axis == 0 else image[c:d]
        for rgb in ((253, 231, 37), (68, 1, 84)):  # both ends of the scale
            assert (np.abs(bar - rgb).max(axis=2) < 50).any(), (size, name, rgb)


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_the_verdict_stays_on_screen_with_a_long_trial_id(tmp_path):
    """Issue 26: at 1366x768 a long trial id pushed the verdict off the trial card; now it is the card's first line.

    The first text line (the verdict) ends inside the panel; the id's line below it may run past the edge.
    Screenshots: out/issue26/<size>-trial-long-id.png.
    """
    import cv2
    import numpy as np

    from screenshot import make_rrd
    from slipviz.viz.viewer import view_shots

    long_id = "plastic_bottle-rotation-disturbance-000-s2021-session-2026-12-23-robot-hsr-042"
    rrd = make_rrd(tmp_path, trial_id=long_id)
    folder = ROOT / "out" / "issue26"
    folder.mkdir(parents=True, exist_ok=True)
    for size in SCREEN_SIZES:
        png = view_shots([rrd], ("trial",), (0.2,), window_size=size)[(0.2, "trial")]
        (folder / f"{size[0]}x{size[1]}-trial-long-id.png").write_bytes(png)
        image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
        text = image > 150
        rows = text.any(axis=1)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], rows.astype(int), [0]])))
        lines = [(a, b) for a, b in zip(edges[::2], edges[1::2]) if b - a >= 5]  # text lines, not the panel border
        assert len(lines) >= 2, (size, lines)
        width = image.shape[1]
        ends = [int(np.flatnonzero(text[a:b].any(axis=0)).max()) for a, b in lines[:2]]
        assert ends[0] < 0.6 * width, (size, ends, width)  # "detected +100 ms": whole, well inside the panel
        assert ends[1] > ends[0]


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_a_stale_camera_is_marked_in_the_viewer(tmp_path):
    """Issue 26: a stale frame looked live. In the real viewer the head RGB view shows the red stale frame while
    the camera is silent (0.4 s into a 0.8 s gap) and not once a frame is fresh; the hand camera never.
    Screenshots: out/issue26/<size>-stale-<when>.png."""
    from viz_trial import TrialShape, write_trial

    from slipviz.recordings.source import open_recording
    from slipviz.viz.log import STALE_COLOR
    from slipviz.viz.view import save_trial
    from slipviz.viz.viewer import view_shots

    bag = write_trial(tmp_path / "gap.bag", TrialShape(duration_s=3.0, drop_s=2.0, width=160, height=120,
                                                       head_rgb_gap_s=(1.0, 1.8)))
    save_trial(open_recording(bag), tmp_path / "gap.rrd")
    folder = ROOT / "out" / "issue26"
    folder.mkdir(parents=True, exist_ok=True)
    for size in SCREEN_SIZES:
        shots = view_shots([tmp_path / "gap.rrd"], ("head RGB", "hand camera"), (-0.6, 0.2), window_size=size)
        for (at, name), png in shots.items():
            (folder / f"{size[0]}x{size[1]}-stale-{name.replace(' ', '-')}{at:+g}s.png").write_bytes(png)
        red = {key: _colour_share(png, STALE_COLOR) for key, png in shots.items()}
        assert red[(-0.6, "head RGB")] > 0.01, (size, red)  # the frame round the image
        assert red[(0.2, "head RGB")] < 0.001 and red[(-0.6, "hand camera")] < 0.001, (size, red)


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_a_hybrids_members_have_their_own_panel_and_no_legend_covers_its_score(tmp_path):
    """Issue 26: a hybrid's six member names, as a legend, covered its whole score panel at 1366x768. Now its
    score panel draws the fused score alone and the members panel each member in its keyed colour.
    Screenshots: out/issue26/<size>-review-hybrid.png (the whole window)."""
    import numpy as np

    from viz_trial import TrialShape, write_trial

    from slipviz.recordings.source import open_recording
    from slipviz.viz.log import MEMBER_COLORS, ScoreTrack
    from slipviz.viz.view import save_trial
    from slipviz.viz.viewer import snapshot, view_shots

    bag = write_trial(tmp_path / "trial.bag", TrialShape(duration_s=3.0, drop_s=2.0, width=160, height=120))
    recording = open_recording(bag)
    ticks = np.arange(recording.meta.start_ns, recording.meta.end_ns, 100_000_000)
    after = ticks >= recording.meta.drop_ns + 100_000_000
    names = ["hand_rgb", "head_depth", "ft", "mic", "early", "learned"]
    members = {m: np.where(after, 3.0 + j, 0.4 + 0.1 * j) + 0.2 * np.sin(np.arange(len(ticks)) + j) for j, m in enumerate(names)}
    fused = np.max(np.stack(list(members.values())), axis=0)
    track = ScoreTrack("hybrid", ticks, fused, 3.657, members=members, score_name="hybrid score",
                       rule="2 of 2 over 3.657, refractory 0.1 s")
    save_trial(recording, tmp_path / "trial.rrd", scores=[track])
    score_view, members_view = B.nap_title(["hybrid"], [track.rule], fused=True), B.members_title("hybrid", names)
    folder = ROOT / "out" / "issue26"
    folder.mkdir(parents=True, exist_ok=True)
    for size in SCREEN_SIZES:
        (folder / f"{size[0]}x{size[1]}-review-hybrid.png").write_bytes(
            snapshot([tmp_path / "trial.rrd"], timeline="drop_time", at=0.2, window_size=size).png)
        shots = view_shots([tmp_path / "trial.rrd"], (score_view, members_view), (0.2,), window_size=size)
        for colour in MEMBER_COLORS:
            assert _tint_share(shots[(0.2, members_view)], colour) > 0.0002, (size, hex(colour))
        # blue, green and teal are far from the fused score's purple, the alarms' red and the grey level
        apart = [0x64B5F6FF, 0x81C784FF, 0x4DB6ACFF]
        assert set(apart) <= set(MEMBER_COLORS)
        assert max(_tint_share(shots[(0.2, score_view)], c) for c in apart) < 0.0001, size


def _tint_share(png: bytes, rgb: int) -> float:
    """Share of coloured pixels near `rgb` (anti-aliased grey text and grid lines are never counted)."""
    import cv2
    import numpy as np

    image = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(int)
    target = np.array([(rgb >> 24) & 255, (rgb >> 16) & 255, (rgb >> 8) & 255])
    chroma = image.max(axis=2) - image.min(axis=2) > 40
    return float(((np.abs(image - target).max(axis=2) < 40) & chroma).mean())


@pytest.mark.viewer
@pytest.mark.timeout(150)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_compare_keys_its_trials_beside_the_plots(tmp_path):
    """Issue 26: `--compare` drew legends over the data. Now the key is a panel of its own, with text in it, and
    each trial's colour is in the NAP-free weight panel. Screenshots: out/issue26/<size>-compare.png."""
    from viz_trial import TrialShape, write_trial

    from slipviz.cli import run
    from slipviz.viz.log import TRIAL_COLORS
    from slipviz.viz.viewer import snapshot, view_shots

    bags = [write_trial(tmp_path / f"t{i}.bag", TrialShape(trial_id=f"cmp-{i}", drop_s=1.5 + 0.2 * i, duration_s=3.0))
            for i in range(3)]
    assert run(["view", *map(str, bags), "--save", str(tmp_path / "out"), "--compare", "--no-images"]) == 0
    compare = tmp_path / "out" / "compare.rrd"
    folder = ROOT / "out" / "issue26"
    folder.mkdir(parents=True, exist_ok=True)
    for size in SCREEN_SIZES:
        (folder / f"{size[0]}x{size[1]}-compare.png").write_bytes(
            snapshot([compare], timeline="drop_time", at=0.2, window_size=size).png)
        weight = f"{B.LOAD_CHANGE} by trial"
        shots = view_shots([compare], ("trials by colour", weight), (0.2,), window_size=size)
        import cv2
        import numpy as np

        key = cv2.imdecode(np.frombuffer(shots[(0.2, "trials by colour")], np.uint8), cv2.IMREAD_GRAYSCALE)
        assert (key > 150).sum() > 300, size  # its text is on screen
        for colour in TRIAL_COLORS[:3]:
            assert _tint_share(shots[(0.2, weight)], colour) > 0.0002, (size, hex(colour))
