"""The message table: one decode per kind for the bag reader, replay and viewer; nothing dispatched on role names."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from slipviz.errors import SlipvizError
from slipviz.online.replay import decoded_messages
from slipviz.recordings import messages as M
from slipviz.recordings.bag import BagRecording
from slipviz.recordings.profile import ROLE_KINDS, ROLES
from conftest import write_bags


@pytest.fixture(scope="module")
def bag(tmp_path_factory) -> Path:
    return write_bags(tmp_path_factory.mktemp("message_bags"), 1, ["book"], seed=11)[0]


def test_every_role_has_a_kind_and_every_kind_accepts_what_the_generator_writes(bag):
    assert set(ROLE_KINDS.values()) <= set(M.KINDS)
    for kind in M.KINDS.values():
        assert kind.synth_type in kind.types, kind.name
    recording = BagRecording(bag)
    for role, stream in recording.streams.items():
        assert M.kind_of(role).accepts(stream.msgtype), role
    # every role the generator writes is read; it does not write the opt-in base IMU and laser scan (yet)
    assert set(ROLES) - set(recording.streams) == {"base_imu", "base_scan"}


def test_an_unknown_role_is_one_line():
    with pytest.raises(SlipvizError, match="unknown role 'sonar'"):
        M.kind_of("sonar")


def test_replay_decodes_every_kind_with_the_bag_readers_decode(bag):
    """No kind falls through to another kind's branch (a gripper command used to be tried as a JPEG and dropped)."""
    recording = BagRecording(bag)
    roles = [r for r in ROLES if recording.has(r) and r != "audio"]
    seen: dict[str, list] = {r: [] for r in roles}
    for message in decoded_messages(recording, roles):
        assert message.data is not None, message.role
        seen[message.role].append(message.data)
    assert all(seen.values()), {r: len(v) for r, v in seen.items()}
    # the same payloads as the bag reader's (its index keeps the small ones)
    assert seen["gripper_command"] == list(recording.gripper_commands().values)
    np.testing.assert_array_equal(np.stack(seen["wrench"]), recording.wrench().values)
    frame = next(recording.images("hand_rgb", [0]))
    np.testing.assert_array_equal(seen["hand_rgb"][0], frame.image)


def test_the_viewers_plot_of_each_scalar_kind(bag):
    recording = BagRecording(bag)
    state = M.ViewState()
    wrench = recording.wrench().values
    first = dict(M.view("wrench", wrench[0], state))
    np.testing.assert_array_equal(first[M.FORCE], wrench[0, :3])
    assert first[M.WEIGHT] == [0.0]
    later = dict(M.view("wrench", wrench[-1], state))
    np.testing.assert_allclose(later[M.WEIGHT], [recording.wrench().weight_grams()[-1]])
    reading = next(m.data for m in decoded_messages(recording, ["joint_states"]))
    plotted = dict(M.view("joint_states", reading, state, recording.profile))
    j = reading.names.index(recording.profile.gripper_joint)
    assert plotted[M.GRIPPER_POSITION] == [reading.position[j]]
    assert M.view("head_rgb", np.zeros((2, 2, 3), np.uint8), state) == []  # images are logged as images


def test_the_live_replay_viewer_logs_the_gripper(bag, tmp_path, one_torch_thread):
    from rerun.chunk import RrdReader

    from slipviz.features.dataset import assemble, load_trials
    from slipviz.model.pipeline import SlipDetector
    from slipviz.online import replay_recording
    from slipviz.viz.live import LiveRerunSink
    from slipviz.viz.output import RerunOutput

    table = assemble(load_trials([bag]))
    model = SlipDetector(bottleneck=8, max_epochs=1, patience=1).fit(table.features, table.features)
    target = tmp_path / "live.rrd"
    sink = LiveRerunSink(RerunOutput("file", path=target))
    replay_recording(bag, model, speed=None, sink=sink)
    recording = BagRecording(bag)

    def rows(entity: str) -> int:
        chunks = RrdReader(target).stream().filter(content=entity, is_static=False).to_chunks()
        return sum(c.to_record_batch().num_rows for c in chunks)

    assert rows(M.GRIPPER_POSITION) == len(recording.stamps("joint_states"))
    assert rows(M.GRIPPER_COMMAND) == len(recording.stamps("gripper_command")) == 1
    assert rows(M.FORCE) == len(recording.stamps("wrench"))



def test_opt_in_synthetic_sensors_add_topics_and_change_no_other_message(tmp_path):
    from slipviz.errors import SlipvizError
    from slipviz.recordings.bag import open_reader
    from slipviz.recordings.synth.generate import plan_trials, write_trial
    from conftest import TINY_PARAMS

    spec = plan_trials(1, objects=["eraser"], seed=4, params=TINY_PARAMS)[0]
    plain = tmp_path / "plain" / write_trial(spec, tmp_path / "plain", "ros2-mcap").path
    more = tmp_path / "more" / write_trial(spec, tmp_path / "more", "ros2-mcap", ("imu", "laser_scan")).path

    def messages(bag):
        reader = open_reader([bag])
        try:
            return [(c.topic, t, bytes(raw)) for c, t, raw in reader.messages()]
        finally:
            reader.close()

    extra_topics = {M.HSR_TOPICS["base_imu"][0], M.HSR_TOPICS["base_scan"][0]}
    assert [m for m in messages(more) if m[0] not in extra_topics] == messages(plain)
    assert set(BagRecording(more).streams) - set(BagRecording(plain).streams) == {"base_imu", "base_scan"}
    with pytest.raises(SlipvizError, match="--with 'sonar'"):
        write_trial(spec, tmp_path / "x", "ros2-mcap", ("sonar",))
