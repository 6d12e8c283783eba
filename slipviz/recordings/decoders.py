"""Pure decoders: deserialised rosbags messages -> numpy.

Each function takes a message object as rosbags deserialises it (attribute
access only, so any object with the same fields works) and either returns
numpy data in the conventions of types.py or raises DecodeError with a reason
a user can act on. Nothing here knows about files or topics.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from slipviz.errors import DecodeError

#: Raw image encodings we decode, with (dtype, channels).
_RAW_LAYOUTS: dict[str, tuple[str, int]] = {
    "rgb8": ("u1", 3),
    "bgr8": ("u1", 3),
    "rgba8": ("u1", 4),
    "bgra8": ("u1", 4),
    "mono8": ("u1", 1),
    "8UC1": ("u1", 1),
    "8UC3": ("u1", 3),
    "16UC1": ("u2", 1),
    "mono16": ("u2", 1),
    "32FC1": ("f4", 1),
}
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")

_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_COMPRESSED_DEPTH_HEADER = 12  # ROS compressed_depth_image_transport: int32 format + 2 float32 quantisation params


def stamp_ns(stamp) -> int:
    """builtin_interfaces/Time (sec + nanosec) as int64 nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def header_stamp_ns(msg) -> int:
    """Header stamp of a message in ns, 0 when it has no header or the stamp is unset."""
    header = getattr(msg, "header", None)
    if header is None:
        return 0
    return stamp_ns(header.stamp)


def _bytes_of(data) -> np.ndarray:
    """Message `data` (numpy uint8 array, bytes or list) as a flat uint8 array without copying when possible."""
    if isinstance(data, np.ndarray):
        return data.view(np.uint8).reshape(-1)
    return np.frombuffer(bytes(data), dtype=np.uint8)


def _depth_to_metres(raw: np.ndarray, encoding: str) -> np.ndarray:
    if raw.dtype == np.float32:
        depth = raw.astype(np.float32, copy=True)
        depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
        return depth
    depth = raw.astype(np.float32) / 1000.0  # 16UC1 is millimetres
    depth[raw == 0] = np.nan  # 0 means "no reading" on every RGB-D driver
    return depth


def decode_image(msg) -> tuple[np.ndarray, str]:
    """sensor_msgs/Image -> (RGB uint8 (h, w, 3) or depth float32 metres (h, w), encoding).

    Honours `step` (row padding) and `is_bigendian`; rejects data whose size does
    not match height * step.
    """
    encoding = str(msg.encoding)
    if encoding not in _RAW_LAYOUTS:
        raise DecodeError(
            f"image encoding {encoding!r} is not supported (use one of {', '.join(_RAW_LAYOUTS)})"
        )
    dtype_code, channels = _RAW_LAYOUTS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise DecodeError(f"image has no pixels ({width}x{height})")
    itemsize = np.dtype(dtype_code).itemsize
    row_bytes = width * channels * itemsize
    if step < row_bytes:
        raise DecodeError(f"image step {step} is smaller than a {width}-pixel {encoding} row ({row_bytes} bytes)")
    data = _bytes_of(msg.data)
    if data.size != height * step:
        raise DecodeError(
            f"image claims {width}x{height} {encoding} (height*step = {height * step} bytes) "
            f"but carries {data.size} bytes"
        )
    order = ">" if int(getattr(msg, "is_bigendian", 0)) else "<"
    rows = data.reshape(height, step)[:, :row_bytes]
    pixels = np.ascontiguousarray(rows).view(order + dtype_code if itemsize > 1 else dtype_code)
    pixels = pixels.reshape(height, width, channels)
    if encoding in DEPTH_ENCODINGS:
        return _depth_to_metres(pixels[:, :, 0].astype(pixels.dtype.newbyteorder("=")), encoding), encoding
    if channels == 1:
        return np.repeat(pixels, 3, axis=2), encoding
    if encoding.startswith("bgr"):
        pixels = pixels[:, :, 2::-1]
    return np.ascontiguousarray(pixels[:, :, :3]), encoding


def _check_complete(payload: bytes) -> str:
    """Container kind of a compressed payload; DecodeError when it is cut short."""
    if payload.startswith(_JPEG_MAGIC):
        if not payload.rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise DecodeError(f"JPEG payload of {len(payload)} bytes has no end-of-image marker (truncated)")
        return "jpeg"
    if payload.startswith(_PNG_MAGIC):
        if b"IEND" not in payload[-16:]:
            raise DecodeError(f"PNG payload of {len(payload)} bytes has no IEND chunk (truncated)")
        return "png"
    raise DecodeError(f"payload of {len(payload)} bytes is neither JPEG nor PNG")


def check_compressed_image(msg) -> None:
    """Cheap validity check without decoding pixels (used while indexing a bag)."""
    fmt = str(msg.format)
    payload = _bytes_of(msg.data).tobytes()
    if "compressedDepth" in fmt:
        payload = payload[_COMPRESSED_DEPTH_HEADER:]
    _check_complete(payload)


def check_image(msg) -> None:
    """Cheap validity check of a raw Image (encoding and size) without decoding pixels."""
    encoding = str(msg.encoding)
    if encoding not in _RAW_LAYOUTS:
        raise DecodeError(f"image encoding {encoding!r} is not supported")
    size = _bytes_of(msg.data).size
    if size != int(msg.height) * int(msg.step) or size == 0:
        raise DecodeError(
            f"image claims {msg.width}x{msg.height} {encoding} (height*step = {int(msg.height) * int(msg.step)} bytes) "
            f"but carries {size} bytes"
        )


def _imdecode(payload: bytes, flags: int) -> np.ndarray:
    import cv2

    image = cv2.imdecode(np.frombuffer(payload, np.uint8), flags)
    if image is None or image.size == 0:
        raise DecodeError(f"compressed payload of {len(payload)} bytes could not be decoded")
    return image


def decode_compressed_image(msg) -> tuple[np.ndarray, str, bytes | None]:
    """sensor_msgs/CompressedImage (jpeg/png) -> (RGB uint8 (h, w, 3), kind, JPEG bytes or None)."""
    import cv2

    fmt = str(msg.format)
    if "compressedDepth" in fmt:
        raise DecodeError(f"format {fmt!r} is a compressed depth image; decode it as depth")
    payload = _bytes_of(msg.data).tobytes()
    kind = _check_complete(payload)
    image = _imdecode(payload, cv2.IMREAD_COLOR)
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    rgb = np.ascontiguousarray(image[:, :, 2::-1])  # OpenCV gives BGR
    return rgb, kind, (payload if kind == "jpeg" else None)


def compressed_payload(msg, depth: bool) -> tuple[str, bytes] | None:
    """A CompressedImage's bytes as they can be shown without decoding: ("jpeg", JPEG) or, for a
    16UC1 compressedDepth frame, ("png_depth", its PNG in millimetres); None when it must be decoded
    (colour PNG, 32FC1 inverse depth). DecodeError when cut short, as the decoders say it."""
    fmt = str(msg.format)
    payload = _bytes_of(msg.data).tobytes()
    if depth:
        if "compressedDepth" not in fmt or (fmt.split(";")[0].strip() or "16UC1") != "16UC1":
            return None
        payload = payload[_COMPRESSED_DEPTH_HEADER:]
        return ("png_depth", payload) if _check_complete(payload) == "png" else None
    if "compressedDepth" in fmt:
        raise DecodeError(f"format {fmt!r} is a compressed depth image; decode it as depth")
    return ("jpeg", payload) if _check_complete(payload) == "jpeg" else None


def decode_compressed_depth(msg) -> tuple[np.ndarray, str]:
    """compressedDepth (12-byte header + PNG, e.g. "16UC1; compressedDepth png") -> float32 metres."""
    import cv2

    fmt = str(msg.format)
    encoding = fmt.split(";")[0].strip() or "16UC1"
    if encoding not in DEPTH_ENCODINGS:
        raise DecodeError(f"compressed depth format {fmt!r} is not supported (16UC1 or 32FC1)")
    data = _bytes_of(msg.data).tobytes()
    if len(data) <= _COMPRESSED_DEPTH_HEADER:
        raise DecodeError(f"compressed depth payload of {len(data)} bytes is shorter than its 12-byte header")
    header, payload = data[:_COMPRESSED_DEPTH_HEADER], data[_COMPRESSED_DEPTH_HEADER:]
    _check_complete(payload)
    raw = _imdecode(payload, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise DecodeError(f"compressed depth image has {raw.shape[2]} channels, expected 1")
    if encoding == "32FC1":
        # compressed_depth_image_transport stores inverse depth quantised as uint16: depth = a / (v - b)
        _, depth_a, depth_b = np.frombuffer(header, dtype="<i4,<f4,<f4", count=1)[0]
        v = raw.astype(np.float32)
        with np.errstate(divide="ignore"):
            depth = np.where(raw > 0, depth_a / (v - depth_b), np.nan).astype(np.float32)
        return _depth_to_metres(depth, encoding), fmt
    return _depth_to_metres(raw.astype(np.uint16), encoding), fmt


def decode_wrench(msg) -> np.ndarray:
    """geometry_msgs/WrenchStamped (or Wrench) -> float64 (6,): fx fy fz tx ty tz."""
    wrench = getattr(msg, "wrench", msg)
    values = np.array(
        [wrench.force.x, wrench.force.y, wrench.force.z, wrench.torque.x, wrench.torque.y, wrench.torque.z],
        dtype=np.float64,
    )
    if not np.all(np.isfinite(values)):
        raise DecodeError("wrench holds NaN or infinite values")
    return values


@dataclass(frozen=True)
class JointReading:
    names: tuple[str, ...]
    position: np.ndarray  # float64 (j,), NaN where the message left it out
    effort: np.ndarray


def decode_joint_state(msg) -> JointReading:
    """sensor_msgs/JointState -> names, position, effort (missing arrays become NaN)."""
    names = tuple(str(n) for n in msg.name)
    if not names:
        raise DecodeError("joint state names no joints")

    def column(values) -> np.ndarray:
        arr = np.asarray(values, dtype=np.float64).reshape(-1)
        if arr.size == 0:
            return np.full(len(names), np.nan)
        if arr.size != len(names):
            raise DecodeError(f"joint state has {len(names)} names but {arr.size} values")
        return arr

    return JointReading(names, column(msg.position), column(msg.effort))


def decode_gripper_command(msg, joint: str) -> float:
    """trajectory_msgs/JointTrajectory -> target (last point) position of `joint` [rad]."""
    names = [str(n) for n in msg.joint_names]
    if joint not in names:
        raise DecodeError(f"trajectory does not command {joint!r} (joints: {', '.join(names) or 'none'})")
    if not msg.points:
        raise DecodeError("trajectory has no points")
    positions = np.asarray(msg.points[-1].positions, dtype=np.float64).reshape(-1)
    j = names.index(joint)
    if positions.size <= j or not np.isfinite(positions[j]):
        raise DecodeError(f"trajectory's last point has no finite position for {joint!r}")
    return float(positions[j])


# --- audio -----------------------------------------------------------------

_PCM_FORMATS: dict[str, tuple[str, float]] = {
    "S16LE": ("<i2", 32768.0),
    "S16BE": (">i2", 32768.0),
    "S32LE": ("<i4", 2147483648.0),
    "S32BE": (">i4", 2147483648.0),
    "F32LE": ("<f4", 1.0),
    "F32BE": (">f4", 1.0),
    "U8": ("u1", 128.0),
    "S8": ("i1", 128.0),
}


#: bounds of a real microphone: 1 kHz (nothing below is audio) to 768 kHz (the fastest ADCs sold), up to 64 channels
MIN_SAMPLE_RATE = 1_000
MAX_SAMPLE_RATE = 768_000
MAX_AUDIO_CHANNELS = 64


@dataclass(frozen=True)
class AudioFormat:
    channels: int
    sample_rate: int
    sample_format: str = "S16LE"
    coding_format: str = "wave"  # wave (raw PCM) or mp3

    @classmethod
    def from_info(cls, msg) -> "AudioFormat":
        """audio_common_msgs/AudioInfo -> AudioFormat; DecodeError on impossible values."""
        fmt = cls(
            channels=int(msg.channels),
            sample_rate=int(msg.sample_rate),
            sample_format=str(msg.sample_format or "S16LE").upper(),
            coding_format=str(msg.coding_format or "wave").lower(),
        )
        fmt.validate()
        return fmt

    def validate(self) -> None:
        # physics, not taste: buffers are sized from these numbers, so an absurd header must stop here
        if not (1 <= self.channels <= MAX_AUDIO_CHANNELS) or not (MIN_SAMPLE_RATE <= self.sample_rate <= MAX_SAMPLE_RATE):
            raise DecodeError(
                f"audio info has {self.channels} channels at {self.sample_rate} Hz "
                f"(expected 1..{MAX_AUDIO_CHANNELS} channels at {MIN_SAMPLE_RATE}..{MAX_SAMPLE_RATE} Hz)"
            )
        if self.coding_format not in ("wave", "raw", "pcm", "mp3"):
            raise DecodeError(f"audio coding {self.coding_format!r} is not supported (wave or mp3)")
        if self.coding_format != "mp3" and self.sample_format not in _PCM_FORMATS:
            raise DecodeError(
                f"audio sample format {self.sample_format!r} is not supported ({', '.join(_PCM_FORMATS)})"
            )

    @property
    def frame_bytes(self) -> int:
        """Bytes per multi-channel PCM frame (0 for MP3)."""
        if self.coding_format == "mp3":
            return 0
        return np.dtype(_PCM_FORMATS[self.sample_format][0]).itemsize * self.channels


def audio_data_bytes(msg) -> bytes:
    """Payload of AudioData or AudioDataStamped."""
    inner = getattr(msg, "audio", msg)
    return _bytes_of(inner.data).tobytes()


def decode_audio(chunks: list[bytes], fmt: AudioFormat) -> np.ndarray:
    """Concatenated audio chunks -> float32 (n, channels) in [-1, 1]."""
    fmt.validate()
    data = b"".join(chunks)
    if not data:
        raise DecodeError("audio stream holds no bytes")
    if fmt.coding_format == "mp3":
        return _decode_mp3(data, fmt)
    dtype, scale = _PCM_FORMATS[fmt.sample_format]
    frame = fmt.frame_bytes
    usable = len(data) - len(data) % frame
    if usable == 0:
        raise DecodeError(f"audio holds {len(data)} bytes, less than one {fmt.sample_format} frame")
    samples = np.frombuffer(data[:usable], dtype=dtype).astype(np.float32)
    if fmt.sample_format == "U8":
        samples -= 128.0
    samples /= scale
    return np.clip(samples, -1.0, 1.0).reshape(-1, fmt.channels)


def _decode_mp3(data: bytes, fmt: AudioFormat) -> np.ndarray:
    import soundfile as sf

    try:
        samples, rate = sf.read(io.BytesIO(data), dtype="float32", always_2d=True)
    except (sf.LibsndfileError, RuntimeError, TypeError) as exc:
        raise DecodeError(f"MP3 audio of {len(data)} bytes could not be decoded ({exc})") from None
    if samples.size == 0:
        raise DecodeError("MP3 audio decoded to no samples")
    if rate != fmt.sample_rate:
        raise DecodeError(f"MP3 stream is {rate} Hz but audio info says {fmt.sample_rate} Hz")
    if samples.shape[1] != fmt.channels:
        if samples.shape[1] == 1:
            samples = np.repeat(samples, fmt.channels, axis=1)
        else:
            raise DecodeError(f"MP3 stream has {samples.shape[1]} channels but audio info says {fmt.channels}")
    return np.ascontiguousarray(samples)
