"""Decoders on real typestore message objects: every encoding and every bad input."""

from __future__ import annotations

import io
import struct

import cv2
import numpy as np
import pytest
import soundfile as sf

from slipviz.recordings import decoders as dec
from slipviz.errors import DecodeError
from slipviz.recordings.typestore import ros2_typestore

TS = ros2_typestore()
T = TS.types


def _header(ns=5):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=1, nanosec=ns), frame_id="f")


def image(h, w, encoding, data: np.ndarray, step=None, bigendian=0):
    data = np.asarray(data).reshape(h, -1).view(np.uint8)
    step = step or data.shape[1]
    padded = np.full((h, step), 99, np.uint8)
    padded[:, : data.shape[1]] = data
    return T["sensor_msgs/msg/Image"](header=_header(), height=h, width=w, encoding=encoding, is_bigendian=bigendian, step=step, data=padded.reshape(-1))


def compressed(payload: bytes, fmt="jpeg"):
    return T["sensor_msgs/msg/CompressedImage"](header=_header(), format=fmt, data=np.frombuffer(payload, np.uint8))


RGB = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)


def test_header_stamp():
    assert dec.header_stamp_ns(image(4, 5, "rgb8", RGB)) == 1_000_000_005
    assert dec.header_stamp_ns(T["std_msgs/msg/String"](data="x")) == 0


@pytest.mark.parametrize("step", [None, 20])  # 20 = 15 bytes of pixels + 5 of row padding
def test_rgb8_and_bgr8_honour_step(step):
    out, enc = dec.decode_image(image(4, 5, "rgb8", RGB, step))
    assert enc == "rgb8" and out.shape == (4, 5, 3) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, RGB)
    out, _ = dec.decode_image(image(4, 5, "bgr8", RGB[:, :, ::-1].copy(), step))
    np.testing.assert_array_equal(out, RGB)


def test_mono8_becomes_three_channels():
    mono = np.arange(20, dtype=np.uint8).reshape(4, 5)
    out, _ = dec.decode_image(image(4, 5, "mono8", mono, step=8))
    assert out.shape == (4, 5, 3)
    np.testing.assert_array_equal(out[:, :, 1], mono)


def test_depth_16uc1_and_32fc1():
    mm = np.array([[0, 1000], [1500, 65535]], np.uint16)
    out, enc = dec.decode_image(image(2, 2, "16UC1", mm, step=6))
    assert out.dtype == np.float32 and np.isnan(out[0, 0]) and out[1, 0] == pytest.approx(1.5)
    big, _ = dec.decode_image(image(2, 2, "16UC1", mm.astype(">u2"), bigendian=1))
    np.testing.assert_array_equal(np.nan_to_num(big), np.nan_to_num(out))
    metres = np.array([[0.0, np.inf], [1.25, np.nan]], np.float32)
    out, enc = dec.decode_image(image(2, 2, "32FC1", metres))
    assert enc == "32FC1" and np.isnan(out[0, 0]) and np.isnan(out[0, 1]) and out[1, 0] == 1.25


def test_image_size_mismatch_and_bad_encoding():
    bad = T["sensor_msgs/msg/Image"](header=_header(), height=480, width=640, encoding="rgb8", is_bigendian=0, step=1920, data=np.zeros(30, np.uint8))
    with pytest.raises(DecodeError, match=r"claims 640x480 rgb8 .* carries 30 bytes"):
        dec.decode_image(bad)
    with pytest.raises(DecodeError, match="carries 30 bytes"):
        dec.check_image(bad)
    with pytest.raises(DecodeError, match="'yuv422' is not supported"):
        dec.decode_image(image(4, 5, "yuv422", RGB))
    with pytest.raises(DecodeError, match="step 10 is smaller"):
        dec.decode_image(T["sensor_msgs/msg/Image"](header=_header(), height=4, width=5, encoding="rgb8", is_bigendian=0, step=10, data=np.zeros(40, np.uint8)))


def test_compressed_jpeg_png_and_truncation():
    img = np.zeros((16, 16, 3), np.uint8)
    img[..., 0] = 200  # red in RGB
    ok, jpg = cv2.imencode(".jpg", img[:, :, ::-1])
    out, kind, raw = dec.decode_compressed_image(compressed(jpg.tobytes()))
    assert kind == "jpeg" and raw == jpg.tobytes() and out.shape == (16, 16, 3)
    assert out[..., 0].mean() > 180 and out[..., 2].mean() < 30
    ok, png = cv2.imencode(".png", img[:, :, ::-1])
    out, kind, raw = dec.decode_compressed_image(compressed(png.tobytes(), "png"))
    assert kind == "png" and raw is None
    np.testing.assert_array_equal(out, img)
    header_only = b"\xff\xd8\xff\xe0\x00\x10JFIF"
    for payload in (header_only, jpg.tobytes()[: len(jpg) // 2], png.tobytes()[:40], b"GIF89a....", b""):
        with pytest.raises(DecodeError):
            dec.decode_compressed_image(compressed(payload))
        with pytest.raises(DecodeError):
            dec.check_compressed_image(compressed(payload))


def test_compressed_depth():
    mm = np.array([[0, 1000], [2000, 3000]], np.uint16)
    ok, png = cv2.imencode(".png", mm)
    payload = struct.pack("<iff", 0, 0.0, 0.0) + png.tobytes()
    msg = compressed(payload, "16UC1; compressedDepth png")
    dec.check_compressed_image(msg)
    out, fmt = dec.decode_compressed_depth(msg)
    assert np.isnan(out[0, 0]) and out[1, 1] == pytest.approx(3.0) and "compressedDepth" in fmt
    with pytest.raises(DecodeError, match="shorter than its 12-byte header"):
        dec.decode_compressed_depth(compressed(b"\x00" * 8, "16UC1; compressedDepth png"))
    with pytest.raises(DecodeError, match="compressed depth image"):
        dec.decode_compressed_image(msg)
    # 32FC1: inverse depth quantised as depth = a / (v - b)
    a, b = 1000.0, -10.0
    depth = np.array([[0.5, 2.0]], np.float32)
    quant = (a / depth + b).astype(np.uint16)
    ok, png = cv2.imencode(".png", quant)
    out, _ = dec.decode_compressed_depth(compressed(struct.pack("<iff", 0, a, b) + png.tobytes(), "32FC1; compressedDepth png"))
    np.testing.assert_allclose(out, depth, rtol=1e-2)
    # the viewer's pass-through: a 16UC1 frame's PNG as it is; 32FC1 inverse depth must be decoded
    assert dec.compressed_payload(msg, depth=True) == ("png_depth", png_16 := payload[12:]) and png_16.startswith(b"\x89PNG")
    assert dec.compressed_payload(compressed(struct.pack("<iff", 0, a, b) + png.tobytes(), "32FC1; compressedDepth png"), depth=True) is None
    with pytest.raises(DecodeError):
        dec.compressed_payload(compressed(payload[:40], "16UC1; compressedDepth png"), depth=True)


def _wrench(*values):
    v = T["geometry_msgs/msg/Vector3"]
    return T["geometry_msgs/msg/WrenchStamped"](header=_header(), wrench=T["geometry_msgs/msg/Wrench"](force=v(*values[:3]), torque=v(*values[3:])))


def test_wrench():
    np.testing.assert_array_equal(dec.decode_wrench(_wrench(1.0, 2.0, 3.0, 4.0, 5.0, 6.0)), [1, 2, 3, 4, 5, 6])
    for bad in (np.nan, np.inf):
        with pytest.raises(DecodeError, match="NaN or infinite"):
            dec.decode_wrench(_wrench(0.0, bad, 0.0, 0.0, 0.0, 0.0))


def test_joint_state_and_gripper_command():
    js = T["sensor_msgs/msg/JointState"](header=_header(), name=["a", "hand_motor_joint"], position=np.array([0.1, 0.7]), velocity=np.zeros(0), effort=np.zeros(0))
    r = dec.decode_joint_state(js)
    assert r.names == ("a", "hand_motor_joint") and r.position.tolist() == [0.1, 0.7] and np.isnan(r.effort).all()
    with pytest.raises(DecodeError, match="2 names but 1 values"):
        dec.decode_joint_state(T["sensor_msgs/msg/JointState"](header=_header(), name=["a", "b"], position=np.array([0.1]), velocity=np.zeros(0), effort=np.zeros(0)))

    def point(pos):
        return T["trajectory_msgs/msg/JointTrajectoryPoint"](positions=np.array(pos), velocities=np.zeros(0), accelerations=np.zeros(0), effort=np.zeros(0), time_from_start=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0))

    traj = T["trajectory_msgs/msg/JointTrajectory"](header=_header(), joint_names=["x", "hand_motor_joint"], points=[point([0, 0.2]), point([0, 1.1])])
    assert dec.decode_gripper_command(traj, "hand_motor_joint") == 1.1
    with pytest.raises(DecodeError, match="does not command 'other'"):
        dec.decode_gripper_command(traj, "other")
    empty = T["trajectory_msgs/msg/JointTrajectory"](header=_header(), joint_names=["hand_motor_joint"], points=[])
    with pytest.raises(DecodeError, match="no points"):
        dec.decode_gripper_command(empty, "hand_motor_joint")


def test_audio_format_and_pcm():
    info = T["audio_common_msgs/msg/AudioInfo"](channels=2, sample_rate=44100, sample_format="S16LE", bitrate=0, coding_format="wave")
    fmt = dec.AudioFormat.from_info(info)
    assert fmt == dec.AudioFormat(2, 44100, "S16LE", "wave") and fmt.frame_bytes == 4
    pcm = np.array([[0, 16384], [-32768, 32767]], "<i2").tobytes()
    out = dec.decode_audio([pcm[:3], pcm[3:]], fmt)  # a chunk boundary inside a sample is fine
    assert out.dtype == np.float32 and out.shape == (2, 2)
    np.testing.assert_allclose(out, [[0, 0.5], [-1, 32767 / 32768]])
    f32 = np.array([0.25, -0.5], "<f4").tobytes()
    assert dec.decode_audio([f32], dec.AudioFormat(1, 16000, "F32LE")).ravel().tolist() == [0.25, -0.5]
    s32 = np.array([2**30], "<i4").tobytes()
    assert dec.decode_audio([s32], dec.AudioFormat(1, 16000, "S32LE"))[0, 0] == 0.5
    with pytest.raises(DecodeError, match="no bytes"):
        dec.decode_audio([], fmt)
    with pytest.raises(DecodeError, match="no bytes"):
        dec.decode_audio([b"", b""], fmt)
    with pytest.raises(DecodeError, match="less than one"):
        dec.decode_audio([b"\x01"], fmt)
    with pytest.raises(DecodeError, match="not supported"):
        dec.AudioFormat.from_info(T["audio_common_msgs/msg/AudioInfo"](channels=1, sample_rate=16000, sample_format="S24LE", bitrate=0, coding_format="wave"))
    with pytest.raises(DecodeError, match="0 channels"):
        dec.AudioFormat(0, 16000).validate()


def test_mp3_from_memory():
    tone = (0.5 * np.sin(np.arange(8000) * 2 * np.pi * 440 / 16000)).astype(np.float32)
    buf = io.BytesIO()
    sf.write(buf, tone, 16000, format="MP3")
    mp3 = buf.getvalue()
    out = dec.decode_audio([mp3[:500], mp3[500:]], dec.AudioFormat(1, 16000, coding_format="mp3"))
    assert out.shape[1] == 1 and abs(len(out) - 8000) < 1500 and 0.3 < np.abs(out).max() <= 1.0
    with pytest.raises(DecodeError, match="44100 Hz"):
        dec.decode_audio([mp3], dec.AudioFormat(1, 44100, coding_format="mp3"))
    with pytest.raises(DecodeError, match="MP3 audio"):
        dec.decode_audio([b"\x00" * 100], dec.AudioFormat(1, 16000, coding_format="mp3"))
    assert dec.audio_data_bytes(T["audio_common_msgs/msg/AudioData"](data=np.frombuffer(b"ab", np.uint8))) == b"ab"
