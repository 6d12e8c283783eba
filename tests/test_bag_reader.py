"""BagRecording over real bags written with rosbags' own writers (ROS 1 incl. compression, ROS 2 MCAP / sqlite3)."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from slipviz.recordings.bag import BagRecording
from slipviz.errors import RecordingError, RecordingWarning
from slipviz.recordings.profile import TopicProfile
from slipviz.recordings.source import find_recordings, open_recording
from slipviz.recordings.types import Recording
from slipviz.recordings.typestore import AUDIO_DATA_STAMPED, AUDIO_INFO, TRIAL_INFO_TOPIC, ros1_typestore, ros2_typestore

T0 = 1_700_000_000_000_000_000
HAND = "/hsrb/hand_camera/image_raw"
HEAD = "/hsrb/head_rgbd_sensor/rgb/image_rect_color/compressed"
DEPTH = "/hsrb/head_rgbd_sensor/depth_registered/image_rect_raw"
WRENCH = "/hsrb/wrist_wrench/raw"
JOINTS = "/hsrb/joint_states"
COMMAND = "/hsrb/gripper_controller/command"
AUDIO = "/audio/audio_stamped"
AUDIO_INFO_TOPIC = "/audio/audio_info"


# --- message builders (work for both typestores) ---------------------------------------------

def _time(ts, ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def header(ts, ns: int, frame: str = ""):
    cls = ts.types["std_msgs/msg/Header"]
    extra = {"seq": 0} if "seq" in cls.__dataclass_fields__ else {}
    return cls(**extra, stamp=_time(ts, ns), frame_id=frame)


def image_msg(ts, ns, pixels: np.ndarray, encoding: str, step: int | None = None, data: np.ndarray | None = None):
    h, w = pixels.shape[:2]
    row = pixels.reshape(h, -1).view(np.uint8)
    step = step or row.shape[1]
    padded = np.zeros((h, step), np.uint8)
    padded[:, : row.shape[1]] = row
    payload = padded.reshape(-1) if data is None else data
    return ts.types["sensor_msgs/msg/Image"](
        header=header(ts, ns), height=h, width=w, encoding=encoding, is_bigendian=0, step=step, data=payload
    )


def compressed_msg(ts, ns, payload: bytes, fmt: str = "jpeg"):
    return ts.types["sensor_msgs/msg/CompressedImage"](
        header=header(ts, ns), format=fmt, data=np.frombuffer(payload, np.uint8)
    )


def wrench_msg(ts, ns, values):
    v = ts.types["geometry_msgs/msg/Vector3"]
    return ts.types["geometry_msgs/msg/WrenchStamped"](
        header=header(ts, ns, "hand_palm_link"),
        wrench=ts.types["geometry_msgs/msg/Wrench"](force=v(*map(float, values[:3])), torque=v(*map(float, values[3:]))),
    )


def joint_msg(ts, ns, names, position):
    return ts.types["sensor_msgs/msg/JointState"](
        header=header(ts, ns), name=list(names), position=np.asarray(position, float),
        velocity=np.zeros(0), effort=np.zeros(len(names)),
    )


def command_msg(ts, ns, target: float, joint: str = "hand_motor_joint"):
    point = ts.types["trajectory_msgs/msg/JointTrajectoryPoint"](
        positions=np.array([target]), velocities=np.zeros(0), accelerations=np.zeros(0), effort=np.zeros(0),
        time_from_start=ts.types["builtin_interfaces/msg/Duration"](sec=1, nanosec=0),
    )
    return ts.types["trajectory_msgs/msg/JointTrajectory"](header=header(ts, ns), joint_names=[joint], points=[point])


def audio_msg(ts, ns, payload: bytes):
    return ts.types[AUDIO_DATA_STAMPED](
        header=header(ts, ns), audio=ts.types["audio_common_msgs/msg/AudioData"](data=np.frombuffer(payload, np.uint8))
    )


def audio_info_msg(ts, channels=1, rate=16000, sample_format="S16LE", coding="wave"):
    return ts.types[AUDIO_INFO](channels=channels, sample_rate=rate, sample_format=sample_format, bitrate=0, coding_format=coding)


def string_msg(ts, text: str):
    return ts.types["std_msgs/msg/String"](data=text)


def jpeg(image_rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".jpg", image_rgb[:, :, ::-1])
    assert ok
    return buf.tobytes()


# --- bag writer ------------------------------------------------------------------------------

def write_bag(path: Path, messages, fmt: str = "ros1", compression: str | None = None) -> Path:
    """messages: iterable of (topic, msgtype, bag_time_ns, builder(ts) -> msg)."""
    messages = list(messages)
    if fmt == "ros1":
        from rosbags.rosbag1 import Writer

        ts = ros1_typestore()
        writer = Writer(path)
        if compression:
            writer.set_compression(getattr(Writer.CompressionFormat, compression.upper()))
        serialize = ts.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin, Writer

        ts = ros2_typestore()
        plugin = StoragePlugin.MCAP if fmt == "mcap" else StoragePlugin.SQLITE3
        writer = Writer(path, version=9, storage_plugin=plugin)
        serialize = ts.serialize_cdr
    writer.open()
    conns = {}
    for topic, msgtype, _, _ in messages:
        if topic not in conns:
            conns[topic] = writer.add_connection(topic, msgtype, typestore=ts)
    for topic, msgtype, t, build in sorted(messages, key=lambda m: m[2]):
        writer.write(conns[topic], t, serialize(build(ts), msgtype))
    writer.close()
    return path


def frame_pixels(i: int, h: int = 6, w: int = 8) -> np.ndarray:
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 0] = i * 10
    img[..., 1] = np.arange(w, dtype=np.uint8)[None, :] * 5
    img[..., 2] = 200
    return img


def trial_messages(
    duration_s: float = 2.0,
    drop_s: float = 1.2,
    grams: float = 300.0,
    command: bool = True,
    joints: bool = True,
    audio: bool = True,
    info: dict | None = None,
    seed: int = 0,
):
    """A small HSR-like trial: images at 10 Hz, F/T at 100 Hz, joints at 50 Hz, audio chunks of 0.1 s."""
    rng = np.random.default_rng(seed)
    ms = []
    n_frames = int(duration_s * 10)
    for i in range(n_frames):
        t = T0 + i * 100_000_000
        ms.append((HAND, "sensor_msgs/msg/Image", t, lambda ts, t=t, i=i: image_msg(ts, t, frame_pixels(i), "rgb8")))
        depth_mm = np.full((6, 8), 1000 + i, np.uint16)
        depth_mm[0, 0] = 0
        ms.append((DEPTH, "sensor_msgs/msg/Image", t + 1000, lambda ts, t=t, d=depth_mm: image_msg(ts, t + 1000, d, "16UC1")))
        payload = jpeg(frame_pixels(i, 16, 16))
        ms.append((HEAD, "sensor_msgs/msg/CompressedImage", t + 2000, lambda ts, t=t, p=payload: compressed_msg(ts, t + 2000, p)))
    for i in range(int(duration_s * 100)):
        t = T0 + i * 10_000_000
        held = (t - T0) / 1e9 < drop_s + 0.05
        fz = -9.81 * grams / 1000.0 * held - 5.0 + rng.normal(0, 0.005)
        ms.append((WRENCH, "geometry_msgs/msg/WrenchStamped", t, lambda ts, t=t, fz=fz: wrench_msg(ts, t, [0.1, 0.2, fz, 0, 0, 0])))
    if joints:
        for i in range(int(duration_s * 50)):
            t = T0 + i * 20_000_000
            s = (t - T0) / 1e9
            hand = -0.5 if s < drop_s + 0.02 else min(1.2, -0.5 + (s - drop_s) * 5)
            ms.append((JOINTS, "sensor_msgs/msg/JointState", t,
                       lambda ts, t=t, hand=hand: joint_msg(ts, t, ["arm_lift_joint", "hand_motor_joint"], [0.3, hand])))
    if command:
        t = T0 + int(drop_s * 1e9)
        ms.append((COMMAND, "trajectory_msgs/msg/JointTrajectory", t, lambda ts, t=t: command_msg(ts, t, 1.2)))
    if audio:
        ms.append((AUDIO_INFO_TOPIC, AUDIO_INFO, T0, lambda ts: audio_info_msg(ts)))
        for i in range(int(duration_s * 10)):
            t = T0 + i * 100_000_000
            pcm = (np.full(1600, i * 100, np.int16)).tobytes()
            ms.append((AUDIO, AUDIO_DATA_STAMPED, t, lambda ts, t=t, p=pcm: audio_msg(ts, t, p)))
    if info is not None:
        ms.append((TRIAL_INFO_TOPIC, "std_msgs/msg/String", T0, lambda ts: string_msg(ts, json.dumps(info))))
    return ms


INFO = {"trial_id": "book-forward-007", "object": "book", "pattern": "forward", "condition": "moving", "truth": {"drop_s": 1.2, "seed": 7}}


def _bag_path(tmp_path: Path, fmt: str) -> Path:
    return tmp_path / ("trial.bag" if fmt == "ros1" else f"trial_{fmt}")


@pytest.mark.parametrize("fmt,compression", [("ros1", None), ("ros1", "lz4"), ("ros1", "bz2"), ("mcap", None), ("sqlite3", None)])
def test_full_trial_every_format(tmp_path, fmt, compression):
    path = write_bag(_bag_path(tmp_path, fmt), trial_messages(info=INFO), fmt, compression)
    with BagRecording(path) as rec:
        assert isinstance(rec, Recording)
        assert rec.warnings == []
        assert set(rec.streams) == {"hand_rgb", "head_rgb", "head_depth", "wrench", "joint_states", "gripper_command", "audio", "audio_info"}
        assert rec.meta.format == {"ros1": "ros1", "mcap": "ros2-mcap", "sqlite3": "ros2-sqlite3"}[fmt]
        assert (rec.meta.trial_id, rec.meta.object, rec.meta.pattern, rec.meta.condition) == ("book-forward-007", "book", "forward", "moving")
        assert rec.meta.truth == {"drop_s": 1.2, "seed": 7}
        assert rec.streams["hand_rgb"].count == 20
        assert rec.stamps("hand_rgb")[0] == T0
        assert rec.streams["hand_rgb"].rate_hz == pytest.approx(10.0)

        frames = list(rec.images("hand_rgb", [3, 1]))
        assert [f.stamp_ns for f in frames] == [T0 + 100_000_000, T0 + 300_000_000]
        np.testing.assert_array_equal(frames[1].image, frame_pixels(3))
        assert frames[0].encoding == "rgb8"

        depth = next(rec.images("head_depth", [2]))
        assert depth.image.dtype == np.float32 and np.isnan(depth.image[0, 0])
        assert depth.image[1, 1] == pytest.approx(1.002)

        head = list(rec.images("head_rgb"))
        assert len(head) == 20 and head[0].jpeg is not None and head[0].image.shape == (16, 16, 3)
        assert abs(int(head[5].image[..., 0].mean()) - 50) < 6  # JPEG is lossy
        # pixels=False (the viewer's pass-through): the JPEG bytes alone, nothing decoded; raw frames still decoded
        kept = list(rec.images("head_rgb", pixels=False))
        assert [f.jpeg for f in kept] == [f.jpeg for f in head] and not any(f.has_pixels for f in kept)
        assert next(rec.images("hand_rgb", [3], pixels=False)).has_pixels

        wrench = rec.wrench()
        assert wrench.values.shape == (200, 6) and wrench.frame_id == "hand_palm_link"
        weight = rec.weight()
        assert weight.values[-1] == pytest.approx(300.0, abs=5.0)

        joints = rec.joints()
        assert joints.names == ("arm_lift_joint", "hand_motor_joint")
        assert joints.joint("hand_motor_joint")[0][0] == pytest.approx(-0.5)
        cmds = rec.gripper_commands()
        assert cmds.values.tolist() == [1.2]

        audio = rec.audio()
        assert audio.rate == 16000 and audio.samples.shape == (32000, 1)
        assert audio.start_ns == T0 and audio.chunk_offsets[3] == 4800
        assert audio.samples[4800, 0] == pytest.approx(300 / 32768)

        assert rec.meta.drop_source == "gripper_command"
        assert rec.meta.drop_ns == T0 + 1_200_000_000 == rec.meta.gripper_open_ns


def test_drop_falls_back_to_joint_then_force(tmp_path):
    rec = BagRecording(write_bag(tmp_path / "j.bag", trial_messages(command=False, audio=False)))
    assert rec.meta.drop_source == "hand_motor_joint"
    assert abs(rec.meta.drop_s - 1.2) < 0.1
    rec = BagRecording(write_bag(tmp_path / "f.bag", trial_messages(command=False, joints=False, audio=False)))
    assert rec.meta.drop_source == "ft_weight" and rec.meta.gripper_open_ns is None
    assert abs(rec.meta.drop_s - 1.25) < 0.1
    # a 5 g object in noise: no claim rather than a wrong one
    rec = BagRecording(write_bag(tmp_path / "n.bag", trial_messages(command=False, joints=False, audio=False, grams=5)))
    assert rec.meta.drop_source == "none" and rec.meta.drop_ns is None


def test_trial_id_is_content_based_and_stable(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    a = write_bag(tmp_path / "a" / "run.bag", trial_messages(audio=False))
    b = write_bag(tmp_path / "b" / "run.bag", trial_messages(audio=False))
    id_a, id_b = BagRecording(a).meta.trial_id, BagRecording(b).meta.trial_id
    assert id_a == id_b and id_a.startswith("run-") and len(id_a) == len("run-") + 8
    c = write_bag(tmp_path / "run.bag", trial_messages(duration_s=1.5, drop_s=0.9, audio=False), "ros1")
    assert BagRecording(c).meta.trial_id != id_a


def test_split_bags_are_one_recording(tmp_path):
    ms = trial_messages(audio=False)
    first = [m for m in ms if m[2] < T0 + 1_000_000_000]
    second = [m for m in ms if m[2] >= T0 + 1_000_000_000]
    a = write_bag(tmp_path / "part_0.bag", first)
    b = write_bag(tmp_path / "part_1.bag", second)
    rec = open_recording([a, b])
    assert rec.streams["hand_rgb"].count == 20 and len(rec.wrench().values) == 200
    assert len(list(rec.images("hand_rgb", [5, 15]))) == 2


def test_bare_mcap_and_db3_files(tmp_path):
    for fmt, ext in (("mcap", "mcap"), ("sqlite3", "db3")):
        folder = write_bag(tmp_path / fmt, trial_messages(audio=False), fmt)
        (bare,) = folder.glob(f"*.{ext}")
        rec = open_recording(bare)
        assert rec.streams["hand_rgb"].count == 20


def test_missing_path_and_not_a_bag(tmp_path):
    with pytest.raises(RecordingError, match="does not exist"):
        BagRecording(tmp_path / "nope.bag")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(np.random.default_rng(0).bytes(5000))
    with pytest.raises(RecordingError, match="cannot open as a bag") as exc:
        BagRecording(junk)
    assert "\n" not in str(exc.value)
    text = tmp_path / "notes.mcap"
    text.write_text("hello, not a bag\n")
    with pytest.raises(RecordingError, match="cannot open as a bag"):
        BagRecording(text)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(RecordingError, match="unknown recording type"):
        open_recording(tmp_path / "notes.txt")


@pytest.mark.parametrize("fmt", ["ros1", "mcap"])
def test_truncated_bag(tmp_path, fmt):
    path = write_bag(_bag_path(tmp_path, fmt), trial_messages(audio=False), fmt)
    target = path if fmt == "ros1" else next(path.glob("*.mcap"))
    data = target.read_bytes()
    target.write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        try:
            rec = BagRecording(path)
        except RecordingError as exc:  # no index to read: a clean one-line error
            assert "\n" not in str(exc)
            return
    assert rec.warnings  # or partial data with a warning


def test_missing_role_and_custom_profile(tmp_path):
    ms = [m for m in trial_messages(audio=False) if m[0] != DEPTH]
    rec = BagRecording(write_bag(tmp_path / "t.bag", ms))
    assert not rec.has("head_depth") and not rec.has("audio")
    with pytest.raises(RecordingError, match="no usable audio stream"):
        rec.audio()
    profile = TopicProfile(name="only-ft", topics={"wrench": ("/ft",)})
    with pytest.raises(RecordingError, match="no usable topic of profile 'only-ft'"):
        BagRecording(tmp_path / "t.bag", profile)
    renamed = [("/ft", *m[1:]) for m in ms if m[0] == WRENCH]
    rec = BagRecording(write_bag(tmp_path / "ft.bag", renamed), profile)
    assert set(rec.streams) == {"wrench"}


def test_role_with_wrong_type_is_skipped(tmp_path):
    ms = [m for m in trial_messages(audio=False) if m[0] != HAND]
    ms.append((HAND, "std_msgs/msg/String", T0, lambda ts: string_msg(ts, "oops")))
    with pytest.warns(RecordingWarning, match="cannot serve role hand_rgb"):
        rec = BagRecording(write_bag(tmp_path / "t.bag", ms))
    assert not rec.has("hand_rgb")


def test_bad_messages_are_skipped_or_drop_the_role(tmp_path):
    ms = [m for m in trial_messages(audio=False) if m[0] not in (HAND, HEAD)]
    good = frame_pixels(0)
    for i in range(4):
        t = T0 + i * 100_000_000
        if i == 2:  # claims 8x6 rgb8 but carries 30 bytes
            ms.append((HAND, "sensor_msgs/msg/Image", t, lambda ts, t=t: image_msg(ts, t, good, "rgb8", data=np.zeros(30, np.uint8))))
        else:
            ms.append((HAND, "sensor_msgs/msg/Image", t, lambda ts, t=t: image_msg(ts, t, good, "rgb8")))
        ms.append((HEAD, "sensor_msgs/msg/CompressedImage", t, lambda ts, t=t: compressed_msg(ts, t, b"\xff\xd8\xff\xe0\x00\x10JFIF")))
    ms.append((WRENCH, "geometry_msgs/msg/WrenchStamped", T0 + 5, lambda ts: wrench_msg(ts, T0 + 5, [np.nan, 0, 0, 0, 0, 0])))
    with pytest.warns(RecordingWarning):
        rec = BagRecording(write_bag(tmp_path / "t.bag", ms))
    assert rec.streams["hand_rgb"].count == 3
    assert not rec.has("head_rgb")
    assert any("[" + HEAD + "]" in w and "all 4 messages failed" in w and "end-of-image" in w for w in rec.warnings)
    assert any("carries 30 bytes" in w for w in rec.warnings)
    assert any("NaN" in w for w in rec.warnings) and len(rec.wrench().values) == 200


def test_out_of_order_and_duplicate_stamps(tmp_path):
    ms = [m for m in trial_messages(audio=False) if m[0] != HAND]
    stamps = [T0 + 300_000_000, T0 + 100_000_000, T0 + 200_000_000, T0 + 200_000_000]
    for k, s in enumerate(stamps):  # bag times increase, header stamps do not
        ms.append((HAND, "sensor_msgs/msg/Image", T0 + k * 100_000_000, lambda ts, s=s, k=k: image_msg(ts, s, frame_pixels(k), "rgb8")))
    with pytest.warns(RecordingWarning):
        rec = BagRecording(write_bag(tmp_path / "t.bag", ms))
    assert rec.stamps("hand_rgb").tolist() == sorted(set(stamps))
    assert any("out of order" in w for w in rec.warnings) and any("1 duplicate stamps" in w for w in rec.warnings)
    frames = list(rec.images("hand_rgb"))
    assert [f.stamp_ns for f in frames] == sorted(set(stamps))
    assert [int(f.image[0, 0, 0]) for f in frames] == [10, 20, 0]  # the message behind each stamp


def test_header_stamp_zero_uses_bag_time(tmp_path):
    ms = [m for m in trial_messages(audio=False) if m[0] != HAND]
    ms.append((HAND, "sensor_msgs/msg/Image", T0 + 77, lambda ts: image_msg(ts, 0, frame_pixels(0), "rgb8")))
    rec = BagRecording(write_bag(tmp_path / "t.bag", ms))
    assert rec.stamps("hand_rgb").tolist() == [T0 + 77]


def test_metadata_counts_but_yields_none(tmp_path):
    path = write_bag(tmp_path / "t_mcap", trial_messages(audio=False), "mcap")
    # point the metadata at topics the storage does not have the messages of
    meta = path / "metadata.yaml"
    text = meta.read_text()
    mcap = next(path.glob("*.mcap"))
    ms = [m for m in trial_messages(audio=False) if m[0] == WRENCH]
    other = write_bag(tmp_path / "other_mcap", ms, "mcap")
    mcap.write_bytes(next(other.glob("*.mcap")).read_bytes())
    meta.write_text(text)
    with pytest.warns(RecordingWarning, match="metadata counts 20 messages but none came out"):
        rec = BagRecording(path)
    assert set(rec.streams) == {"wrench"}


def test_pcm_without_info_and_mp3_audio(tmp_path):
    import io

    import soundfile as sf

    ms = [m for m in trial_messages() if m[0] != AUDIO_INFO_TOPIC]
    with pytest.warns(RecordingWarning, match="no audio info"):
        clip = BagRecording(write_bag(tmp_path / "a.bag", ms)).audio()
    assert clip.rate == 16000 and clip.samples.shape[1] == 1

    tone = (0.5 * np.sin(np.arange(16000) * 2 * np.pi * 440 / 16000)).astype(np.float32)
    buf = io.BytesIO()
    sf.write(buf, tone, 16000, format="MP3")
    mp3 = buf.getvalue()
    cut = [mp3[: len(mp3) // 3], mp3[len(mp3) // 3 : 2 * len(mp3) // 3], mp3[2 * len(mp3) // 3 :]]
    ms = [m for m in trial_messages(audio=False)]
    ms.append((AUDIO_INFO_TOPIC, AUDIO_INFO, T0, lambda ts: audio_info_msg(ts, coding="mp3")))
    for i, part in enumerate(cut):
        ms.append((AUDIO, AUDIO_DATA_STAMPED, T0 + i * 333_000_000, lambda ts, i=i, p=part: audio_msg(ts, T0 + i * 333_000_000, p)))
    clip = BagRecording(write_bag(tmp_path / "m.bag", ms)).audio()
    assert clip.rate == 16000 and abs(len(clip.samples) - 16000) < 2000
    assert 0.2 < np.abs(clip.samples).max() <= 1.0
    assert clip.chunk_offsets[0] == 0 and clip.chunk_offsets[1] > 0


def test_find_recordings(tmp_path):
    (tmp_path / "x").mkdir()
    write_bag(tmp_path / "x" / "a.bag", trial_messages(duration_s=1, drop_s=0.5, audio=False))
    write_bag(tmp_path / "x" / "b_mcap", trial_messages(duration_s=1, drop_s=0.5, audio=False), "mcap")
    found = find_recordings([tmp_path / "x", tmp_path / "missing.bag"])
    assert found == [tmp_path / "x" / "a.bag", tmp_path / "x" / "b_mcap", tmp_path / "missing.bag"]


def test_force_step_ignores_transients():
    from slipviz.recordings.drop import force_step

    rng = np.random.default_rng(1)
    stamps = T0 + np.arange(300) * 10_000_000
    force = np.zeros((300, 6))
    force[:, 2] = -5.0 + rng.normal(0, 0.01, 300)
    force[80:90, 2] -= 2.0  # a 0.1 s bump of about 200 g while moving
    only_bump = force_step(stamps, force)
    assert only_bump is None
    force[200:, 2] += 1.0  # the object (about 100 g) leaves at 2.0 s
    onset, step, noise = force_step(stamps, force)
    assert abs((onset - T0) / 1e9 - 2.0) < 0.03 and step == pytest.approx(102, abs=5) and noise < 2
