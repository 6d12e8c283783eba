"""Bags written by other tools (tests/data/bags, copied from the shared set with their licenses)."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from slipviz.recordings.bag import BagRecording
from slipviz.errors import RecordingError, RecordingWarning
from slipviz.recordings.inspect import inspect_recording
from slipviz.recordings.profile import TopicProfile

BAGS = Path(__file__).parent / "data" / "bags"
ROSBAGS_RS = ["rosbags_rs/test_bag_mcap", "rosbags_rs/test_bag_sqlite3"]
TURTLES = ["rosbag_js/example.bag", "rosbag_js/example-lz4.bag", "rosbag_js/example-bz2.bag"]

#: maps HSR roles onto the rosbags_rs test topics, so their (broken) images get decoded
RS_PROFILE = TopicProfile(
    name="rosbags-rs",
    topics={
        "hand_rgb": ("/test/sensor_msgs/image",),
        "head_rgb": ("/test/sensor_msgs/compressed_image",),
        "wrench": ("/test/geometry_msgs/wrench_stamped",),
        "joint_states": ("/test/sensor_msgs/joint_state",),
    },
)


def test_licenses_are_kept():
    assert (BAGS / "rosbag_js" / "LICENSE_Apache2.txt").is_file()
    assert (BAGS / "rosbags_rs" / "LICENSE_Apache2.txt").is_file()


@pytest.mark.parametrize("name", ROSBAGS_RS)
def test_rosbags_rs_broken_images_rejected_clearly(name):
    with pytest.warns(RecordingWarning) as caught:
        rec = BagRecording(BAGS / name, RS_PROFILE)
    assert set(rec.streams) == {"wrench", "joint_states"}
    assert rec.wrench().values.tolist()[0] == [10.0, 5.0, 2.0, 0.1, 0.2, 0.3]
    assert rec.joints().names == ("joint1", "joint2", "joint3")
    lines = [str(w.message) for w in caught]
    assert any("/test/sensor_msgs/image" in w and "claims 640x480 rgb8" in w and "carries 30 bytes" in w for w in lines)
    assert any("/test/sensor_msgs/compressed_image" in w and "JPEG payload of 10 bytes" in w for w in lines)
    assert all("\n" not in w for w in lines)
    with pytest.raises(RecordingError, match="no usable hand_rgb stream"):
        list(rec.images("hand_rgb"))


@pytest.mark.parametrize("name", ROSBAGS_RS)
def test_rosbags_rs_with_hsr_profile_lists_topics(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        summary = inspect_recording(BAGS / name)
    assert len(summary["topics"]) == 94 and all(row["role"] == "-" for row in summary["topics"])
    assert summary["format"] == ("ros2-mcap" if "mcap" in name else "ros2-sqlite3")
    assert any("no topic of profile 'hsr'" in w for w in summary["warnings"])
    with pytest.raises(RecordingError, match="no usable topic of profile 'hsr'"):
        BagRecording(BAGS / name)


@pytest.mark.parametrize("name", TURTLES)
def test_turtlesim_bags_list_topics(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        summary = inspect_recording(BAGS / name)
    counts = {row["topic"]: row["count"] for row in summary["topics"]}
    assert sum(counts.values()) == 8647 and counts["/turtle1/pose"] == 1344
    assert counts["/rosout"] == 10  # several connections of one topic, merged
    assert summary["duration_s"] == pytest.approx(21.7, abs=0.01)
    assert summary["trial_id"].startswith(Path(name).stem + "-")


def test_compressed_copies_have_the_same_content_id():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        ids = {inspect_recording(BAGS / n)["trial_id"].split("-")[-1] for n in TURTLES}
    assert len(ids) == 1


def test_unsorted_chunks():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        summary = inspect_recording(BAGS / "rosbag_js/example-unsorted-chunks.bag")
    assert summary["topics"] == [{"role": "-", "topic": "foo", "type": "std_msgs/msg/String", "count": 3, "rate_hz": None, "max_gap_s": None}]
    assert summary["duration_s"] == pytest.approx(2.0, abs=0.01)


def test_no_messages_bag():
    with pytest.raises(RecordingError, match="bag holds no messages") as exc:
        inspect_recording(BAGS / "rosbag_js/no-messages.bag")
    assert "\n" not in str(exc.value)
