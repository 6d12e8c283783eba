"""Rerun logging of a trial: write a real bag, log it to .rrd, read it back and compare."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from slipviz.cli import run
from slipviz.errors import RecordingError
from slipviz.recordings.source import open_recording
from slipviz.recordings.types import TrialLabel
from slipviz.viz import entities as E
from slipviz.viz.blueprint import review_blueprint
from slipviz.viz.log import ScoreTrack, mfcc_history_images
from slipviz.viz.view import save_trial, view

sys.path.insert(0, str(Path(__file__).parent))
from viz_trial import TrialShape, write_trial  # noqa: E402


@pytest.fixture(autouse=True)
def strict():
    rr.set_strict_mode(True)  # a logging error raises instead of warning
    yield


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return write_trial(tmp_path_factory.mktemp("bags") / "trial.bag")


@pytest.fixture(scope="module")
def saved(bag, tmp_path_factory):
    rr.set_strict_mode(True)
    recording = open_recording(bag)
    ticks = np.arange(recording.meta.start_ns, recording.meta.end_ns, 100_000_000)
    nap = np.where(ticks >= recording.meta.drop_ns + 200_000_000, 5.0, 0.5)
    nap[2] = 3.0  # one false alarm before the drop
    track = ScoreTrack("multimodal", ticks, nap, 1.0)
    path = tmp_path_factory.mktemp("rrd") / "trial.rrd"
    summary = save_trial(recording, path, scores=[track])
    return recording, path, summary, track


def chunks(path: Path, entity: str, static: bool = False) -> pa.Table:
    batches = [c.to_record_batch() for c in RrdReader(path).stream().filter(content=entity, is_static=static).to_chunks()]
    batches = [b for b in batches if b.schema.metadata[b"rerun:entity_path"].decode() == entity]
    assert batches, f"nothing logged at {entity}"
    return pa.concat_tables([pa.Table.from_batches([b]) for b in batches], promote_options="default")


def ros_ns(table: pa.Table) -> np.ndarray:
    return table.column(E.ROS_TIME).cast(pa.int64()).to_numpy()


def drop_s(table: pa.Table) -> np.ndarray:
    """Seconds from the drop (drop_time puts the drop at E.DROP_TIME_OFFSET_S)."""
    return (table.column(E.DROP_TIME).cast(pa.int64()).to_numpy() - E.DROP_TIME_OFFSET_NS) / 1e9


def test_entity_tree_and_rrd_verifies(saved):
    _, path, summary, _ = saved
    assert not summary.skipped
    logged = set(summary.rows)
    for entity in (E.HEAD_RGB, E.HEAD_DEPTH, E.HAND_CAMERA, E.FORCE, E.TORQUE, E.WEIGHT, E.GRIPPER_POSITION,
                   E.GRIPPER_EFFORT, E.GRIPPER_COMMAND, E.AUDIO, E.MFCC, E.MIC_LEVEL, E.LABEL_STATE, E.LABEL_DROP, E.EVENTS,
                   "/detector/multimodal/nap", "/detector/multimodal/threshold", "/detector/multimodal/alarm"):
        assert entity in logged, entity
    done = subprocess.run(["rerun", "rrd", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr


def test_wrench_rows_stamps_and_values_match_the_bag(saved):
    recording, path, _, _ = saved
    wrench = recording.wrench()
    force = chunks(path, E.FORCE)
    assert force.num_rows == len(wrench.stamps_ns) == 200
    order = np.argsort(ros_ns(force))
    np.testing.assert_array_equal(ros_ns(force)[order], wrench.stamps_ns)
    np.testing.assert_allclose(drop_s(force)[order], (wrench.stamps_ns - recording.meta.drop_ns) / 1e9)
    values = np.array(force.column("Scalars:scalars").to_pylist())[order]
    np.testing.assert_allclose(values, wrench.values[:, :3])
    weight = np.array(chunks(path, E.WEIGHT).column("Scalars:scalars").to_pylist())[:, 0]
    np.testing.assert_allclose(np.sort(weight), np.sort(wrench.weight_grams()))


def test_images_each_at_their_own_stamps_jpeg_passed_through(saved):
    """Every camera frame is one compressed blob at its own stamp, before the drop too; none is decoded pixels."""
    import cv2

    recording, path, _, _ = saved
    hand = chunks(path, E.HAND_CAMERA)
    frames = list(recording.images("hand_rgb"))
    drop = recording.meta.drop_ns
    assert len(frames) == 20 and frames[0].stamp_ns < drop <= frames[-1].stamp_ns
    assert "Image:buffer" not in hand.column_names and "DepthImage:buffer" not in hand.column_names
    blobs = [bytes(np.asarray(b[0] if isinstance(b[0], list) else b, np.uint8)) for b in hand.column("EncodedImage:blob").to_pylist()]
    order = np.argsort(ros_ns(hand))
    np.testing.assert_array_equal(ros_ns(hand)[order], [f.stamp_ns for f in frames])
    # the bag's JPEG bytes pass through, not re-encoded, on both sides of the drop
    assert [blobs[i] for i in order] == [f.jpeg for f in frames]
    assert (drop_s(hand) > -E.DROP_TIME_OFFSET_S).all() and (drop_s(hand) < 0).any()
    depth = chunks(path, E.HEAD_DEPTH)
    assert "DepthImage:buffer" not in depth.column_names and depth.num_rows == 20
    assert all(m == [1000.0] for m in depth.column("EncodedDepthImage:meter").to_pylist())
    assert set(sum(depth.column("EncodedDepthImage:media_type").to_pylist(), [])) == {"image/png"}
    np.testing.assert_array_equal(np.sort(ros_ns(depth)), recording.stamps("head_depth"))
    first_blob = depth.column("EncodedDepthImage:blob").to_pylist()[int(np.argmin(ros_ns(depth)))]
    first = cv2.imdecode(np.asarray(first_blob[0] if isinstance(first_blob[0], list) else first_blob, np.uint8), cv2.IMREAD_UNCHANGED)
    assert first.dtype == np.uint16 and first.flat[0] == 0 and first.flat[1] == 800  # NaN (no return) 0, millimetres
    rgb = chunks(path, E.HEAD_RGB)
    assert "Image:buffer" not in rgb.column_names and rgb.num_rows == len(recording.stamps("head_rgb"))
    np.testing.assert_array_equal(np.sort(ros_ns(rgb)), recording.stamps("head_rgb"))
    assert not set(recording.stamps("head_rgb")) & set(recording.stamps("hand_rgb"))  # distinct stamps per camera


def test_frames_over_1000_s_before_the_drop_are_decoded_then_cleared(bag, tmp_path):
    """Where drop_time would be negative (a trial over 1000 s before its drop) frames go as pixels, decoded from
    the bytes kept; from drop_time 0 on compressed, with the pixels cleared there."""
    import cv2

    from slipviz.viz.log import LogSummary, TrialClock, _log_images
    from slipviz.viz.rrdfile import saved_stream

    recording = open_recording(bag)
    frames = list(recording.images("hand_rgb"))  # the bag's JPEG camera
    clock = TrialClock(frames[5].stamp_ns)  # drop_time 0 at the sixth frame, as 1000 s before a late drop
    with saved_stream(tmp_path / "late.rrd", "late") as rec:
        _log_images(rec, recording, "hand_rgb", clock, LogSummary("late", None), batch=4)
    table = chunks(tmp_path / "late.rrd", E.HAND_CAMERA)
    stamps = ros_ns(table)
    pixels = table.column("Image:buffer").to_pylist()
    blobs = table.column("EncodedImage:blob").to_pylist()
    decoded = [i for i, b in enumerate(pixels) if b]
    assert sorted(stamps[decoded]) == [f.stamp_ns for f in frames[:5]]
    first = decoded[int(np.argmin(stamps[decoded]))]
    expected = cv2.imdecode(np.frombuffer(frames[0].jpeg, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(np.asarray(pixels[first], np.uint8).reshape(expected.shape), expected)
    assert sorted(stamps[[i for i, b in enumerate(blobs) if b]]) == [f.stamp_ns for f in frames[5:]]
    assert [stamps[i] for i, b in enumerate(pixels) if b is not None and len(b) == 0] == [frames[5].stamp_ns]


def test_cli_view_image_scale_shrinks_every_frame(bag, tmp_path):
    """`view --image-scale 0.5`: every frame half size, still compressed (JPEG / 16-bit PNG); out of range: one line."""
    import cv2

    from slipviz.cli import run

    recording = open_recording(bag)
    full = next(recording.images("hand_rgb")).image.shape[:2]
    assert run(["view", str(bag), "--save", str(tmp_path / "half.rrd"), "--image-scale", "0.5", "--no-audio"]) == 0
    for entity, blob in ((E.HAND_CAMERA, "EncodedImage:blob"), (E.HEAD_DEPTH, "EncodedDepthImage:blob")):
        table = chunks(tmp_path / "half.rrd", entity)
        assert not {"Image:buffer", "DepthImage:buffer"} & set(table.column_names)
        shapes = {cv2.imdecode(np.asarray(b[0] if isinstance(b[0], list) else b, np.uint8), cv2.IMREAD_UNCHANGED).shape[:2]
                  for b in table.column(blob).to_pylist()}
        assert shapes == {(round(full[0] / 2), round(full[1] / 2))}, (entity, shapes)
    assert run(["view", str(bag), "--save", str(tmp_path / "x.rrd"), "--image-scale", "0"]) == 2


def test_labels_scores_alarms_and_events(saved):
    recording, path, _, track = saved
    drop = recording.meta.drop_ns
    states = chunks(path, E.LABEL_STATE)
    order = np.argsort(ros_ns(states))
    assert [s[0] for s in np.array(states.column("StateChange:state").to_pylist(), dtype=object)[order]] == ["holding", "slip window", "after"]
    np.testing.assert_allclose(drop_s(states)[order][1:], [0.0, 0.5])
    nap = chunks(path, "/detector/multimodal/nap")
    assert nap.num_rows == len(track.stamps_ns)
    alarm = chunks(path, "/detector/multimodal/alarm")
    assert alarm.num_rows == int((track.nap > 1.0).sum())
    threshold = np.array(chunks(path, "/detector/multimodal/threshold").column("Scalars:scalars").to_pylist())
    assert np.all(threshold == 1.0)
    text = " | ".join(t[0] if isinstance(t, list) else t for t in chunks(path, E.EVENTS).column("TextLog:text").to_pylist())
    assert "drop at 1.200 s" in text and "gripper opened" in text
    first_after = track.stamps_ns[(track.stamps_ns >= drop) & (track.nap > 1.0)][0]
    assert f"alarm {(first_after - drop) / 1e6:.0f} ms after the drop" in text and "false alarm" in text


def test_mfcc_scrolls_newest_on_the_right():
    coefficients = np.tile(np.arange(13, dtype=np.float32), (5, 1)) + np.arange(5)[:, None]
    images = mfcc_history_images(coefficients, history=4)
    assert images.shape == (5, 13, 4, 3) and images.dtype == np.uint8
    assert np.all(images[0, :, :3] == 0) and images[0, :, 3].any()  # before the first tick: black
    assert np.array_equal(images[4, :, 2], images[3, :, 3])  # the image moved one column left


def test_label_override_moves_drop_time_and_exclusion(bag, tmp_path):
    recording = open_recording(bag)
    moved = recording.meta.drop_ns + 300_000_000
    summary = save_trial(recording, tmp_path / "a.rrd", label=TrialLabel(recording.meta.trial_id, drop_ns=moved))
    assert summary.drop_ns == moved
    force = chunks(tmp_path / "a.rrd", E.FORCE)
    np.testing.assert_allclose(np.sort(drop_s(force)), np.sort((recording.wrench().stamps_ns - moved) / 1e9))
    save_trial(recording, tmp_path / "b.rrd", label=TrialLabel(recording.meta.trial_id, excluded=True, reason="toy caught"),
               images=False, audio=False, mfcc=False)
    states = chunks(tmp_path / "b.rrd", E.LABEL_STATE).column("StateChange:state").to_pylist()
    assert states == [["excluded"]]
    text = str(chunks(tmp_path / "b.rrd", E.EVENTS).column("TextLog:text").to_pylist())
    assert "trial excluded: toy caught" in text
    assert not (tmp_path / "b.rrd").with_suffix(".tmp").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["a.rrd", "b.rrd"]


class BrokenAudio:
    """A real recording whose audio cannot be decoded: the rest must still be logged."""

    def __init__(self, recording):
        self._r = recording

    def __getattr__(self, name):
        return getattr(self._r, name)

    def audio(self):
        raise RecordingError(self._r.path, "audio cannot be decoded (test)", "check the audio_info format", "/audio/audio_stamped")


def test_broken_stream_is_skipped_with_a_warning(bag, tmp_path):
    recording = BrokenAudio(open_recording(bag))
    with pytest.warns(UserWarning, match="audio not logged"):
        summary = save_trial(recording, tmp_path / "c.rrd", images=False)
    assert len(summary.skipped) == 1 and E.AUDIO not in summary.rows and E.FORCE in summary.rows
    assert "\n" not in summary.skipped[0]


def test_view_cli_several_trials_into_a_folder_with_compare(tmp_path, capsys):
    bags = [write_trial(tmp_path / f"t{i}.bag", TrialShape(trial_id=f"cmp-{i}", drop_s=1.0 + 0.2 * i, duration_s=1.6)) for i in range(2)]
    code = run(["view", str(bags[0]), str(bags[1]), "--save", str(tmp_path / "out"), "--compare", "--no-images"])
    assert code == 0, capsys.readouterr().err
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["cmp-0.rrd", "cmp-1.rrd", "compare.rrd", "slipviz.rbl"]
    weight = [c for c in RrdReader(tmp_path / "out" / "compare.rrd").stream().filter(content="/compare/weight/**", is_static=False).to_chunks()]
    assert {c.to_record_batch().schema.metadata[b"rerun:entity_path"].decode() for c in weight} == {"/compare/weight/cmp-0", "/compare/weight/cmp-1"}
    # the colour key beside the plots (a legend covered them): each trial's colour, in the order drawn
    key = chunks(tmp_path / "out" / "compare.rrd", "/compare/key", static=True).column("TextDocument:text").to_pylist()[0]
    assert key == ["- **blue**: cmp-0\n- **orange**: cmp-1"] or key == "- **blue**: cmp-0\n- **orange**: cmp-1", key


def test_view_bad_input_is_one_line(tmp_path, bag, capsys):
    twin = tmp_path / "twin.bag"
    twin.write_bytes(bag.read_bytes())
    for argv, needle in [
        (["view", str(tmp_path / "missing.bag"), "--save", str(tmp_path / "x.rrd")], "does not exist"),
        (["view", str(bag), str(twin), "--save", str(tmp_path / "x.rrd")], "do not fit one .rrd"),
        (["view", str(bag)], "choose exactly one output"),
        (["view", str(bag), "--save", str(tmp_path / "y.rrd"), "--model", str(tmp_path / "none.safetensors")], ""),
    ]:
        code = run(argv)
        errors = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(errors) == 1 and errors[0].startswith("error:") and needle in errors[0], (argv, errors)


def test_view_with_a_real_model_adds_nap_lanes(bag, tmp_path):
    from slipviz.features.extract import extract_trial
    from slipviz.model.pipeline import SlipDetector

    trial = extract_trial(open_recording(bag))
    feats = {"ft": trial.arrays["weight"], "mic": trial.arrays["mic"]}
    model = SlipDetector(modalities=("ft", "mic"), bottleneck=8, max_epochs=2, patience=2).fit(feats, feats)
    model.save(tmp_path / "ftmic.slipviz")
    result = view([bag], [tmp_path / "ftmic.slipviz"], save=tmp_path / "m.rrd", images=False)
    nap = chunks(tmp_path / "m.rrd", "/detector/ftmic/nap")
    assert nap.num_rows == len(trial.ticks_ns)  # the whole trial, not cropped at drop + 0.5 s
    assert result.summaries[0].rows["/detector/ftmic/threshold"] == nap.num_rows


def test_blueprint_is_one_declaration_with_cursor_window():
    bp = review_blueprint()
    assert isinstance(bp, rr.blueprint.Blueprint)


@pytest.mark.timeout(120)
def test_serve_web_serves_the_web_viewer_page_and_stops_on_ctrl_c(saved, tmp_path):
    """`view --serve-web` prints a browser URL whose page is Rerun's web viewer; SIGINT ends it with exit 0."""
    import os
    import signal
    import subprocess
    import sys
    import time
    import urllib.request

    recording, _, _, _ = saved
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "slipviz", "view", str(recording.path), "--serve-web", "--no-images"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line, deadline = "", time.monotonic() + 90
        while "web viewer: open" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
        assert "web viewer: open http://localhost:9090/?url=rerun%2Bhttp" in line, (line, proc.stderr.read() if proc.poll() is not None else "")
        page = urllib.request.urlopen("http://127.0.0.1:9090/", timeout=10).read()
        assert b"<html" in page.lower() and b"rerun" in page.lower()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_every_trial_has_a_title_card_with_the_verdict(saved):
    recording, path, _, _ = saved
    card = chunks(path, E.TRIAL, static=True)
    text = str(card.column("TextDocument:text").to_pylist())
    assert recording.meta.trial_id in text and "drop at" in text and "multimodal:" in text
    assert ("detected" in text or "missed" in text) and "false alarm" in text


def test_depth_and_mfcc_are_drawn_on_a_stated_colour_scale(saved):
    """Depth on one fixed range and colour map (so a colour is one distance in every frame), a colour bar beside
    depth and under the MFCC image, the scales' ends in the view titles, the score panels' y units in theirs."""
    from slipviz.viz import blueprint as B
    from slipviz.viz.log import COLOUR_BAR_STEPS, DEPTH_COLORMAP, DEPTH_RANGE_M, _colormap

    _, path, _, _ = saved
    depth = chunks(path, E.HEAD_DEPTH)
    ranges = {tuple(r[0]) for r in depth.column("EncodedDepthImage:depth_range").to_pylist() if r}
    meters = {m[0] for m in depth.column("EncodedDepthImage:meter").to_pylist() if m}
    assert meters == {1000.0} and ranges == {(DEPTH_RANGE_M[0] * 1000, DEPTH_RANGE_M[1] * 1000)}  # in its millimetres
    assert len([c for c in depth.column("EncodedDepthImage:colormap").to_pylist() if c]) == len(depth)
    ramp = _colormap(np.linspace(0, 1, COLOUR_BAR_STEPS))
    for entity in (f"{E.HEAD_DEPTH}/scale", E.MFCC_SCALE):
        bar = chunks(path, entity, static=True)
        colours = np.array(bar.column("Points2D:colors").to_pylist()[0], np.uint32)
        assert len(colours) == COLOUR_BAR_STEPS
        assert [((c >> 24) & 255, (c >> 16) & 255, (c >> 8) & 255) for c in colours] == [tuple(map(int, r)) for r in ramp]
    assert DEPTH_COLORMAP == "Viridis"  # the ramp the bars are drawn with
    assert B.DEPTH_TITLE == "head depth 0.4-3.5 m" and "min-max" in B.MFCC_TITLE
    assert "[no unit]" in B.nap_title(["multimodal"]) and "[-log p]" in B.nap_title(["late"], fused=True)


def test_the_trial_card_says_each_verdict_before_the_trial_id():
    """At 1366x768 a long trial id ran the verdict off the panel: the short verdicts come first, on their own line."""
    from types import SimpleNamespace

    from slipviz.viz.log import ScoreTrack, trial_card

    long_id = "plastic_bottle-rotation-disturbance-000-s2021-" + "x" * 60
    meta = SimpleNamespace(trial_id=long_id, object="plastic_bottle", pattern="rotation", condition="disturbance", start_ns=0)
    stamps = np.arange(50) * 100_000_000
    early = np.zeros(50)
    early[10] = 5.0  # over the threshold 1 s in: a false alarm; nothing at the drop (3 s): missed
    late = np.zeros(50)
    late[31] = 5.0  # 100 ms after the drop
    tracks = [ScoreTrack("multimodal", stamps, early, 1.0, role="train"), ScoreTrack("ft", stamps, late, 1.0, role="test")]
    card = trial_card(SimpleNamespace(meta=meta), 3_000_000_000, "gripper_command", None, tracks)
    first, rest = card.split("\n\n", 1)
    assert first == "**multimodal: MISSED, 1 false alarm · TRAINED ON THIS TRIAL | ft: detected +100 ms**", first
    assert long_id not in first and rest.startswith(f"**{long_id}**")
    one = trial_card(SimpleNamespace(meta=meta), 3_000_000_000, "gripper_command", None, tracks[1:])
    assert one.startswith("**detected +100 ms**\n\n")  # one model: no name needed


def test_open_names_a_mistyped_trial_and_refuses_without_display(saved, tmp_path, capsys, monkeypatch):
    _, path, _, _ = saved
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    cases = [
        (["open", str(tmp_path / "missing.rrd")], "no such file"),
        (["open", str(path), "--trial", "viztest-001"], "did you mean 'viztest-0001'"),
        (["open", str(path)], "no display here"),
        # a typo in the size: said as itself, before the display (it was hidden behind "no display", or with one,
        # "transport error; check the path ... free space" after the viewer failed to start)
        (["open", str(path), "--memory-limit", "4XB"], "--memory-limit '4XB' is not a size"),
        (["open", str(path), "--memory-limit", "150%"], "at most 100%"),
    ]
    for args, expected in cases:
        assert run(args) == 2, args
        err = capsys.readouterr().err
        assert expected in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err, (args, err)


def _views(container):
    import rerun.blueprint as rrb

    for part in container.contents:
        if isinstance(part, rrb.Container):
            yield from _views(part)
        else:
            yield part


@pytest.mark.parametrize("models, members", [(["multimodal"], []), (["multimodal", "ft"], []), (["late"], [["early", "ft", "mic"]]),
                                            (["multimodal", "hybrid"], [[], ["early", "ft", "hand_rgb", "head_depth", "mic", "learned"]])])
def test_blueprint_gives_every_time_view_one_cursor_window_and_no_covering_legend(models, members):
    """The label lanes showed the whole trial under plots showing 4 s; legends covered a third of each plot (a
    hybrid's six member names its whole panel at 1366x768): no legend anywhere, a fused model's members get a
    panel of their own whose title is their colour key."""
    import rerun.blueprint as rrb

    from slipviz.viz.log import MEMBER_COLOR_NAMES

    views = list(_views(review_blueprint(models=models, members=members).root_container))
    plots = [v for v in views if isinstance(v, rrb.TimeSeriesView)]
    lanes = [v for v in views if isinstance(v, rrb.StateTimelineView)]
    fused = [m for m, names in zip(models, members) if names]
    assert len(plots) == 5 + len(models) + len(fused) and len(lanes) == 1  # one score panel per model, one per members
    axes = {repr(v.properties["TimeAxis"]) for v in plots + lanes}
    assert axes == {"rr.TimeAxis(\n  view_range=[{'end': 1000000000, 'start': -3000000000}]\n)"}  # -3 s .. +1 s of the cursor
    for view in plots:
        shown = repr(view.properties["PlotLegend"])
        assert "visible=[False]" in shown, (view.name, shown)
    for model, names in zip(models, members):
        if not names:
            continue
        origin = f"{E.DETECTOR}/{E.safe_name(model)}"
        score = next(v for v in plots if str(v.origin) == origin)
        assert "- $origin/members/**" in repr(score.contents) and "[-log p]" in str(score.name)  # members not over it
        panel = next(v for v in plots if str(v.origin) == f"{origin}/members")
        for j, name in enumerate(names):
            assert f"{name} {MEMBER_COLOR_NAMES[j]}" in str(panel.name), panel.name


def test_a_camera_gap_shows_a_stale_marker_until_the_next_frame(tmp_path):
    """A stale camera frame (gaps up to 1.2 s in the demo) looked like a live one: while the newest frame is older
    than the detector's tolerance (150 ms) a red frame and its age are drawn on the camera; the next frame clears
    them. A camera without gaps gets none."""
    from viz_trial import T0_NS, TrialShape, write_trial

    from slipviz.recordings.source import open_recording
    from slipviz.viz.log import STALE_AFTER_NS
    from slipviz.viz.view import save_trial

    bag = write_trial(tmp_path / "gap.bag", TrialShape(duration_s=3.0, drop_s=2.0, head_rgb_gap_s=(1.0, 1.8)))
    recording = open_recording(bag)
    save_trial(recording, tmp_path / "gap.rrd")
    frames = np.array([f.stamp_ns for f in recording.images("head_rgb", pixels=False)])
    last, following = frames[frames < T0_NS + 1_000_000_000].max(), frames[frames >= T0_NS + 1_800_000_000].min()
    box = chunks(tmp_path / "gap.rrd", f"{E.HEAD_RGB}/stale")
    drawn = ros_ns(box)[np.array([v is not None for v in box.column("Boxes2D:half_sizes").to_pylist()])]
    assert drawn.min() == last + STALE_AFTER_NS and drawn.max() < following and len(drawn) >= 6
    labels = chunks(tmp_path / "gap.rrd", f"{E.HEAD_RGB}/stale/age").column("Points2D:labels").to_pylist()
    ages = [float(text[0].split()[2]) for text in labels if text]
    assert ages == sorted(ages) and ages[0] == pytest.approx(0.15, abs=0.051) and ages[-1] >= 0.6
    cleared = ros_ns(box)[np.array([v is None for v in box.column("Boxes2D:half_sizes").to_pylist()])]
    assert following in cleared  # gone with the next frame
    with pytest.raises(AssertionError, match="nothing logged"):
        chunks(tmp_path / "gap.rrd", f"{E.HAND_CAMERA}/stale")


def test_the_online_viewer_marks_a_stale_camera_as_the_saved_review_does(tmp_path):
    """`replay` / `live` log the same stale marks tick by tick: set while the head RGB is silent, cleared by its
    next frame; the continuous hand camera gets none."""
    from viz_trial import T0_NS, TrialShape, write_trial

    from slipviz.features.dataset import assemble, load_trials
    from slipviz.model.pipeline import SlipDetector
    from slipviz.online import replay_recording
    from slipviz.recordings.source import open_recording
    from slipviz.viz.live import LiveRerunSink
    from slipviz.viz.log import STALE_AFTER_NS
    from slipviz.viz.output import RerunOutput

    bag = write_trial(tmp_path / "gap.bag", TrialShape(duration_s=3.0, drop_s=2.0, head_rgb_gap_s=(1.0, 1.8)))
    table = assemble(load_trials([bag]))
    model = SlipDetector(bottleneck=8, max_epochs=1, patience=1).fit(table.features, table.features)
    replay_recording(bag, model, speed=None, sink=LiveRerunSink(RerunOutput("file", path=tmp_path / "live.rrd")))
    frames = np.array([f.stamp_ns for f in open_recording(bag).images("head_rgb", pixels=False)])
    last, following = frames[frames < T0_NS + 1_000_000_000].max(), frames[frames >= T0_NS + 1_800_000_000].min()
    box = chunks(tmp_path / "live.rrd", f"{E.HEAD_RGB}/stale")
    shown = np.array([v is not None for v in box.column("Boxes2D:half_sizes").to_pylist()])
    drawn, cleared = ros_ns(box)[shown], ros_ns(box)[~shown]
    assert len(drawn) >= 5 and drawn.min() >= last + STALE_AFTER_NS and drawn.max() < following
    assert following in cleared
    with pytest.raises(AssertionError, match="nothing logged"):
        chunks(tmp_path / "live.rrd", f"{E.HAND_CAMERA}/stale")
