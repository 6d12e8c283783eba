"""`slipviz live` against a real Foxglove WebSocket server process (`slipviz serve`, the Foxglove SDK's server) on localhost."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from slipviz.features.dataset import assemble, load_trials
from slipviz.model.pipeline import SlipDetector
from slipviz.online import replay_recording
from slipviz.online.live import LiveSession
from slipviz.recordings.bag import BagRecording, open_reader
from slipviz.recordings.profile import HSR_TOPICS
from slipviz.recordings.synth.generate import plan_trials, write_trial
from slipviz.recordings.synth.writer import AtomicBag
from conftest import TINY_PARAMS

pytestmark = pytest.mark.usefixtures("one_torch_thread")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("live_bags")
    spec = plan_trials(1, objects=["book"], seed=21, params=TINY_PARAMS)[0]
    return {fmt: out / write_trial(spec, out, fmt).path for fmt in ("ros2-mcap", "ros1")}


@pytest.fixture(scope="module")
def model(bags) -> SlipDetector:
    table = assemble(load_trials([bags["ros2-mcap"]]))
    return SlipDetector(bottleneck=8, max_epochs=2, patience=2).fit(table.features, table.features)


@pytest.fixture(scope="module")
def model_file(model, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("live_model") / "m.slipviz"
    model.save(path)
    return path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env() -> dict:
    return {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def start_server(bag: Path, port: int, *options: str) -> subprocess.Popen:
    """`slipviz serve` in its own process; returns once it listens."""
    proc = subprocess.Popen([sys.executable, "-m", "slipviz", "serve", str(bag), "--port", str(port), *options],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    line = proc.stdout.readline()
    assert "serving at ws://127.0.0.1:" in line, line + proc.stderr.read()
    return proc


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
    proc.wait(timeout=10)


def run_live(url: str, model, *, record: Path | None = None, lines: list | None = None, **options):
    said = lines if lines is not None else []
    session = LiveSession(url, model, record=record, say=said.append, give_up_s=options.pop("give_up_s", 1.5), **options)
    return session.run(), said


def serve_and_listen(bag: Path, model, *server_options: str, **live_options):
    """`slipviz serve BAG` in its own process (at 2x unless told), `live` on it until the server is gone."""
    port = free_port()
    server = start_server(bag, port, *(server_options or ("--speed", "2")))
    try:
        return run_live(f"ws://127.0.0.1:{port}", model, **live_options)
    finally:
        stop(server)


def ticks(replay) -> list[tuple]:
    return [(t.stamp_ns, t.score, t.alarm) for t in replay.ticks]


@pytest.mark.parametrize("fmt", ["ros2-mcap", "ros1"])
def test_live_equals_the_replay_of_what_it_recorded(bags, model, tmp_path, fmt):
    """CDR (ROS 2) and ROS 1 payloads: every tick, score and alarm of live equals the replay of its MCAP."""
    result, said = serve_and_listen(bags[fmt], model, record=tmp_path / "rec")
    assert result.counters.dropped == 0 and not result.counters.malformed, said
    live = result.replay
    assert len(live.ticks) > 10
    recorded = replay_recording(result.record, model, speed=None)
    assert ticks(live) == ticks(recorded)
    assert [(o.stamp_ns, o.score, o.channel) for o in live.onsets] == [(o.stamp_ns, o.score, o.channel) for o in recorded.onsets]
    original = replay_recording(bags[fmt], model, speed=None)
    assert ticks(live) == ticks(original)  # nothing was lost on the way
    # every topic of the profile that the bag has came through and was recorded
    assert set(BagRecording(result.record).streams) == set(BagRecording(bags[fmt]).streams)
    assert result.replay.trial_id == original.trial_id  # the trial info topic travels too


@pytest.mark.parametrize("stop_signal, said", [(signal.SIGINT, "Ctrl-C"), (signal.SIGTERM, "SIGTERM")])
def test_cli_live_prints_each_alarm_and_ctrl_c_leaves_a_whole_mcap_and_rrd(bags, model_file, tmp_path, stop_signal, said):
    """Ctrl-C, and SIGTERM (what systemd, `docker stop` and supervisors send: it left only temp files, a sweep saw),
    finish the recording whole."""
    from rerun.chunk import RrdReader

    from slipviz.viz import entities as E

    port = free_port()
    server = start_server(bags["ros2-mcap"], port, "--loop", "--speed", "2")
    out = tmp_path / "session"
    live = subprocess.Popen([sys.executable, "-m", "slipviz", "live", f"ws://127.0.0.1:{port}", "--model", str(model_file),
                             "--record", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
    try:
        first = live.stderr.readline()  # once connected (the model loaded and warmed up), ...
        assert first.startswith("connected to ws://"), first + live.stderr.read()
        time.sleep(6)  # ... the bag (2.5 s of bag time) plays about twice through
        live.send_signal(stop_signal)
        stdout, stderr = live.communicate(timeout=60)
    finally:
        stop(server)
        if live.poll() is None:
            live.kill()
    assert live.returncode == 0, stderr
    assert "Traceback" not in stderr
    assert f"stopped ({said})" in stdout and f"wrote {out}" in stdout
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left beside it
    # the bag is whole (its metadata written, every message readable) and replays to the alarms live printed
    recording = BagRecording(out)
    assert recording.stamps("wrench").size > 100
    reader = open_reader([out])
    assert sum(1 for _ in reader.messages()) == sum(c.msgcount for c in reader.connections) > 0
    reader.close()
    alarms = [line for line in stdout.splitlines() if line.startswith("ALARM at ")]
    assert alarms and all("score" in line and "ms after its message arrived" in line for line in alarms)
    rrd = out.with_name(out.name + ".rrd")
    nap = E.detector_entity("m", "nap")
    rows = sum(c.to_record_batch().num_rows for c in RrdReader(rrd).stream().filter(content=nap, is_static=False).to_chunks())
    assert rows > 20


def test_reconnects_after_the_server_is_killed_and_restarted(bags, model):
    # Both servers wait for the client before they play, so it sees each pass from its start: the bag holds 459
    # messages a pass, and 300 frames either side of the restart leave no loop wrap (its own clock jump) in the test.
    port = free_port()
    server = start_server(bags["ros2-mcap"], port, "--loop")
    said: list[str] = []
    session = LiveSession(f"ws://127.0.0.1:{port}", model, say=said.append, give_up_s=20)
    box = {}
    thread = threading.Thread(target=lambda: box.update(result=session.run()))
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while session.counters.frames < 300 and time.monotonic() < deadline:
            time.sleep(0.02)
        before = session.counters.frames
        assert before >= 300, said
        server.kill()
        server.wait(timeout=10)
        while not any(line.startswith("lost ") for line in said) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        server = start_server(bags["ros2-mcap"], port, "--loop")
        back = time.monotonic()
        while session.counters.reconnects == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        reconnected_s = time.monotonic() - back
        ticks_before = len(session._take.result.ticks)
        while session.counters.frames < before + 300 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        session.stop.set()
        thread.join(timeout=30)
        stop(server)
    assert session.counters.reconnects == 1, said
    assert reconnected_s < 2.0
    assert session.counters.frames >= before + 300
    assert sum(line.startswith("lost ") for line in said) == 1 and sum(line.startswith("reconnected ") for line in said) == 1
    assert sum(line.startswith("clock jumped back") for line in said) == 1  # the restarted server's clock: one line
    # scoring goes on after the reconnect (the restarted server's clock starts over: the detector resyncs)
    assert ticks_before > 5 and len(box["result"].replay.ticks) > ticks_before + 2


def test_a_server_that_comes_up_after_live_starts_is_a_first_connect_not_a_reconnect(bags, model):
    """Started before its server, live said "lost ... reconnecting", then "reconnected", and counted a reconnect
    (a new user's sweep): it had never been connected."""
    port = free_port()
    said: list[str] = []
    session = LiveSession(f"ws://127.0.0.1:{port}", model, say=said.append, give_up_s=20)
    thread = threading.Thread(target=session.run)
    thread.start()
    server = None
    try:
        deadline = time.monotonic() + 20
        while not said and time.monotonic() < deadline:
            time.sleep(0.02)
        server = start_server(bags["ros2-mcap"], port, "--loop")
        while session.counters.frames < 50 and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        session.stop.set()
        thread.join(timeout=30)
        if server is not None:
            stop(server)
    assert session.counters.frames >= 50 and session.counters.reconnects == 0, said
    assert said[0].startswith(f"warning: ws://127.0.0.1:{port}: no server answers yet") and said[0].endswith("trying again")
    assert sum("no server answers yet" in line for line in said) == 1  # once, however many tries
    assert any(line.startswith("connected to ") for line in said), said
    assert not any(line.startswith(("lost ", "reconnected ")) for line in said), said


def _corrupt_copy(bag: Path, out_dir: Path, every: int = 10) -> tuple[Path, int]:
    """The bag again as a ROS 2 MCAP, every `every`-th wrench message cut to 7 bytes; returns it and how many."""
    reader = open_reader([bag])
    cut = 0
    with AtomicBag(out_dir, "corrupt", "ros2-mcap") as target:
        conns = {c.id: target.connection(c.topic, c.msgtype) for c in reader.connections}
        n = 0
        for conn, t, raw in reader.messages():
            data = bytes(raw)
            if conn.topic == HSR_TOPICS["wrench"][0]:
                n += 1
                if n % every == 0:
                    data, cut = data[:7], cut + 1
            target.write(conns[conn.id], t, data)
    reader.close()
    return target.final, cut


def test_malformed_payloads_are_counted_and_warned_once(bags, model, tmp_path):
    bag, cut = _corrupt_copy(bags["ros2-mcap"], tmp_path)
    result, said = serve_and_listen(bag, model, record=tmp_path / "rec")
    topic = HSR_TOPICS["wrench"][0]
    assert cut > 5 and result.counters.malformed == {topic: cut}
    assert sum("cannot be decoded" in line for line in said) == 1
    assert ticks(result.replay) == ticks(replay_recording(result.record, model, speed=None))


def test_a_missing_topic_and_a_topic_of_another_type_are_one_warning_each(bags, model, tmp_path):
    from slipviz.recordings.profile import TopicProfile

    profile_file = tmp_path / "p.toml"
    profile_file.write_text('[topics]\nwrench = ["/hsrb/joint_states", "/ft/none"]\nhand_rgb = "/no/hand_camera"\n')
    profile = TopicProfile.from_toml(profile_file)
    result, said = serve_and_listen(bags["ros2-mcap"], model, profile=profile)
    wrong = [line for line in said if "cannot serve role wrench" in line]
    assert len(wrong) == 1 and "/hsrb/joint_states" in wrong[0] and "sensor_msgs/msg/JointState" in wrong[0]
    missing = [line for line in said if line.startswith("warning: no topic for role")]
    assert sorted(m.split()[5] for m in missing) == ["hand_rgb", "wrench"], said
    live = result.replay
    assert len(live.ticks) > 10  # the rest runs
    stale = live.stale
    assert stale[:, live.modalities.index("hand_rgb")].all() and not stale[:, live.modalities.index("mic")].all()


def test_bad_input_is_one_line(model_file, tmp_path):
    from slipviz.cli import run

    port = free_port()
    proc = subprocess.run([sys.executable, "-m", "slipviz", "live", f"ws://127.0.0.1:{port}", "--model", str(model_file),
                           "--give-up-after", "0.5"], capture_output=True, text=True, env=_env(), timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith(f"error: ws://127.0.0.1:{port}: no message came")
    assert run(["live", "http://robot:8765", "--model", str(model_file)]) == 2
    assert run(["serve", str(tmp_path / "nothing.bag")]) == 2
    # --spawn with no display: the advice names live's own option (--record), not view's --save
    env = {k: v for k, v in _env().items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.run([sys.executable, "-m", "slipviz", "live", f"ws://127.0.0.1:{port}", "--model", str(model_file),
                           "--spawn"], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr, proc.stderr
    assert "use --record OUT" in proc.stderr and "--save" not in proc.stderr, proc.stderr


def test_a_burst_faster_than_the_detector_is_dropped_and_counted_never_queued_without_bound(bags, model, tmp_path):
    result, said = serve_and_listen(bags["ros2-mcap"], model, "--speed", "50", record=tmp_path / "rec", queue_size=4)
    counters = result.counters
    assert counters.dropped > 0 and counters.max_queue <= 4
    assert sum("messages are dropped" in line for line in said) == 1
    assert counters.frames == counters.dropped + sum(1 for _ in _messages(result.record))
    # what was scored is what was recorded: the replay of the recording still gives the live ticks. Under a burst
    # the ticks a push completes depend on when the messages arrived (a lagging stream is forced after a wait), so
    # live may score them in other batches than the replay does, and float32 matrix products round by batch size:
    # the same ticks and alarms, the scores to ~1e-6 (a CI run gave 1.5540378 against 1.5540385)
    live, again = ticks(result.replay), ticks(replay_recording(result.record, model, speed=None))
    assert [(t, alarm) for t, _, alarm in live] == [(t, alarm) for t, _, alarm in again]
    assert np.allclose([s for _, s, _ in live], [s for _, s, _ in again], rtol=1e-5, atol=1e-9)


def test_a_long_session_keeps_its_last_ticks_in_memory_and_counts_them_all(bags, model, tmp_path):
    """A session of hours would keep every tick (~1.8 KB each): the result holds the last `keep_ticks`, the
    counters every tick scored, and the recording every message (its replay ends with the kept ticks)."""
    result, said = serve_and_listen(bags["ros2-mcap"], model, record=tmp_path / "rec", keep_ticks=5)
    assert len(result.replay.ticks) == 5 and result.counters.ticks > 5, said
    replayed = ticks(replay_recording(result.record, model, speed=None))
    assert len(replayed) == result.counters.ticks and replayed[-5:] == ticks(result.replay)


def test_a_long_sessions_monitor_reads_the_ticks_since_it_last_looked(bags, model):
    """`ticks_since` (benchmarks/live_soak.py's monitor): the kept ticks scored since a count, with where each
    tick's latency went, and the count now."""
    port = free_port()
    server = start_server(bags["ros2-mcap"], port, "--speed", "2")
    try:
        session = LiveSession(f"ws://127.0.0.1:{port}", model, say=[].append, give_up_s=1.5, keep_ticks=5)
        result = session.run()
    finally:
        stop(server)
    scored = result.counters.ticks
    fresh, _, taken, _ = session.ticks_since(scored - 3, 0)
    assert taken == scored and [t.stamp_ns for t in fresh] == [t.stamp_ns for t in list(result.replay.ticks)[-3:]]
    assert all(t.stages and sum(t.stages.values()) == t.latency_ns for t in fresh)
    assert session.ticks_since(scored, 0)[0] == []


def _messages(bag: Path):
    reader = open_reader([bag])
    try:
        yield from reader.messages()
    finally:
        reader.close()


def live_equals_replay(bag: Path, model, tmp_path: Path, role: str, modality: str) -> None:
    """`live` against `slipviz serve BAG` reads `role` and scores `modality` from it, equal to the replay of its MCAP."""
    result, said = serve_and_listen(bag, model, record=tmp_path / "rec")
    assert role in BagRecording(result.record).streams, said
    assert ticks(result.replay) == ticks(replay_recording(result.record, model, speed=None))
    assert not result.replay.stale[:, result.replay.modalities.index(modality)].all()


def test_alarms_go_back_through_the_servers_client_publish(bags, model):
    import json

    port = free_port()
    server = start_server(bags["ros2-mcap"], port, "--speed", "2")
    try:
        result, said = run_live(f"ws://127.0.0.1:{port}", model, publish_alarm="/slipviz/alarm")
    finally:
        stop(server)
    heard = [line for line in server.stdout.read().splitlines() if line.startswith("client published on /slipviz/alarm: ")]
    onsets = result.replay.onsets
    # every alarm sent arrived; one the final flush makes after the server is gone cannot be sent
    assert onsets and 1 <= result.counters.published == len(heard) >= len(onsets) - 1, said
    first = json.loads(json.loads(heard[0].split(": ", 1)[1])["data"])
    assert first["stamp_ns"] == onsets[0].stamp_ns and first["score"] == onsets[0].score


def test_live_streams_to_a_running_viewer_and_keeps_the_same_stream_as_rrd(bags, model_file, tmp_path):
    """--connect (a Rerun gRPC server standing in for the viewer, in its own process) with --record: one stream to
    both, the .rrd finished when the robot's server is gone."""
    from rerun.chunk import RrdReader

    from slipviz.viz import entities as E

    grpc_port = free_port()
    viewer = subprocess.Popen([sys.executable, "-c", "import sys, time, rerun as rr; rr.init('viewer'); "
                               f"print(rr.serve_grpc(grpc_port={grpc_port}), flush=True); time.sleep(120)"],
                              stdout=subprocess.PIPE, text=True, env={**_env(), "TMPDIR": str(tmp_path)})
    url = viewer.stdout.readline().strip()
    port = free_port()
    server = start_server(bags["ros2-mcap"], port, "--speed", "2")
    out = tmp_path / "session"
    try:
        proc = subprocess.run([sys.executable, "-m", "slipviz", "live", f"ws://127.0.0.1:{port}", "--model", str(model_file),
                               "--connect", url, "--record", str(out), "--give-up-after", "1"],
                              capture_output=True, text=True, env=_env(), timeout=120)
    finally:
        stop(server)
        stop(viewer)
    assert url.startswith("rerun+http://") and proc.returncode == 0, proc.stderr
    rrd = out.with_name(out.name + ".rrd")
    assert f"wrote {rrd}" in proc.stdout
    rows = sum(c.num_rows for c in RrdReader(rrd).stream().filter(content=E.detector_entity("m", "nap"), is_static=False).to_chunks())
    assert rows == len(replay_recording(out, load_model_file(model_file), speed=None).ticks)


def load_model_file(path: Path):
    from slipviz.model.contract import load_model

    return load_model(path)


def test_a_session_longer_than_any_trial_the_model_was_tuned_on_gets_one_warning(bags, model):
    """The 2.5 s bag against a model whose trials ran 0.5 s: one warning line once the session passes 0.75 s
    (a new clock starts the count again but says nothing twice); a model with no record says nothing."""
    import copy

    short = copy.deepcopy(model)
    short.training_context_ = {**model.training_context_, "longest_trial_s": 0.5}
    _, said = serve_and_listen(bags["ros2-mcap"], short)
    lines = [line for line in said if "longer than any trial the model was fitted and tuned on (0.5 s)" in line]
    assert len(lines) == 1 and lines[0].startswith("warning: this session has run ") and "train on trials" in lines[0], said
    _, said = serve_and_listen(bags["ros2-mcap"], model)  # fitted directly: no record of its trials' length
    assert not any("longer than any trial" in line for line in said), said


def test_a_session_outside_the_range_the_model_learned_on_gets_one_line(bags, monkeypatch):
    """A learned model whose recorded training range was narrowed to nothing, live on the bag: one warning line
    (the session's ticks counted as they are scored), none from the same model with its own range."""
    from slipviz.evaluation import unseen
    from slipviz.model.learned import LearnedDetector

    table = assemble(load_trials([bags["ros2-mcap"]]))
    model = LearnedDetector(("ft", "mic"), max_iter=20, min_samples_leaf=2).fit(
        {m: table.features[m] for m in ("ft", "mic")}, table.label, trial_id=table.trial_id)
    monkeypatch.setattr(unseen, "WATCH_TICKS", 10)  # the tiny bag holds 2.5 s, not a minute
    _, said = serve_and_listen(bags["ros2-mcap"], model)
    assert not any("leave the range" in line for line in said), said
    middle = model.normal_range_.mean(axis=0)
    model.normal_range_ = np.stack([middle, middle])
    _, said = serve_and_listen(bags["ros2-mcap"], model)
    lines = [line for line in said if "leave the range" in line]
    assert len(lines) == 1 and lines[0].startswith("warning: its window features leave the range") and "retrain" in lines[0], said
    assert "as often as on its training trials" in lines[0]  # fitted without validation trials: said as it is


def test_cli_live_keeps_an_earlier_sessions_recording(model, model_file, tmp_path):
    """A live recording cannot be made again: `--record` onto one (the bag or its .rrd) is refused before anything
    connects, and the library refuses it too unless told to replace it."""
    out = tmp_path / "session"
    out.mkdir()
    (out / "kept.mcap").write_bytes(b"an earlier session")
    proc = subprocess.run([sys.executable, "-m", "slipviz", "live", "ws://127.0.0.1:9", "--model", str(model_file),
                           "--record", str(out)], capture_output=True, text=True, env=_env(), timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "a recording is already there" in proc.stderr and "--force" in proc.stderr
    assert "Traceback" not in proc.stderr and (out / "kept.mcap").read_bytes() == b"an earlier session"
    rrd_only = tmp_path / "other"
    rrd_only.with_name("other.rrd").write_bytes(b"an earlier review")
    proc = subprocess.run([sys.executable, "-m", "slipviz", "live", "ws://127.0.0.1:9", "--model", str(model_file),
                           "--record", str(rrd_only)], capture_output=True, text=True, env=_env(), timeout=120)
    assert proc.returncode == 2 and "other.rrd: a recording is already there" in proc.stderr, proc.stderr
    from slipviz.online.live import LiveError

    with pytest.raises(LiveError, match="already there"):
        LiveSession("ws://127.0.0.1:9", model, record=out)
    assert LiveSession("ws://127.0.0.1:9", model, record=out, replace_record=True).record == out  # asked: allowed


def test_a_new_trial_on_a_clock_that_goes_on_is_a_bag_of_its_own(model, tmp_path):
    """`serve A B` with B recorded after A: the clock goes forward, only the trial info says a new trial began. One
    bag held both trials as one long one (with A's id and a 'longer than any trial' warning); now each is its own
    bag with its own id, and each replays to what live scored on it."""
    specs = sorted(plan_trials(2, objects=["book"], seed=23, params=TINY_PARAMS), key=lambda spec: spec.start_ns)
    folder = tmp_path / "bags"
    first, second = (folder / write_trial(spec, folder, "ros2-mcap").path for spec in specs)
    assert BagRecording(first).meta.end_ns < BagRecording(second).meta.start_ns  # forward: no clock jump back
    port = free_port()
    server = start_server(first, port, str(second), "--speed", "2")
    try:
        result, said = run_live(f"ws://127.0.0.1:{port}", model, record=tmp_path / "session")
    finally:
        stop(server)
    assert result.records == [tmp_path / "session", tmp_path / "session-2"], said
    assert any(line.startswith(f"a new trial from the server ({specs[1].trial_id})") and line.endswith(
        "the recording goes on in session-2") for line in said), said
    assert not any("longer than any" in line for line in said), said
    assert [BagRecording(bag).meta.trial_id for bag in result.records] == [spec.trial_id for spec in specs]  # no suffix
    replayed = []
    for bag in result.records:
        replayed += ticks(replay_recording(bag, model, speed=None))
    assert replayed == ticks(result.replay)


def test_two_trials_looped_are_a_bag_a_pass_each_with_its_own_audio_format(model, tmp_path):
    """`serve A B --loop`, B at another audio rate: B is a new trial (a bag, its own audio format: it kept A's), the
    wrap back to A a clock jump (it read as a new trial and counted no jump), and A's bag again holds only A's."""
    import dataclasses

    first_spec, second_spec = sorted(plan_trials(2, objects=["book"], seed=23, params=TINY_PARAMS), key=lambda s: s.start_ns)
    second_spec = dataclasses.replace(second_spec, params=dataclasses.replace(TINY_PARAMS, audio_rate=8_000))
    folder = tmp_path / "bags"
    first, second = (folder / write_trial(spec, folder, "ros2-mcap").path for spec in (first_spec, second_spec))
    port = free_port()
    server = start_server(first, port, str(second), "--loop", "--speed", "2")
    said: list[str] = []
    session = LiveSession(f"ws://127.0.0.1:{port}", model, record=tmp_path / "session", say=said.append, give_up_s=5)
    box = {}
    thread = threading.Thread(target=lambda: box.update(result=session.run()))
    thread.start()
    try:
        deadline = time.monotonic() + 40
        while session.counters.clock_jumps < 1 and time.monotonic() < deadline:  # A, B, then A again
            time.sleep(0.05)
        time.sleep(0.8)
    finally:
        session.stop.set()
        thread.join(timeout=60)
        stop(server)
    result = box["result"]
    assert result.records[:3] == [tmp_path / "session", tmp_path / "session-2", tmp_path / "session-3"], said
    assert sum(line.startswith("a new trial from the server") for line in said) == 1, said  # B; the wrap is a jump
    assert any(line.startswith("clock jumped back") for line in said), said
    ids = [first_spec.trial_id, second_spec.trial_id, f"{first_spec.trial_id}-3"]
    rates = [16_000, 8_000, 16_000]
    replayed = []
    for bag, trial_id, rate in zip(result.records, ids, rates):
        recording = BagRecording(bag)
        assert recording.meta.trial_id == trial_id
        assert recording.audio_format().sample_rate == rate, bag
        assert not [w for w in recording.warnings if "duplicate" in str(w)], recording.warnings
        replayed += ticks(replay_recording(bag, model, speed=None))
    assert replayed == ticks(result.replay)


def test_a_new_clock_starts_a_new_recorded_bag_and_each_replays_as_it_ran(bags, model, tmp_path):
    """A looping bag (or a restarted robot) sends the clock back: the session's recording goes on in OUT-2, OUT-3, ...,
    one clock a bag, so each bag replays tick for tick to what live scored on that clock (one bag holding both
    clocks replayed as one long trial with a 'stale' gap)."""
    port = free_port()
    server = start_server(bags["ros2-mcap"], port, "--loop", "--speed", "2")  # as the equality test: no burst
    said: list[str] = []
    out = tmp_path / "session"
    session = LiveSession(f"ws://127.0.0.1:{port}", model, record=out, say=said.append, give_up_s=5)
    box = {}
    thread = threading.Thread(target=lambda: box.update(result=session.run()))
    thread.start()
    try:
        deadline = time.monotonic() + 30
        while session.counters.clock_jumps < 2 and time.monotonic() < deadline:  # three clocks
            time.sleep(0.05)
        time.sleep(0.8)  # the third clock's first audio chunk
    finally:
        session.stop.set()
        thread.join(timeout=60)
        stop(server)
    result = box["result"]
    assert len(result.records) >= 2 and result.record == result.records[0] == out, (result.records, said)
    assert result.records[1] == tmp_path / "session-2"
    assert any("the recording goes on in session-2" in line for line in said), said
    replayed = []
    for n, bag in enumerate(result.records, start=1):
        recording = BagRecording(bag)
        stamps = recording.stamps("wrench")
        assert stamps.size and (np.diff(stamps) > 0).all()  # one clock a bag
        # each bag says who the trial is, as a trial of its own (datasets refuse one id in two bags), and how its
        # audio is coded (the server sends both once a clock, before the jump shows on another topic)
        assert recording.meta.trial_id == result.replay.trial_id + ("" if n == 1 else f"-{n}")
        assert {"audio_info", "audio"} <= set(recording.streams), (bag, recording.streams)
        assert not [w for w in recording.warnings if "duplicate" in str(w)], recording.warnings  # carried over once
        replayed += ticks(replay_recording(bag, model, speed=None))
    assert replayed == ticks(result.replay)
    # a session recording there again: refused for any of its bags, and --force replaces all of them
    from slipviz.online.live import LiveError

    import shutil

    shutil.rmtree(out)
    with pytest.raises(LiveError, match="session-2: a recording is already there"):
        LiveSession("ws://127.0.0.1:9", model, record=out)
    LiveSession("ws://127.0.0.1:9", model, record=out, replace_record=True, say=said.append)
    assert not any(p.name.startswith("session-") for p in tmp_path.iterdir()) and "removed" in said[-1]
