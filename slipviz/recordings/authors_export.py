"""Writers of the authors' recording layouts (REFERENCE.md section 2).

Used by the tests and by ``slipviz synth --format authors``: a trial folder
``<trial>/data/`` and the synchronised 10 Hz table, both as
:mod:`slipviz.recordings.authors` reads them. Every file is written atomically
(temp file in the same folder, fsync, ``os.replace``), so an interrupted export
never leaves a half-written CSV or PNG behind under its final name.
"""

from __future__ import annotations

import csv
import io
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Literal, Sequence

import cv2
import numpy as np
import soundfile

from slipviz.errors import RecordingError
from slipviz.recordings.authors import DEPTH_ROLE, HAND_ROLE
from slipviz.recordings.types import Recording
from slipviz.atomic import atomic_write_bytes

#: 8-bit depth PNGs map 0..255 to 0..DEFAULT_DEPTH_RANGE_M metres (the reader uses the same default).
DEFAULT_DEPTH_RANGE_M = 5.0
DATETIME_FORMAT = "%Y-%m-%d %H:%M:%S.%f"  # what str(datetime) wrote in the authors' logs
#: Samples per line of the Microphone.csv chunk log (0.1 s at 44.1 kHz).
DEFAULT_MIC_CHUNK = 4410




def _csv_bytes(header: Sequence[str], rows: Sequence[Sequence[object]]) -> bytes:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buf.getvalue().encode("utf-8")


def _as_utc(start: datetime | str) -> datetime:
    if isinstance(start, str):
        start = datetime.fromisoformat(start)
    # naive datetimes are UTC on both sides (writer and reader), so round trips are exact
    return start.replace(tzinfo=timezone.utc) if start.tzinfo is None else start.astimezone(timezone.utc)


def _datetime_text(start: datetime | None, t_s: float) -> str:
    if start is None:
        return ""
    return (start + timedelta(microseconds=round(t_s * 1e6))).strftime(DATETIME_FORMAT)


def _timegap_text(t_s: float) -> str:
    return repr(round(float(t_s), 9))


def _png(image: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", image)
    if not ok:  # pragma: no cover - cv2 only fails on unsupported dtypes, checked by callers
        raise ValueError(f"cannot encode a {image.dtype} {image.shape} image as PNG")
    return buf.tobytes()


def depth_to_png_array(depth_m: np.ndarray, depth_png: Literal["uint16", "uint8"], depth_range_m: float) -> np.ndarray:
    """Metres -> the PNG's integers: uint16 millimetres, or uint8 0..255 over 0..depth_range_m. NaN -> 0."""
    depth = np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0)
    if depth_png == "uint16":
        return np.clip(np.rint(depth * 1000.0), 0, 65535).astype(np.uint16)
    return np.clip(np.rint(depth / depth_range_m * 255.0), 0, 255).astype(np.uint8)


def write_trial_folder(
    out_dir: Path | str,
    *,
    hand_frames: Sequence[tuple[float, np.ndarray]],
    depth_frames: Sequence[tuple[float, np.ndarray]],
    weight: tuple[np.ndarray, np.ndarray],
    audio: tuple[np.ndarray, int] | None,
    drop_start_s: float | None,
    drop_end_s: float | None,
    start_datetime: datetime | str | None,
    drop_format: Literal["timegap", "datetime"] = "timegap",
    depth_png: Literal["uint16", "uint8"] = "uint16",
    depth_range_m: float = DEFAULT_DEPTH_RANGE_M,
    microphone_log: bool = True,
    mic_chunk: int = DEFAULT_MIC_CHUNK,
    audio_start_s: float = 0.0,
) -> Path:
    """Write one trial in the authors' layout under ``out_dir/data/``; returns ``out_dir``.

    hand_frames: (seconds since start, RGB uint8 (h, w, 3)); stored as cv2 does, BGR on disk.
    depth_frames: (seconds since start, float32 metres (h, w), NaN = no reading).
    weight: (seconds array, grams array) for hand_weight.csv.
    audio: (float32 (n, channels) in [-1, 1], rate) for sound/output.wav as int16, or None.
    start_datetime: wall clock of t = 0 (naive = UTC); None writes no datetime column,
    so readers fall back to timegaps from an epoch-0 start. drop_format picks whether
    drop_time.csv holds timegaps or datetimes. audio_start_s: stamp of the WAV's first
    sample (Microphone.csv carries it; without the log readers assume 0).
    """
    trial = Path(out_dir)
    data = trial / "data"
    start = None if start_datetime is None else _as_utc(start_datetime)
    if drop_format == "datetime" and start is None:
        raise RecordingError(trial, "drop_format='datetime' needs a start_datetime", "pass start_datetime")

    def stamp_cols(t_s: float) -> list[str]:
        return ([_datetime_text(start, t_s)] if start is not None else []) + [_timegap_text(t_s)]

    time_header = (["datetime"] if start is not None else []) + ["timegap"]

    hand_rows = []
    for frame_id, (t_s, rgb) in enumerate(hand_frames):
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise RecordingError(trial, f"hand frame {frame_id} is {rgb.dtype} {rgb.shape}", "give RGB uint8 (h, w, 3)")
        atomic_write_bytes(data / "img" / "hand" / f"{frame_id}.png", _png(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)))
        hand_rows.append([frame_id, *stamp_cols(t_s)])
    atomic_write_bytes(data / "hand.csv", _csv_bytes(["id", *time_header], hand_rows))

    depth_rows = []
    for frame_id, (t_s, depth_m) in enumerate(depth_frames):
        pixels = depth_to_png_array(depth_m, depth_png, depth_range_m)
        atomic_write_bytes(data / "img" / "d" / f"{frame_id}.png", _png(pixels))
        depth_rows.append([frame_id, *stamp_cols(t_s)])
    atomic_write_bytes(data / "depth.csv", _csv_bytes(["id", *time_header], depth_rows))

    weight_t, weight_g = (np.asarray(a, np.float64) for a in weight)
    weight_rows = [[repr(float(g)), *stamp_cols(t)] for t, g in zip(weight_t, weight_g)]
    atomic_write_bytes(data / "hand_weight.csv", _csv_bytes(["weight", *time_header], weight_rows))

    if audio is not None:
        samples, rate = audio
        samples = np.asarray(samples, np.float32)
        if samples.ndim == 1:
            samples = samples[:, None]
        buf = io.BytesIO()
        soundfile.write(buf, np.clip(samples, -1.0, 1.0), int(rate), subtype="PCM_16", format="WAV")
        atomic_write_bytes(data / "sound" / "output.wav", buf.getvalue())
        if microphone_log:
            # one line per chunk, stamped at the chunk's first sample; `samples` is an extra
            # column the reader must tolerate (the real file's columns are undocumented)
            offsets = range(0, len(samples), mic_chunk)
            rows = [[i, *stamp_cols(audio_start_s + off / rate), min(mic_chunk, len(samples) - off)] for i, off in enumerate(offsets)]
            atomic_write_bytes(data / "Microphone.csv", _csv_bytes(["index", *time_header, "samples"], rows))

    if drop_start_s is not None or drop_end_s is not None:

        def drop_text(t_s: float | None) -> str:
            if t_s is None:
                return ""
            return _datetime_text(start, t_s) if drop_format == "datetime" else _timegap_text(t_s)

        atomic_write_bytes(
            data / "drop_time.csv",
            _csv_bytes(["index", "drop_end", "drop_start"], [[0, drop_text(drop_end_s), drop_text(drop_start_s)]]),
        )
    return trial


def write_recording_as_trial_folder(
    recording: Recording,
    out_dir: Path | str,
    *,
    depth_png: Literal["uint16", "uint8"] = "uint16",
    release_window_s: float = 0.5,
) -> Path:
    """Export any Recording (a bag, a generated trial) in the authors' folder layout.

    Times become seconds since meta.start_ns; the wall clock of the start goes into the
    datetime columns. drop_end is drop_start + release_window_s (the protocol's 500 ms).
    """
    meta = recording.meta
    start = datetime(1970, 1, 1, tzinfo=timezone.utc) + timedelta(microseconds=meta.start_ns // 1000)
    start_ns = (meta.start_ns // 1000) * 1000  # the datetime columns hold microseconds

    def rel(stamp_ns: int) -> float:
        return (stamp_ns - start_ns) / 1e9

    hand = [(rel(f.stamp_ns), f.image) for f in recording.images(HAND_ROLE)] if recording.has(HAND_ROLE) else []
    depth = [(rel(f.stamp_ns), f.image) for f in recording.images(DEPTH_ROLE)] if recording.has(DEPTH_ROLE) else []
    weight = recording.weight()
    audio = recording.audio() if recording.has("audio") else None
    drop_s = None if meta.drop_ns is None else rel(meta.drop_ns)
    return write_trial_folder(
        out_dir,
        hand_frames=hand,
        depth_frames=depth,
        weight=(np.array([rel(int(t)) for t in weight.stamps_ns]), weight.values),
        audio=None if audio is None or len(audio.samples) == 0 else (audio.samples, audio.rate),
        audio_start_s=0.0 if audio is None else rel(audio.start_ns),
        drop_start_s=drop_s,
        drop_end_s=None if drop_s is None else drop_s + release_window_s,
        start_datetime=start,
        depth_png=depth_png,
    )


def _cell(value: float, fmt: str) -> str:
    return "" if not np.isfinite(value) else format(value, fmt)


def write_synced_table(
    path: Path | str,
    *,
    mfcc: np.ndarray,
    depth_id: np.ndarray,
    hand_id: np.ndarray,
    weight: np.ndarray,
    data_dir: Sequence[str],
    t_s: np.ndarray,
    label: np.ndarray,
    ids: np.ndarray | None = None,
) -> Path:
    """Write the synchronised 10 Hz table (one row per sample) as the authors laid it out.

    mfcc is (n, 13) or (n, 16) -> columns mfcc00..; ids < 0 and NaN weights become empty cells.
    """
    path = Path(path)
    mfcc = np.asarray(mfcc, np.float32)
    n = len(mfcc)
    if mfcc.ndim != 2:
        raise RecordingError(path, f"mfcc has shape {mfcc.shape}", "give an (n, 13) or (n, 16) array")
    columns = {
        "depth_id": np.asarray(depth_id), "hand_id": np.asarray(hand_id), "weight": np.asarray(weight, np.float64),
        "data_dir": np.asarray(data_dir, dtype=str), "t_s": np.asarray(t_s, np.float64), "label": np.asarray(label),
    }
    for name, column in columns.items():
        if len(column) != n:
            raise RecordingError(path, f"{name} has {len(column)} rows, mfcc has {n}", "give arrays of one length")
    ids = np.arange(n) if ids is None else np.asarray(ids)
    header = ["id", *(f"mfcc{k:02d}" for k in range(mfcc.shape[1])), "cur_depth_id", "cur_hand_id",
              "cur_hand_weight", "data_dir", "now_timegap", "label"]
    rows = []
    for i in range(n):
        rows.append([
            int(ids[i]),
            *(format(float(v), ".9g") for v in mfcc[i]),  # 9 digits: float32 survives the round trip
            "" if columns["depth_id"][i] < 0 else int(columns["depth_id"][i]),
            "" if columns["hand_id"][i] < 0 else int(columns["hand_id"][i]),
            _cell(float(columns["weight"][i]), ".17g"),
            columns["data_dir"][i],
            _cell(float(columns["t_s"][i]), ".17g"),
            int(columns["label"][i]),
        ])
    atomic_write_bytes(path, _csv_bytes(header, rows))
    return path
