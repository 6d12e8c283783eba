"""The labelling loop against a REAL headless Rerun viewer (lavapipe), and without one."""

from __future__ import annotations

import io
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from slipviz.cli import run
from slipviz.labels.store import LabelStore
from slipviz.recordings.source import open_recording
from slipviz.viz import entities as E
from slipviz.viz.review import ScriptedKeys, TerminalKeys, review
from slipviz.viz.viewer import headless_env, vulkan_available

sys.path.insert(0, str(Path(__file__).parent))
from viz_trial import TrialShape, write_trial  # noqa: E402

AVAILABLE, WHY = vulkan_available()
FRAME_NS = 100_000_000


@pytest.fixture(autouse=True)
def strict():
    rr.set_strict_mode(True)
    yield


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    root = tmp_path_factory.mktemp("review")
    small = dict(width=16, height=12, duration_s=2.0)
    return [write_trial(root / "a.bag", TrialShape(trial_id="review-a", **small)),
            write_trial(root / "b.bag", TrialShape(trial_id="review-b", drop_s=1.0, **small))]


def _metas(bags):
    return [open_recording(b).meta for b in bags]


def _wait(client, predicate, what: str, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        state = client.get_state()
        if predicate(state):
            return state
        time.sleep(0.05)
    raise AssertionError(f"viewer never reached: {what}")


def _recording(state, trial_id):
    return next((r for r in state.recordings if r.store_id.endswith(":" + trial_id)), None)


@pytest.mark.viewer
@pytest.mark.timeout(90)
@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_review_loop_in_a_real_headless_viewer(bags, tmp_path):
    a, b = _metas(bags)
    store = LabelStore(tmp_path / "labels.toml", user="tester")
    headless_env()
    from rerun.experimental import ViewerClient

    from slipviz.viz.viewer import viewer_temp_dir

    with viewer_temp_dir():  # as the library spawns it: its rerun-data folder goes when the run ends
        client = ViewerClient.spawn(headless=True, port=9893, hide_welcome_screen=True)
    seen = {}

    def keys():
        # trial a: scrub to 1.5 s on ros_time, drop there
        target_a = a.start_ns + 1_500_000_000
        client.set_time(E.ROS_TIME, timestamp=np.datetime64(target_a, "ns"), play_state="paused")
        _wait(client, lambda s: _recording(s, a.trial_id).current_time == target_a, "cursor on trial a")
        yield "d"
        yield "n"
        state = _wait(client, lambda s: s.active_recording and s.active_recording.endswith(b.trial_id), "trial b active")
        seen["b parked at"] = _recording(state, b.trial_id).current_time
        # trial b: the cursor on drop_time, 0.25 s after the logged drop
        client.set_time(E.DROP_TIME, duration=0.25 + E.DROP_TIME_OFFSET_S, play_state="paused")  # the drop sits at 1000 s
        _wait(client, lambda s: _recording(s, b.trial_id).current_timeline == E.DROP_TIME
              and _recording(s, b.trial_id).current_time == 250_000_000 + E.DROP_TIME_OFFSET_NS, "cursor on trial b drop_time")
        yield "d"
        yield "x"
        yield "toy caught in the gripper"
        seen["excluded"] = store.get(b.trial_id).excluded
        yield "u"
        yield "p"
        state = _wait(client, lambda s: s.active_recording and s.active_recording.endswith(a.trial_id), "trial a active again")
        seen["a lanes"] = "/labels/state" in str(client.get_recording_schema(_recording(state, a.trial_id).store_id,
                                                                             entity_path="/labels", paths_only=True))
        yield "q"
        yield "d"  # never read: q ended the loop

    lines: list[str] = []
    try:
        started = time.monotonic()
        result = review(bags, store, key_source=keys(), viewer=client, images=False, audio=False, say=lines.append)
        elapsed = time.monotonic() - started
    finally:
        client.quit()
    label_a, label_b = store.get(a.trial_id), store.get(b.trial_id)
    assert abs(label_a.drop_ns - (a.start_ns + 1_500_000_000)) <= FRAME_NS and label_a.source == "manual"
    assert label_a.drop_ns == a.start_ns + 1_500_000_000  # read straight off the cursor
    assert label_b.drop_ns == b.drop_ns + 250_000_000  # drop_time converted with the logged reference
    assert seen["b parked at"] == b.drop_ns  # each trial opens with the cursor on its drop
    assert seen["excluded"] is True and label_b.excluded is False  # x stored, u took it back
    assert [c.op for c in store.history(b.trial_id)] == ["set_drop", "exclude", "undo"]
    assert seen["a lanes"]
    assert [x.key for x in result.actions] == ["d", "d", "x", "u"], lines
    assert not any(line.startswith("error") for line in lines), lines
    assert elapsed < 30


def test_review_without_viewer_asks_for_seconds(bags, tmp_path):
    a, _ = _metas(bags)
    store = LabelStore(tmp_path / "labels.toml")
    lines: list[str] = []
    keys = ["d", "abc", "d", "1.25", "x", "", "x", "bad grasp", "u", "n", "n", "q"]
    result = review(bags, store, key_source=ScriptedKeys(keys), viewer=None, say=lines.append)
    record = store.get(a.trial_id)
    assert record.drop_ns == a.start_ns + 1_250_000_000 and not record.excluded  # exclusion undone
    assert any("is not a number" in line for line in lines)
    assert any("not excluded: no reason given" in line for line in lines)
    assert any(line.startswith("no next trial") for line in lines)
    assert result.viewer == "no viewer"


def test_terminal_keys_read_lines_from_a_pipe():
    keys = TerminalKeys(io.StringIO("d\n  toy caught \n"), echo=io.StringIO())
    assert keys.key("> ") == "d" and keys.line("reason: ") == "toy caught" and keys.key("> ") is None


def test_label_review_cli_no_viewer_from_stdin(bags, tmp_path, monkeypatch, capsys):
    a, _ = _metas(bags)
    store = tmp_path / "labels.toml"
    monkeypatch.setattr(sys, "stdin", io.StringIO("d\n0.9\nq\n"))
    assert run(["label", "review", str(bags[0]), "--store", str(store), "--no-viewer"]) == 0
    assert LabelStore(store).get(a.trial_id).drop_ns == a.start_ns + 900_000_000
    capsys.readouterr()
    assert run(["label", "review", str(tmp_path / "missing.bag"), "--store", str(store), "--no-viewer"]) == 2
    errors = capsys.readouterr().err.strip().splitlines()
    assert len(errors) == 1 and errors[-1].startswith("error:")


def test_label_review_without_a_viewer_says_how_to_type_a_time(bags, tmp_path, monkeypatch, capsys):
    """Typed straight in, 4.95 read as the key '4' (a new user's sweep): now it says to press d first; and a
    review that changed nothing gives no undo hint (undo would revert the command before)."""
    store = tmp_path / "labels.toml"
    monkeypatch.setattr(sys, "stdin", io.StringIO("4.95\nq\n"))
    assert run(["label", "review", str(bags[0]), "--store", str(store), "--no-viewer"]) == 0
    captured = capsys.readouterr()
    assert "press d first, then type the drop time" in captured.err and "unknown key" not in captured.err
    assert "drop at cursor" not in captured.err  # there is no cursor without a viewer
    assert "0 change(s) in this review" in captured.out and "undo" not in captured.out


def test_terminal_keys_single_keypress_from_a_tty():
    import os
    import pty

    master, slave = pty.openpty()
    with os.fdopen(slave, "r", buffering=1) as tty_in:
        keys = TerminalKeys(tty_in, echo=io.StringIO())
        os.write(master, b"x")  # no Enter: cbreak mode hands over the one key
        assert keys.key("> ") == "x"
        os.write(master, b"caught in the gripper\n")
        assert keys.line("reason: ") == "caught in the gripper"
    os.close(master)


def test_no_viewer_control_says_so_in_one_line_and_falls_back(bags, tmp_path, monkeypatch):
    a, _ = _metas(bags)
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    lines: list[str] = []
    result = review(bags[:1], tmp_path / "l.toml", key_source=["d", "0.5", "q"], viewer="spawn", say=lines.append)
    assert lines[0].startswith("no viewer control (") and "seconds from the start" in lines[0]
    assert result.viewer == "no viewer"
    assert LabelStore(tmp_path / "l.toml").get(a.trial_id).drop_ns == a.start_ns + 500_000_000
    from slipviz.viz.review import ReviewError

    with pytest.raises(ReviewError, match="not a rerun\\+http"):
        review(bags[:1], tmp_path / "l.toml", key_source=["q"], viewer="http://localhost:1")


def test_the_viewers_private_folders_go_when_the_process_exits(tmp_path):
    """The private XDG_RUNTIME_DIR and the window-size wrapper live in temporary folders: none is left behind."""
    import os
    import subprocess

    env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"} | {"TMPDIR": str(tmp_path)}
    code = ("from slipviz.viz.viewer import _size_wrapper, headless_env\n"
            "import os\n"
            "made = [headless_env(), os.path.dirname(_size_wrapper('/bin/true', 640, 480))]\n"
            "assert _size_wrapper('/bin/true', 640, 480) == os.path.join(made[1], 'rerun')  # one per size\n"
            "assert all(os.path.isdir(p) for p in made)\n"
            "print(*made)\n")
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr
    made = done.stdout.split()
    assert len(made) == 2 and all(Path(p).parent == tmp_path for p in made)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not AVAILABLE, reason=f"headless viewer unavailable: {WHY}")
def test_a_headless_viewer_leaves_no_temporary_folder_behind(tmp_path):
    """The viewer makes a rerun-data-PID folder in TMPDIR and keeps it on quit: a headless one gets a private TMPDIR."""
    import os
    import subprocess

    code = ("import rerun as rr, sys\n"
            "from slipviz.viz.viewer import _loaded_viewer\n"
            "rr.init('leftovers'); rr.save(sys.argv[1]); rr.log('a', rr.Scalars(1.0)); rr.disconnect()\n"
            "_loaded_viewer([sys.argv[1]], None, 30).quit()\n")
    work = tmp_path / "work"
    temp = tmp_path / "temp"
    work.mkdir()
    temp.mkdir()
    env = {k: v for k, v in os.environ.items() if k != "XDG_RUNTIME_DIR"} | {"TMPDIR": str(temp)}
    done = subprocess.run([sys.executable, "-c", code, str(work / "one.rrd")], env=env, capture_output=True,
                          text=True, timeout=180, cwd=Path(__file__).resolve().parents[1])
    assert done.returncode == 0, done.stderr[-2000:]
    assert list(temp.iterdir()) == []
