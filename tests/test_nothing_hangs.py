"""Issue 26 item 2: nothing waits on a viewer for ever.

A dead address, a viewer that dies as it starts (a DISPLAY with no X server), a viewer killed mid-stream and an
address that accepts and never answers each end the command with one line within seconds; Ctrl-C ends it too.
Every case runs a real `rerun` viewer process or a real socket.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import write_bags
from slipviz.viz import output as O
from slipviz.viz.output import OutputError, RerunOutput
from slipviz.viz.viewer import headless_env, vulkan_available

ROOT = Path(__file__).resolve().parents[1]
AVAILABLE, WHY = vulkan_available()
RERUN = O.rerun_executable()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SilentListener:
    """A port that accepts connections and never says a word (a wrong service, a wedged viewer)."""

    def __init__(self):
        self.sock = socket.socket()
        self.sock.bind(("127.0.0.1", 0))
        self.sock.listen(16)
        self.port = self.sock.getsockname()[1]
        self.accepted: list[socket.socket] = []
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                self.accepted.append(self.sock.accept()[0])
            except OSError:
                return

    def close(self) -> None:
        self.sock.close()
        for conn in self.accepted:
            conn.close()


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return write_bags(tmp_path_factory.mktemp("hangs"), 1, ["book"], seed=3)[0]


@pytest.fixture(scope="module")
def model(bag, tmp_path_factory) -> Path:
    from slipviz.features.dataset import assemble, load_trials
    from slipviz.model import SlipDetector

    table = assemble(load_trials([bag]))
    path = tmp_path_factory.mktemp("hangs-model") / "model.slipviz"
    SlipDetector(bottleneck=8, max_epochs=1, patience=1).fit(table.features, table.features).save(path)
    return path


def _one_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


@pytest.mark.timeout(60)
@pytest.mark.parametrize("command", ["view", "replay"])
def test_connect_to_an_address_nobody_listens_on_is_one_line_at_once(command, bag, model, capsys):
    from slipviz.cli import run

    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    extra = ["--model", str(model), "--as-fast-as-possible"] if command == "replay" else []
    started = time.monotonic()
    code = run([command, str(bag), *extra, "--connect", url])
    elapsed = time.monotonic() - started
    line = _one_error_line(capsys.readouterr().err)
    assert code == 2
    assert url in line and "connection refused" in line and "--save" in line, line  # what, where, what to do
    assert elapsed < 5.0, elapsed  # it used to wait in the stream's flush and close for ~20 s


@pytest.mark.timeout(60)
def test_label_review_connect_to_nobody_offers_only_what_review_has(bag, tmp_path, capsys):
    """`label review` has no --spawn or --save: the line said to use them."""
    from slipviz.cli import run

    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    code = run(["label", "review", str(bag), "--store", str(tmp_path / "labels.toml"), "--connect", url])
    line = _one_error_line(capsys.readouterr().err)
    assert code == 2 and "connection refused" in line and line.endswith("or leave --connect out"), line
    assert "--spawn" not in line and "--save" not in line


@pytest.mark.viewer
@pytest.mark.timeout(60)
@pytest.mark.skipif(RERUN is None, reason="the rerun viewer binary is not installed")
@pytest.mark.parametrize("command", ["view", "replay"])
def test_spawn_on_a_display_without_an_x_server_stops_with_the_viewers_reason(command, bag, monkeypatch, tmp_path):
    from slipviz.viz.live import LiveRerunSink
    from slipviz.viz.view import plan_view

    display = next(f":{n}" for n in range(99, 200) if not Path(f"/tmp/.X11-unix/X{n}").exists())
    monkeypatch.setenv("DISPLAY", display)  # set, with nothing behind it
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    os.chmod(tmp_path, 0o700)
    port = _free_port()
    started = time.monotonic()
    with pytest.raises(OutputError) as caught:
        if command == "view":
            plan_view([bag], spawn=True, port=port)
        else:  # replay's live sink starts its viewer before the first message
            LiveRerunSink(RerunOutput.choose(spawn=True, port=port, allowed=LiveRerunSink.OUTPUTS))
    elapsed = time.monotonic() - started
    message = str(caught.value)
    assert "\n" not in message
    assert message.startswith("--spawn: the viewer exited"), message
    assert "X server" in message and f"DISPLAY={display}" in message and "--save OUT" in message, message
    assert O._SPAWNED[port].process.poll() is not None  # the real viewer process really died
    assert elapsed < 15.0, elapsed  # (the viewer's start, ~1 s here, then the recordings' plan)


@pytest.fixture
def headless_viewer():
    if not AVAILABLE:
        pytest.skip(f"headless viewer unavailable: {WHY}")
    headless_env()
    from rerun.experimental import ViewerClient

    from slipviz.viz.viewer import viewer_temp_dir

    with viewer_temp_dir():  # as the library spawns it: its rerun-data folder goes when the run ends
        client = ViewerClient.spawn(headless=True, port=_free_port(), hide_welcome_screen=True)
    yield client
    import warnings

    with warnings.catch_warnings():  # a test that quit it already
        warnings.simplefilter("ignore")
        client.quit()


@pytest.mark.viewer
@pytest.mark.timeout(90)
def test_view_connect_streams_into_a_real_viewer_then_returns(headless_viewer, bag, capsys):
    from slipviz.cli import run
    from slipviz.recordings.source import open_recording

    trial_id = open_recording(bag).meta.trial_id
    assert run(["view", str(bag), "--connect", headless_viewer.url, "--no-images"]) == 0, capsys.readouterr().err
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        if any(r.store_id.endswith(f":{trial_id}") for r in headless_viewer.get_state().recordings):
            break
        time.sleep(0.2)
    else:
        pytest.fail(f"the viewer never got trial {trial_id}")


@pytest.mark.viewer
@pytest.mark.timeout(60)
def test_a_viewer_killed_mid_stream_is_one_line_within_seconds(headless_viewer):
    import numpy as np
    import rerun as rr

    from slipviz.viz.rrdfile import new_stream

    output = RerunOutput.choose(connect=headless_viewer.url)
    rec = new_stream("killed-mid-stream")
    output.attach(rec, None)
    rec.log("x", rr.Scalars([1.0]))
    headless_viewer.quit()  # the viewer goes away while the trial is being logged
    deadline = time.monotonic() + 10
    while O.refusal(*O.viewer_address(headless_viewer.url), 0.2) is None and time.monotonic() < deadline:
        time.sleep(0.1)
    for i in range(200):
        rec.log("image", rr.Image(np.full((64, 64, 3), i % 255, np.uint8)))
    started = time.monotonic()
    with pytest.raises(OutputError) as caught:
        output.finish(rec)
    assert time.monotonic() - started < O.FINISH_TIMEOUT_S + 2.0
    message = str(caught.value)
    assert "\n" not in message and message.startswith(f"--connect {headless_viewer.url}: ") and "--save OUT" in message


_SILENT_SCRIPT = """
import sys, time
from slipviz.viz import output as O
O.VIEWER_TIMEOUT_S = O.FINISH_TIMEOUT_S = 1.0
from slipviz.viz.output import OutputError, RerunOutput
from slipviz.viz.rrdfile import new_stream
import rerun as rr
output = RerunOutput.choose(connect=sys.argv[1])
rec = new_stream("silent")
started = time.monotonic()
try:
    output.attach(rec, None)
    rec.log("x", rr.Scalars([1.0]))
    output.finish(rec)
except OutputError as exc:
    print(f"{time.monotonic() - started:.2f} {exc}")
"""


@pytest.mark.timeout(60)
def test_an_address_that_accepts_and_never_answers_is_given_up():
    listener = SilentListener()
    try:
        url = f"rerun+http://127.0.0.1:{listener.port}/proxy"
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        started = time.monotonic()
        done = subprocess.run([sys.executable, "-c", _SILENT_SCRIPT, url], env=env, capture_output=True, text=True,
                              timeout=40)
        wall = time.monotonic() - started
    finally:
        listener.close()
    assert done.returncode == 0, done.stderr
    seconds, message = done.stdout.strip().split(" ", 1)
    assert message.startswith(f"--connect {url}: no answer within 1 s;"), message
    assert float(seconds) < 3.0, seconds  # rerun alone waits in connect / disconnect for ever here
    assert wall < 30.0, wall  # and the process exits: rerun's exit hook does not wait on the abandoned stream


@pytest.mark.timeout(90)
def test_ctrl_c_ends_a_view_waiting_on_a_silent_viewer(bag):
    listener = SilentListener()
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    url = f"rerun+http://127.0.0.1:{listener.port}/proxy"
    proc = subprocess.Popen([sys.executable, "-m", "slipviz", "view", str(bag), "--connect", url, "--no-images"],
                            env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while len(listener.accepted) < 2 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)  # 1: the address check before any work, 2: the trial's stream
        assert proc.poll() is None and len(listener.accepted) >= 2, "the view never streamed to the listener"
        time.sleep(0.3)  # inside rerun's connect, which waits on the silent peer
        proc.send_signal(signal.SIGINT)
        started = time.monotonic()
        try:
            proc.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail("Ctrl-C did not end the command within 3 s")
        err = proc.stderr.read()
        assert time.monotonic() - started < 3.0
        assert proc.returncode == 130, err
        assert "Traceback" not in err and "interrupted (Ctrl-C)" in err, err
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()


@pytest.mark.timeout(90)
def test_serve_web_on_a_port_in_use_is_one_line_not_a_traceback_later(bag, model, capsys, tmp_path):
    """`live --serve-web` with a viewer already on the gRPC port: Rerun logged an error, served nothing, and the
    session ended in a traceback (RuntimeError: gRPC server thread shut down). Now `view` and `live` refuse at once."""
    from slipviz.cli import run

    busy = socket.socket()
    busy.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        busy.bind(("127.0.0.1", O.GRPC_PORT))
    except OSError:
        busy.close()
        busy = None  # someone else holds it already: the same situation
    else:
        busy.listen(1)
    try:
        assert run(["view", str(bag), "--serve-web", "--no-images"]) == 2
        line = _one_error_line(capsys.readouterr().err)
        assert f"port {O.GRPC_PORT} on 127.0.0.1 is in use" in line and "--connect" in line, line
        assert run(["live", f"ws://127.0.0.1:{_free_port()}", "--model", str(model), "--serve-web",
                    "--give-up-after", "0.5"]) == 2
        line = _one_error_line(capsys.readouterr().err)
        assert f"port {O.GRPC_PORT} on 127.0.0.1 is in use" in line, line
    finally:
        if busy is not None:
            busy.close()
