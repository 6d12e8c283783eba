"""The authors' own recording formats as sources (REFERENCE.md section 2).

Two layouts:

- A trial folder ``<trial>/data/``: hand.csv and depth.csv (id, datetime, timegap),
  hand_weight.csv (weight, datetime, timegap), sound/output.wav, an optional
  Microphone.csv, drop_time.csv (index, drop_end, drop_start) and the frames
  img/hand/<id>.png and img/d/<id>.png. :class:`AuthorsTrialFolder` serves it
  through the :class:`~slipviz.recordings.types.Recording` protocol.
- The synchronised 10 Hz table CSV: :func:`read_authors_table`.

Choices (the layout is undocumented; these are ours):

- Stamps: a row's ``datetime`` (wall clock, naive = UTC) when it parses, else the
  trial start plus its ``timegap``. The trial start is ``datetime - timegap`` of the
  first hand.csv row that has both, or 0 ns when no file carries datetimes.
- Drop: ``drop_start`` is the release (the gripper-open moment, label 1 from
  there for 0.5 s); ``drop_end`` is kept as :attr:`AuthorsTrialFolder.drop_end_ns`.
  Cells may be timegaps (seconds), epoch seconds or datetimes.
- Hand PNGs are BGR on disk (cv2) and come back RGB. Depth PNGs: uint16 are
  millimetres -> metres; uint8 map 0..255 to 0..``depth_range_m`` (default 5 m,
  the Xtion's useful range); 0 means no reading -> NaN.
- Microphone.csv: read as a chunk log (datetime / timegap per chunk, other columns
  ignored); the WAV starts at the first chunk stamp, or at the trial start
  without the log. Chunk offsets follow the stamps at the WAV's sample rate.
- There is no wrench: :meth:`AuthorsTrialFolder.wrench` is empty and
  :meth:`AuthorsTrialFolder.weight` returns hand_weight.csv.
"""

from __future__ import annotations

import csv
import hashlib
import re
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Callable, Iterator, Sequence

import cv2
import numpy as np
import soundfile

from slipviz.recordings import decoders as dec
from slipviz.errors import RecordingError, warn
from slipviz.recordings.messages import kind_of
from slipviz.recordings.types import (
    OBJECTS,
    AudioClip,
    ImageFrame,
    JointSeries,
    ScalarSeries,
    StreamInfo,
    TrialMeta,
    WrenchSeries,
)

DEFAULT_DEPTH_RANGE_M = 5.0
#: The two cameras the authors' format stores: the hand camera and the head depth camera.
HAND_ROLE = "hand_rgb"
DEPTH_ROLE = "head_depth"
#: Stamps of a WAV without Microphone.csv: one synthetic chunk per 0.1 s.
_SYNTHETIC_CHUNK_S = 0.1
#: Cells above this many seconds are epoch times, not timegaps since the start (~3 years).
_EPOCH_SECONDS_MIN = 1e8
#: drop_end without drop_start: the protocol stops recording 0.5 s after the gripper opens.
_DROP_END_AFTER_RELEASE_S = 0.5

_DATETIME = re.compile(
    r"^(\d{4})-(\d{2})-(\d{2})[T ](\d{2}):(\d{2}):(\d{2})(?:[.,](\d+))?\s*(Z|[+-]\d{2}:?\d{2})?$"
)
_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


# --------------------------------------------------------------------------- time cells


def parse_datetime_ns(text: str) -> int | None:
    """'2020-09-15 14:22:31.123456', ISO 8601 (T, Z, offsets, up to ns digits) -> int ns; None if not one."""
    match = _DATETIME.match(text.strip())
    if not match:
        return None
    year, month, day, hour, minute, second, frac, zone = match.groups()
    tz = timezone.utc
    if zone and zone != "Z":
        sign = -1 if zone[0] == "-" else 1
        digits = zone[1:].replace(":", "")
        tz = timezone(sign * timedelta(hours=int(digits[:2]), minutes=int(digits[2:])))
    try:
        whole = datetime(int(year), int(month), int(day), int(hour), int(minute), int(second), tzinfo=tz)
    except ValueError:
        return None
    delta = whole - _EPOCH
    ns = (delta.days * 86_400 + delta.seconds) * 1_000_000_000
    if frac:
        ns += int((frac + "000000000")[:9])
    return ns


def _float(text: str) -> float | None:
    try:
        value = float(text)
    except ValueError:
        return None
    return value if np.isfinite(value) else None


def _time_cell_ns(text: str, start_ns: int) -> int | None:
    """A drop_time cell: timegap seconds, epoch seconds or a datetime -> int ns."""
    value = _float(text)
    if value is not None:
        if value >= _EPOCH_SECONDS_MIN:
            return int(round(value * 1e9))
        return start_ns + int(round(value * 1e9))
    return parse_datetime_ns(text)


# --------------------------------------------------------------------------- CSV plumbing


@dataclass
class _Csv:
    path: Path
    header: list[str]
    rows: list[tuple[int, dict[str, str]]]  # (line number, column -> cell)
    broken: list[str] = field(default_factory=list)  # "line N: why"

    def has(self, column: str) -> bool:
        return column in self.header


def _read_csv(path: Path) -> _Csv:
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise RecordingError(path, "file is empty", "re-export it with a header line")
            header = [h.strip().lower() for h in header]
            rows: list[tuple[int, dict[str, str]]] = []
            broken: list[str] = []
            for cells in reader:
                if not cells or all(not c.strip() for c in cells):
                    continue
                if len(cells) != len(header):
                    broken.append(f"line {reader.line_num}: {len(cells)} cells, header has {len(header)}")
                    continue
                rows.append((reader.line_num, {h: c.strip() for h, c in zip(header, cells)}))
    except UnicodeDecodeError:
        raise RecordingError(path, "file is not UTF-8 text", "give the CSV file itself") from None
    except csv.Error as exc:
        raise RecordingError(path, f"not a readable CSV ({exc})", "fix or re-export the file") from None
    return _Csv(path, header, rows, broken)


def _report_broken(table: _Csv, warnings_out: list[str], extra: list[str]) -> None:
    bad = table.broken + extra
    if bad:
        warnings_out.append(
            warn(table.path, f"{len(bad)} broken row(s) skipped (first: {bad[0]})", "fix those rows to keep them")
        )


def _row_stamp(row: dict[str, str], start_ns: int) -> int | None:
    stamp = parse_datetime_ns(row.get("datetime", ""))
    if stamp is not None:
        return stamp
    gap = _float(row.get("timegap", ""))
    return None if gap is None else start_ns + int(round(gap * 1e9))


def is_authors_trial_folder(path: Path | str) -> bool:
    """True for ``<trial>`` or ``<trial>/data`` holding hand.csv (cheap: for source dispatch)."""
    path = Path(path)
    return (path / "data" / "hand.csv").is_file() or (path.name == "data" and (path / "hand.csv").is_file())


def find_trial_folders(root: Path | str) -> list[Path]:
    """Every trial folder at or below `root`, sorted by path (the authors kept one folder per trial)."""
    root = Path(root)
    if is_authors_trial_folder(root):
        return [root.parent if root.name == "data" else root]
    return sorted(hand.parent.parent for hand in root.rglob("data/hand.csv"))


def _trial_start_ns(hand: _Csv) -> int:
    for _, row in hand.rows:
        stamp, gap = parse_datetime_ns(row.get("datetime", "")), _float(row.get("timegap", ""))
        if stamp is not None and gap is not None:
            return stamp - int(round(gap * 1e9))
    for _, row in hand.rows:  # datetimes without timegaps: the first one is the start
        stamp = parse_datetime_ns(row.get("datetime", ""))
        if stamp is not None:
            return stamp
    return 0


def _sorted_unique(stamps: list[int], payload: list) -> tuple[np.ndarray, list]:
    """Sort by stamp and drop repeated stamps (first kept), as the protocol's series are."""
    if not stamps:
        return np.zeros(0, np.int64), []
    arr = np.asarray(stamps, np.int64)
    order = np.argsort(arr, kind="stable")
    arr = arr[order]
    keep = np.concatenate([[True], np.diff(arr) > 0])
    return arr[keep], [payload[i] for i, k in zip(order, keep) if k]


def _frame_files(folder: Path) -> dict[int, Path]:
    """PNG files of a frame folder by integer id (tolerates zero padding like 000012.png)."""
    files: dict[int, Path] = {}
    if folder.is_dir():
        for entry in folder.iterdir():
            if entry.suffix.lower() == ".png" and entry.stem.isdigit():
                files.setdefault(int(entry.stem), entry)
    return files


def _frame_id(text: str) -> int | None:
    value = _float(text)
    if value is None or value < 0 or value != int(value):
        return None
    return int(value)


# --------------------------------------------------------------------------- names


_OBJECT_ALIASES = {
    "cracker": "cracker_box", "crackerbox": "cracker_box", "box": "cracker_box", "cookie": "cookies",
    "cookies": "cookies", "toy": "furry_toy", "furry": "furry_toy", "doll": "furry_toy", "book": "book",
    "cup": "metal_cup", "metal": "metal_cup", "plate": "plastic_plate", "dish": "plastic_plate",
    "eraser": "eraser", "bottle": "plastic_bottle",
}
_PATTERN_ALIASES = {
    "forward": "forward", "front": "forward", "fwd": "forward", "backward": "backward", "back": "backward",
    "bwd": "backward", "sideways": "sideways", "side": "sideways", "lateral": "sideways",
    "rotation": "rotation", "rotate": "rotation", "rot": "rotation", "spin": "rotation", "turn": "rotation",
}
_CONDITION_ALIASES = {
    "standing": "standing", "stand": "standing", "static": "standing", "moving": "moving", "move": "moving",
    "disturbance": "disturbance", "disturb": "disturbance", "vad": "disturbance", "noise": "disturbance",
}


def parse_trial_name(name: str) -> tuple[str | None, str | None, str | None]:
    """Best-effort (object, pattern, condition) from a folder name like ``book_forward_3``."""
    tokens = [t for t in re.split(r"[^a-z0-9]+", name.lower()) if t]
    joined = "_".join(tokens)
    obj = next((o for o in OBJECTS if re.search(rf"(^|_){o}(_|$)", joined)), None)
    if obj is None:
        obj = next((_OBJECT_ALIASES[t] for t in tokens if t in _OBJECT_ALIASES), None)
    pattern = next((_PATTERN_ALIASES[t] for t in tokens if t in _PATTERN_ALIASES), None)
    condition = next((_CONDITION_ALIASES[t] for t in tokens if t in _CONDITION_ALIASES), None)
    return obj, pattern, condition


# --------------------------------------------------------------------------- images


def decode_hand_png(path: Path) -> np.ndarray | None:
    """A hand-camera PNG (BGR on disk, as cv2 writes) -> RGB uint8 (h, w, 3); None if unreadable."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        return None
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    if image.ndim == 2:
        return np.repeat(image[:, :, None], 3, axis=2)
    code = cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB
    return cv2.cvtColor(image, code)


def decode_depth_png(path: Path, depth_range_m: float = DEFAULT_DEPTH_RANGE_M) -> np.ndarray | None:
    """A depth PNG -> float32 metres (h, w), NaN where 0; uint16 = mm, uint8 = 0..255 over depth_range_m."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        return None
    if image.ndim == 3:  # a grey image saved as BGR: all channels equal
        image = image[:, :, 0]
    if image.dtype == np.uint16:
        metres = image.astype(np.float32) / 1000.0
    else:
        metres = image.astype(np.float32) * np.float32(depth_range_m / 255.0)
    metres[image == 0] = np.nan
    return metres


# --------------------------------------------------------------------------- trial folder


@dataclass(frozen=True)
class _FrameStream:
    topic: str
    stamps_ns: np.ndarray
    files: list[Path]


class AuthorsTrialFolder:
    """One of the authors' trial folders as a :class:`Recording`; images decode only when asked."""

    def __init__(self, path: Path | str, *, depth_range_m: float = DEFAULT_DEPTH_RANGE_M):
        self.path = Path(path)
        self.depth_range_m = depth_range_m
        self.warnings: list[str] = []
        if not self.path.exists():
            raise RecordingError(self.path, "trial folder not found", "give the folder that holds data/")
        if (self.path / "data").is_dir():
            trial_dir, data = self.path, self.path / "data"
        elif self.path.name == "data" and self.path.is_dir():
            trial_dir, data = self.path.parent, self.path
        else:
            raise RecordingError(self.path, "no data/ folder", "give an authors' trial folder (<trial>/data/hand.csv ...)")
        self.data_dir = data
        hand_csv = data / "hand.csv"
        if not hand_csv.is_file():
            raise RecordingError(hand_csv, "hand.csv is missing", "the trial folder needs data/hand.csv (id, datetime, timegap)")

        hand = _read_csv(hand_csv)
        start_ns = _trial_start_ns(hand)
        self._frames: dict[str, _FrameStream] = {}
        hand_stream = self._frame_stream(hand, start_ns, data / "img" / "hand", "img/hand")
        if hand_stream is not None:
            self._frames[HAND_ROLE] = hand_stream
        depth_csv = data / "depth.csv"
        if depth_csv.is_file():
            depth_stream = self._frame_stream(_read_csv(depth_csv), start_ns, data / "img" / "d", "img/d")
            if depth_stream is not None:
                self._frames[DEPTH_ROLE] = depth_stream
        else:
            self.warnings.append(warn(depth_csv, "depth.csv is missing", "head depth is left out"))

        self._weight = self._read_weight(data / "hand_weight.csv", start_ns)
        self._wav = data / "sound" / "output.wav"
        self._audio_info = self._read_audio_info(data, start_ns)
        drop_ns, self.drop_end_ns = self._read_drop(data / "drop_time.csv", start_ns)

        self.streams: dict[str, StreamInfo] = {
            role: StreamInfo(role, s.topic, "png", len(s.stamps_ns), s.stamps_ns) for role, s in self._frames.items()
        }
        if self._audio_info is not None:
            chunk_stamps = self._audio_info[2]
            self.streams["audio"] = StreamInfo("audio", "sound/output.wav", "wav", len(chunk_stamps), chunk_stamps)
        if not self.streams and len(self._weight.stamps_ns) == 0:
            raise RecordingError(data, "no usable stream (no frames, no weight, no audio)", "check the trial's files")

        ends = [s.stamps_ns[-1] for s in self.streams.values() if len(s.stamps_ns)]
        if len(self._weight.stamps_ns):
            ends.append(self._weight.stamps_ns[-1])
        if self._audio_info is not None:
            rate, frames, chunks, _ = self._audio_info
            ends.append(chunks[0] + int(round(frames / rate * 1e9)) if len(chunks) else start_ns)
        obj, pattern, condition = parse_trial_name(trial_dir.name)
        digest = hashlib.sha256(hand_csv.read_bytes()).hexdigest()[:12]
        self.meta = TrialMeta(
            trial_id=f"{trial_dir.name}-{digest}",
            source=str(path),
            format="authors-folder",
            start_ns=start_ns,
            end_ns=int(max(ends, default=start_ns)),
            object=obj,
            pattern=pattern,
            condition=condition,
            drop_ns=drop_ns,
            drop_source="authors_csv" if drop_ns is not None else "none",
            gripper_open_ns=drop_ns,
        )

    # -- reading at open (small CSVs only)

    def _frame_stream(self, table: _Csv, start_ns: int, folder: Path, topic: str) -> _FrameStream | None:
        if not table.has("id"):
            self.warnings.append(warn(table.path, "no 'id' column", f"{topic} frames are left out"))
            return None
        files = _frame_files(folder)
        stamps: list[int] = []
        paths: list[Path] = []
        bad: list[str] = []
        missing: list[int] = []
        for line, row in table.rows:
            frame_id, stamp = _frame_id(row["id"]), _row_stamp(row, start_ns)
            if frame_id is None or stamp is None:
                bad.append(f"line {line}: id {row['id']!r}, no usable datetime/timegap" if stamp is None
                           else f"line {line}: id {row['id']!r} is not a frame number")
                continue
            if frame_id not in files:
                missing.append(frame_id)
                continue
            stamps.append(stamp)
            paths.append(files[frame_id])
        _report_broken(table, self.warnings, bad)
        if missing:
            self.warnings.append(warn(folder, f"{len(missing)} PNG frame(s) missing (first id {missing[0]})",
                                      "those frames are skipped", topic=topic))
        stamp_arr, paths = _sorted_unique(stamps, paths)
        if not paths:
            self.warnings.append(warn(table.path, "no usable frame", f"{topic} is left out"))
            return None
        return _FrameStream(topic, stamp_arr, paths)

    def _read_weight(self, path: Path, start_ns: int) -> ScalarSeries:
        empty = ScalarSeries(np.zeros(0, np.int64), np.zeros(0))
        if not path.is_file():
            self.warnings.append(warn(path, "hand_weight.csv is missing", "the weight series is empty"))
            return empty
        table = _read_csv(path)
        if not table.has("weight"):
            self.warnings.append(warn(path, "no 'weight' column", "the weight series is empty"))
            return empty
        stamps, values, bad = [], [], []
        for line, row in table.rows:
            grams, stamp = _float(row["weight"]), _row_stamp(row, start_ns)
            if grams is None or stamp is None:
                bad.append(f"line {line}: weight {row['weight']!r}")
                continue
            stamps.append(stamp)
            values.append(grams)
        _report_broken(table, self.warnings, bad)
        stamp_arr, values = _sorted_unique(stamps, values)
        return ScalarSeries(stamp_arr, np.asarray(values, np.float64))

    def _read_audio_info(self, data: Path, start_ns: int) -> tuple[int, int, np.ndarray, np.ndarray] | None:
        """(rate, frames, chunk stamps, chunk offsets) of output.wav; None when unusable."""
        if not self._wav.is_file():
            self.warnings.append(warn(self._wav, "sound/output.wav is missing", "audio is left out"))
            return None
        try:
            info = soundfile.info(str(self._wav))
        except (RuntimeError, soundfile.LibsndfileError) as exc:
            self.warnings.append(warn(self._wav, f"not a readable WAV ({exc})", "audio is left out"))
            return None
        rate, frames = int(info.samplerate), int(info.frames)
        if rate <= 0 or frames == 0:
            self.warnings.append(warn(self._wav, "WAV holds no samples", "audio is left out"))
            return None
        if not dec.MIN_SAMPLE_RATE <= rate <= dec.MAX_SAMPLE_RATE:  # buffers are sized from the rate: check it first
            self.warnings.append(warn(self._wav, f"WAV header claims {rate} Hz (no microphone records at that rate)", "audio is left out"))
            return None
        chunk_stamps = self._read_microphone_log(data / "Microphone.csv", start_ns)
        if chunk_stamps is None or len(chunk_stamps) == 0:
            step = int(rate * _SYNTHETIC_CHUNK_S)
            offsets = np.arange(0, frames, step, dtype=np.int64)
            chunk_stamps = start_ns + np.rint(offsets / rate * 1e9).astype(np.int64)
        else:
            offsets = np.rint((chunk_stamps - chunk_stamps[0]) / 1e9 * rate).astype(np.int64)
            keep = offsets < frames  # a log longer than the WAV: the tail has no samples
            chunk_stamps, offsets = chunk_stamps[keep], offsets[keep]
        return rate, frames, chunk_stamps, offsets

    def _read_microphone_log(self, path: Path, start_ns: int) -> np.ndarray | None:
        if not path.is_file():
            return None  # optional: its columns are undocumented anyway
        table = _read_csv(path)
        if not (table.has("datetime") or table.has("timegap")):
            self.warnings.append(warn(path, "no datetime/timegap column", "audio chunks get stamps from the WAV"))
            return None
        stamps, bad = [], []
        for line, row in table.rows:
            stamp = _row_stamp(row, start_ns)
            if stamp is None:
                bad.append(f"line {line}: no usable datetime/timegap")
            else:
                stamps.append(stamp)
        _report_broken(table, self.warnings, bad)
        return _sorted_unique(stamps, stamps)[0]

    def _read_drop(self, path: Path, start_ns: int) -> tuple[int | None, int | None]:
        if not path.is_file():
            self.warnings.append(warn(path, "drop_time.csv is missing", "the trial has no drop time; label it by hand"))
            return None, None
        table = _read_csv(path)
        _report_broken(table, self.warnings, [])
        if not table.rows:
            self.warnings.append(warn(path, "no drop row", "the trial has no drop time; label it by hand"))
            return None, None
        if len(table.rows) > 1:
            self.warnings.append(warn(path, f"{len(table.rows)} drop rows", "the first one is used"))
        line, row = table.rows[0]
        start = _time_cell_ns(row.get("drop_start", ""), start_ns) if row.get("drop_start") else None
        end = _time_cell_ns(row.get("drop_end", ""), start_ns) if row.get("drop_end") else None
        if row.get("drop_start") and start is None:
            self.warnings.append(warn(path, f"line {line}: drop_start {row['drop_start']!r} is no time",
                                      "give seconds since start or a datetime"))
        if start is None and end is not None:
            start = end - int(_DROP_END_AFTER_RELEASE_S * 1e9)
            self.warnings.append(warn(path, "no drop_start, release taken 0.5 s before drop_end",
                                      "add drop_start for the exact release"))
        return start, end

    # -- Recording protocol

    def has(self, role: str) -> bool:
        return role in self.streams

    def stamps(self, role: str) -> np.ndarray:
        stream = self.streams.get(role)
        return stream.stamps_ns if stream is not None else np.zeros(0, np.int64)

    def images(self, role: str, indices: Sequence[int] | None = None, *, pixels: bool = True) -> Iterator[ImageFrame]:
        stream = self._frames.get(role)  # always decoded: the authors' PNGs are 8-bit, scaled per folder
        if stream is None:
            return
        picks = range(len(stream.files)) if indices is None else indices
        for i in picks:
            path = stream.files[i]
            if kind_of(role).depth:
                image = decode_depth_png(path, self.depth_range_m)
            else:
                image = decode_hand_png(path)
            if image is None:
                self.warnings.append(warn(path, "PNG cannot be decoded", "the frame is skipped", topic=stream.topic))
                continue
            yield ImageFrame(int(stream.stamps_ns[i]), image, "png")

    def wrench(self) -> WrenchSeries:
        return WrenchSeries(np.zeros(0, np.int64), np.zeros((0, 6)))

    def weight(self) -> ScalarSeries:
        return self._weight

    def audio(self) -> AudioClip:
        if self._audio_info is None:
            return AudioClip(np.zeros((0, 2), np.float32), 44_100, self.meta.start_ns)
        rate, _, chunk_stamps, offsets = self._audio_info
        samples, _ = soundfile.read(str(self._wav), dtype="float32", always_2d=True)
        return AudioClip(samples, rate, int(chunk_stamps[0]), chunk_stamps, offsets)

    def joints(self) -> JointSeries:
        return JointSeries(np.zeros(0, np.int64), (), np.zeros((0, 0)), np.zeros((0, 0)))

    def gripper_commands(self) -> ScalarSeries:
        return ScalarSeries(np.zeros(0, np.int64), np.zeros(0))

    def __repr__(self) -> str:
        return f"AuthorsTrialFolder({str(self.path)!r}, streams={sorted(self.streams)})"


# --------------------------------------------------------------------------- synchronised table

_TABLE_COLUMNS = ("cur_depth_id", "cur_hand_id", "cur_hand_weight", "data_dir", "now_timegap", "label")


@dataclass(frozen=True)
class AuthorsTable:
    """The authors' synchronised 10 Hz table: one row per sample, columns as arrays."""

    path: Path
    ids: np.ndarray  # int64 (n,)
    mfcc: np.ndarray  # float32 (n, 13) or (n, 16)
    depth_id: np.ndarray  # int64 (n,), -1 where missing
    hand_id: np.ndarray  # int64 (n,), -1 where missing
    weight: np.ndarray  # float64 grams (n,), NaN where missing
    data_dir: np.ndarray  # str (n,): the trial each row belongs to
    t_s: np.ndarray  # float64 (n,): now_timegap, seconds since the trial start
    label: np.ndarray  # int64 (n,): 0 normal, 1 slip
    warnings: list[str] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def n_mfcc(self) -> int:
        return self.mfcc.shape[1]

    def trials(self) -> list[str]:
        """Distinct data_dir values in order of first appearance."""
        return list(dict.fromkeys(self.data_dir.tolist()))

    def rows_of(self, trial: str) -> np.ndarray:
        return np.flatnonzero(self.data_dir == trial)

    def feature_arrays(self, frames_root: Path | str | None = None) -> dict[str, np.ndarray]:
        """The table's columns as model inputs, keyed by modality name (NaN where a value or frame is missing).

        F/T is the weight scalar (n, 1) and the microphone the MFCCs; the camera
        frames only with the trial folders under `frames_root`.
        """
        arrays: dict[str, np.ndarray] = {
            "ft": self.weight.astype(np.float32)[:, None],
            "mic": self.mfcc.astype(np.float32),
        }
        if frames_root is not None:
            arrays[HAND_ROLE], arrays[DEPTH_ROLE] = self.load_images(frames_root)  # modality names = role names
        return arrays

    def load_images(
        self,
        root: Path | str,
        size: int = 32,
        *,
        depth_range_m: float = DEFAULT_DEPTH_RANGE_M,
        progress: Callable[[int, int], None] | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Frames the rows point at, as the network takes them: (hand (n,3,s,s), depth (n,1,s,s)) float32 [0,1].

        Trial folders live at root/<data_dir>/data/img/{hand,d}/<id>.png (an absolute
        data_dir from the authors' machine falls back to its last part). Hand: RGB / 255.
        Depth: uint8 / 255, uint16 mm / (depth_range_m * 1000), clipped to [0, 1], 0 kept
        as 0 like the authors. Resized with area averaging. Rows without a frame are NaN.
        """
        root = Path(root)
        n = len(self)
        hand = np.full((n, 3, size, size), np.nan, np.float32)
        depth = np.full((n, 1, size, size), np.nan, np.float32)
        trials = self.trials()
        # group rows by trial once: rows_of per trial would be quadratic on the 56 k-row table
        order = np.argsort(self.data_dir, kind="stable")
        names, starts = np.unique(self.data_dir[order], return_index=True)
        groups = dict(zip(names.tolist(), np.split(order, starts[1:])))
        absent: list[str] = []
        for done, trial in enumerate(trials):
            rows = groups[trial]
            img_dir = _find_img_dir(root, trial)
            if img_dir is None:
                absent.append(trial)
                continue
            hand_files, depth_files = _frame_files(img_dir / "hand"), _frame_files(img_dir / "d")
            missing = 0
            cache: dict[tuple[str, int], np.ndarray | None] = {}
            for r in rows:
                for kind, frame_id, files, out in (
                    ("hand", self.hand_id[r], hand_files, hand),
                    ("d", self.depth_id[r], depth_files, depth),
                ):
                    if frame_id < 0:  # the table itself has no frame for this row: NaN, nothing to report
                        continue
                    key = (kind, int(frame_id))
                    if key not in cache:
                        path = files.get(int(frame_id))
                        cache[key] = None if path is None else _network_image(path, kind, size, depth_range_m)
                    if cache[key] is None:
                        missing += 1
                    else:
                        out[r] = cache[key]
            if missing:
                self.warnings.append(warn(img_dir, f"{missing} frame(s) missing or unreadable for {len(rows)} rows",
                                          "those rows get NaN images"))
            if progress is not None:
                progress(done + 1, len(trials))
        if absent:  # one line for all of them: a wrong root would otherwise print one per trial
            self.warnings.append(warn(root, f"{len(absent)} of {len(trials)} trial folder(s) not found "
                                      f"(first: no {absent[0]}/data/img)",
                                      "their rows get NaN images; give the folder holding the trials"))
        return hand, depth


def _find_img_dir(root: Path, trial: str) -> Path | None:
    name = Path(trial.replace("\\", "/"))
    candidates = [root / name / "data", root / name, root / name.name / "data", root / name.name]
    if name.is_absolute():
        candidates = candidates[2:] + [name / "data", name]
    return next((c / "img" for c in candidates if (c / "img").is_dir()), None)


def _network_image(path: Path, kind: str, size: int, depth_range_m: float) -> np.ndarray | None:
    if kind == "hand":
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            return None
        rgb = cv2.cvtColor(cv2.resize(bgr, (size, size), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
        return (rgb.astype(np.float32) / 255.0).transpose(2, 0, 1)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        return None
    if raw.ndim == 3:
        raw = raw[:, :, 0]
    scale = 255.0 if raw.dtype == np.uint8 else depth_range_m * 1000.0
    unit = np.clip(raw.astype(np.float32) / np.float32(scale), 0.0, 1.0)
    return cv2.resize(unit, (size, size), interpolation=cv2.INTER_AREA)[None]


def _table_error(path: Path, line: int, column: str, value: str, want: str) -> RecordingError:
    return RecordingError(path, f"line {line}, column {column!r}: {value!r} is not {want}",
                          "fix the cell or drop the row")


def read_authors_table(path: Path | str) -> AuthorsTable:
    """Read the synchronised table CSV (13- or 16-MFCC variant, detected from the header)."""
    path = Path(path)
    if not path.is_file():
        raise RecordingError(path, "table file not found", "give the synchronised CSV (id, mfcc00.., label)")
    table = _read_csv(path)
    header = table.header
    id_column = "id" if "id" in header else ("" if header and header[0] == "" else None)  # pandas' unnamed index
    n_mfcc = 0
    while f"mfcc{n_mfcc:02d}" in header:
        n_mfcc += 1
    missing = [c for c in ("id", "mfcc00", *_TABLE_COLUMNS) if c not in header and not (c == "id" and id_column == "")]
    if missing:
        raise RecordingError(path, f"column {missing[0]!r} is missing (header: {','.join(header)[:120]})",
                             "give the authors' synchronised table (id, mfcc00..mfcc12, cur_depth_id, ..., label)")
    extra_mfcc = [h for h in header if re.fullmatch(r"mfcc\d+", h) and int(h[4:]) >= n_mfcc]
    if extra_mfcc:
        raise RecordingError(path, f"column mfcc{n_mfcc:02d} is missing before {extra_mfcc[0]}",
                             "MFCC columns must run mfcc00..mfccNN without gaps")
    if table.broken:
        first = table.broken[0]
        raise RecordingError(path, f"{len(table.broken)} row(s) with a wrong cell count (first: {first})",
                             "fix those rows; every row needs all columns")

    n = len(table.rows)
    if n == 0:
        raise RecordingError(path, "table has a header but no rows", "export the table again")
    lines = [line for line, _ in table.rows]

    def cells(column: str) -> list[str]:
        return [row[column] for _, row in table.rows]

    def numbers(column: str, *, empty_ok: bool = False) -> np.ndarray:
        """One column as float64 in one numpy call; on failure find the first bad cell for the message."""
        texts = cells(column)
        if empty_ok:
            texts = ["nan" if t == "" else t for t in texts]
        try:
            values = np.asarray(texts, dtype=np.float64)
            allowed = np.isfinite(values) | (empty_ok & np.isnan(values))
        except ValueError:  # some cell is no number at all: look for it cell by cell
            allowed = np.array([_float(t) is not None or (empty_ok and t.lower() == "nan") for t in texts])
        if not allowed.all():
            i = int(np.flatnonzero(~allowed)[0])
            raise _table_error(path, lines[i], column, table.rows[i][1][column], "a number")
        return values

    def integers(column: str, *, empty_ok: bool = False) -> np.ndarray:
        values = numbers(column, empty_ok=empty_ok)
        missing = np.isnan(values)
        fractional = np.flatnonzero(~missing & (values != np.round(values)))
        if len(fractional):
            i = fractional[0]
            raise _table_error(path, lines[i], column, table.rows[i][1][column], "an integer")
        return np.where(missing, -1, values).astype(np.int64)

    ids = integers(id_column)
    mfcc = np.stack([numbers(f"mfcc{k:02d}") for k in range(n_mfcc)], axis=1).astype(np.float32)
    depth_id = integers("cur_depth_id", empty_ok=True)
    hand_id = integers("cur_hand_id", empty_ok=True)
    weight = numbers("cur_hand_weight", empty_ok=True)
    t_s = numbers("now_timegap")
    label = integers("label")
    not_binary = np.flatnonzero((label != 0) & (label != 1))
    if len(not_binary):
        i = not_binary[0]
        raise _table_error(path, lines[i], "label", table.rows[i][1]["label"], "0 or 1")
    data_dir = cells("data_dir")
    if "" in data_dir:
        i = data_dir.index("")
        raise _table_error(path, lines[i], "data_dir", "", "a trial name")
    return AuthorsTable(path, ids, mfcc, depth_id, hand_id, weight, np.asarray(data_dir, dtype=str), t_s, label)
