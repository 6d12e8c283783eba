"""The authors' formats: trial folders and the synchronised table, written then read back."""

from __future__ import annotations

import shutil
import warnings
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np
import pytest

from slipviz.recordings.authors import (
    AuthorsTrialFolder,
    find_trial_folders,
    is_authors_trial_folder,
    parse_datetime_ns,
    parse_trial_name,
    read_authors_table,
)
from slipviz.recordings.authors_export import write_recording_as_trial_folder, write_synced_table, write_trial_folder
from slipviz.errors import RecordingError, RecordingWarning
from slipviz.recordings.types import Recording

H, W = 12, 16
START = datetime(2020, 9, 15, 14, 22, 31, 250000)
START_NS = int((START.replace(tzinfo=timezone.utc) - datetime(1970, 1, 1, tzinfo=timezone.utc)).total_seconds()) * 10**9 + 250_000_000
RED = np.zeros((H, W, 3), np.uint8)
RED[..., 0] = 255


def _hand(i: int) -> np.ndarray:
    img = RED.copy()
    img[0, 0] = (0, 0, 255)  # a blue corner: BGR/RGB swaps would show
    img[1, 1, 1] = i  # green marks the frame
    return img


def _depth(i: int) -> np.ndarray:
    d = np.full((H, W), 1.0 + 0.1 * i, np.float32)
    d[0, 0] = np.nan
    return d


def _write(trial: Path, **over) -> Path:
    rng = np.random.default_rng(0)
    rate = 44_100
    audio = (rng.uniform(-0.5, 0.5, (rate // 2, 2))).astype(np.float32)
    args = dict(
        hand_frames=[(0.1 * i, _hand(i)) for i in range(6)],
        depth_frames=[(0.1 * i + 0.05, _depth(i)) for i in range(5)],
        weight=(np.arange(8) * 0.08, np.linspace(200.0, 0.0, 8)),
        audio=(audio, rate),
        drop_start_s=0.3,
        drop_end_s=0.8,
        start_datetime=START,
    )
    args.update(over)
    return write_trial_folder(trial, **args)


@pytest.fixture
def trial(tmp_path: Path) -> Path:
    return _write(tmp_path / "book_forward_3")


def test_round_trip_trial_folder(trial: Path):
    rec = AuthorsTrialFolder(trial)
    assert isinstance(rec, Recording)
    assert rec.warnings == []
    assert set(rec.streams) == {"hand_rgb", "head_depth", "audio"}
    assert rec.meta.format == "authors-folder"
    assert (rec.meta.object, rec.meta.pattern, rec.meta.condition) == ("book", "forward", None)
    assert rec.meta.start_ns == START_NS
    np.testing.assert_array_equal(rec.stamps("hand_rgb"), START_NS + np.arange(6) * 100_000_000)
    np.testing.assert_array_equal(rec.stamps("head_depth"), START_NS + 50_000_000 + np.arange(5) * 100_000_000)
    assert rec.meta.drop_ns == START_NS + 300_000_000 and rec.meta.drop_source == "authors_csv"
    assert rec.drop_end_ns == START_NS + 800_000_000
    assert rec.meta.drop_s == pytest.approx(0.3)

    frames = list(rec.images("hand_rgb"))
    assert len(frames) == 6 and frames[2].stamp_ns == START_NS + 200_000_000
    np.testing.assert_array_equal(frames[2].image, _hand(2))  # red stays red, blue corner stays blue
    depth = list(rec.images("head_depth", indices=[3]))
    assert len(depth) == 1 and depth[0].image.dtype == np.float32
    assert np.isnan(depth[0].image[0, 0])
    np.testing.assert_allclose(depth[0].image[1:, 1:], 1.3, atol=1e-6)

    weight = rec.weight()
    np.testing.assert_allclose(weight.values, np.linspace(200.0, 0.0, 8))
    assert weight.stamps_ns[1] == START_NS + 80_000_000
    assert len(rec.wrench().values) == 0 and rec.wrench().values.shape == (0, 6)

    clip = rec.audio()
    assert clip.rate == 44_100 and clip.samples.shape == (22_050, 2) and clip.samples.dtype == np.float32
    assert clip.start_ns == START_NS
    assert clip.chunk_offsets[1] == 4410 and clip.chunk_stamps_ns[1] == START_NS + 100_000_000
    expected = (np.random.default_rng(0).uniform(-0.5, 0.5, (22_050, 2))).astype(np.float32)
    np.testing.assert_allclose(clip.samples, expected, atol=1 / 32767 + 1e-6)
    assert rec.meta.end_ns == START_NS + 560_000_000  # the last data: weight at 0.56 s (WAV ends at 0.5 s)


def test_trial_id_stable_across_locations(trial: Path, tmp_path: Path):
    moved = tmp_path / "elsewhere" / trial.name
    shutil.copytree(trial, moved)
    a, b = AuthorsTrialFolder(trial), AuthorsTrialFolder(moved / "data")
    assert a.meta.trial_id == b.meta.trial_id and a.meta.trial_id.startswith("book_forward_3-")
    (moved / "data" / "hand.csv").write_text((moved / "data" / "hand.csv").read_text() + "\n")
    # content-defined: an edit to hand.csv changes the id, a move does not
    assert AuthorsTrialFolder(moved).meta.trial_id != a.meta.trial_id


def test_datetime_drop_uint8_depth_no_datetimes(tmp_path: Path):
    rec = AuthorsTrialFolder(_write(tmp_path / "t1", drop_format="datetime", depth_png="uint8"))
    assert rec.meta.drop_ns == START_NS + 300_000_000
    d = next(rec.images("head_depth", indices=[0])).image
    np.testing.assert_allclose(d[1:, 1:], round(1.0 / 5.0 * 255) / 255 * 5.0, atol=1e-5)

    rec = AuthorsTrialFolder(_write(tmp_path / "t2", start_datetime=None))
    assert rec.meta.start_ns == 0 and rec.meta.drop_ns == 300_000_000
    np.testing.assert_array_equal(rec.stamps("hand_rgb"), np.arange(6) * 100_000_000)


def test_optional_and_broken_parts_warn(tmp_path: Path):
    trial = _write(tmp_path / "cup_sideways_moving_1", microphone_log=False)
    data = trial / "data"
    (data / "img" / "hand" / "4.png").unlink()
    (data / "drop_time.csv").unlink()
    with (data / "hand_weight.csv").open("a") as fh:
        fh.write("heavy,2020-09-15 14:22:33.000000,1.0\nonly,two\n")
    with pytest.warns(RecordingWarning) as caught:
        rec = AuthorsTrialFolder(trial)
    lines = [str(w.message) for w in caught]
    assert all("\n" not in line for line in lines)
    assert any("1 PNG frame(s) missing (first id 4)" in line for line in lines)
    assert any("hand_weight.csv" in line and "2 broken row(s)" in line for line in lines)
    assert any("drop_time.csv is missing" in line for line in lines)
    assert len(rec.warnings) == 3
    assert rec.streams["hand_rgb"].count == 5 and len(rec.weight().values) == 8
    assert rec.meta.drop_ns is None and rec.meta.drop_source == "none"
    assert (rec.meta.object, rec.meta.pattern, rec.meta.condition) == ("metal_cup", "sideways", "moving")
    clip = rec.audio()  # no Microphone.csv: synthetic 0.1 s chunks from the trial start
    assert clip.start_ns == START_NS and clip.chunk_offsets[1] == 4410


def test_unknown_microphone_columns_tolerated(trial: Path):
    log = trial / "data" / "Microphone.csv"
    log.write_text("seq,datetime,mystery\n0,2020-09-15 14:22:31.300000,x\n1,2020-09-15 14:22:31.400000,y\n")
    rec = AuthorsTrialFolder(trial)
    clip = rec.audio()
    assert clip.start_ns == START_NS + 50_000_000
    np.testing.assert_array_equal(clip.chunk_offsets, [0, 4410])


def test_fatal_folder_errors(tmp_path: Path):
    with pytest.raises(RecordingError, match="not found"):
        AuthorsTrialFolder(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(RecordingError, match="no data/ folder"):
        AuthorsTrialFolder(tmp_path / "empty")
    (tmp_path / "empty" / "data").mkdir()
    with pytest.raises(RecordingError, match="hand.csv is missing") as err:
        AuthorsTrialFolder(tmp_path / "empty")
    assert "\n" not in str(err.value)


def test_images_decode_lazily(trial: Path):
    rec = AuthorsTrialFolder(trial)
    (trial / "data" / "img" / "hand" / "5.png").write_bytes(b"not a png")  # corrupt after open
    with pytest.warns(RecordingWarning, match="cannot be decoded"):
        frames = list(rec.images("hand_rgb"))
    assert len(frames) == 5


def test_names_and_datetimes():
    assert parse_trial_name("cracker_box_rotation_standing_12") == ("cracker_box", "rotation", "standing")
    assert parse_trial_name("Bottle-back-vad-2") == ("plastic_bottle", "backward", "disturbance")
    assert parse_trial_name("2020-09-15_run7") == (None, None, None)
    base = parse_datetime_ns("2020-09-15 14:22:31")
    assert parse_datetime_ns("2020-09-15T14:22:31.5Z") == base + 500_000_000
    assert parse_datetime_ns("2020-09-15T16:22:31.000000001+02:00") == base + 1
    assert parse_datetime_ns("yesterday") is None


# --------------------------------------------------------------------------- table


def _table_arrays(n_mfcc: int = 13):
    n = 6
    rng = np.random.default_rng(1)
    return dict(
        mfcc=rng.normal(size=(n, n_mfcc)).astype(np.float32) * 100,
        depth_id=np.array([0, 1, 2, -1, 0, 1]),
        hand_id=np.array([0, 1, 2, 9, 0, 1]),
        weight=np.array([200.0, 180.5, np.nan, 0.0, 10.0, 11.0]),
        data_dir=["book_forward_3"] * 4 + ["eraser_backward_1"] * 2,
        t_s=np.array([0.0, 0.1, 0.2, 0.3, 0.0, 0.1]),
        label=np.array([0, 0, 0, 1, 0, 1]),
    )


@pytest.mark.parametrize("n_mfcc", [13, 16])
def test_table_round_trip(tmp_path: Path, n_mfcc: int):
    arrays = _table_arrays(n_mfcc)
    path = write_synced_table(tmp_path / "table.csv", **arrays)
    header = path.read_text().splitlines()[0].split(",")
    assert header[1] == "mfcc00" and header[n_mfcc] == f"mfcc{n_mfcc - 1:02d}" and header[-1] == "label"
    table = read_authors_table(path)
    assert len(table) == 6 and table.n_mfcc == n_mfcc and table.mfcc.dtype == np.float32
    np.testing.assert_array_equal(table.mfcc, arrays["mfcc"])
    np.testing.assert_array_equal(table.depth_id, arrays["depth_id"])
    np.testing.assert_array_equal(table.hand_id, arrays["hand_id"])
    np.testing.assert_array_equal(table.weight, arrays["weight"])
    np.testing.assert_array_equal(table.t_s, arrays["t_s"])
    np.testing.assert_array_equal(table.label, arrays["label"])
    np.testing.assert_array_equal(table.ids, np.arange(6))
    assert table.trials() == ["book_forward_3", "eraser_backward_1"]


def _csv_lines(tmp_path: Path) -> list[str]:
    return write_synced_table(tmp_path / "t.csv", **_table_arrays()).read_text().splitlines()


def test_table_missing_column(tmp_path: Path):
    lines = _csv_lines(tmp_path)
    cols = lines[0].split(",")
    drop = cols.index("cur_hand_weight")
    bad = [",".join(c for j, c in enumerate(line.split(",")) if j != drop) for line in lines]
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(bad) + "\n")
    with pytest.raises(RecordingError, match="column 'cur_hand_weight' is missing") as err:
        read_authors_table(path)
    assert "\n" not in str(err.value)


def test_table_non_numeric_cell(tmp_path: Path):
    lines = _csv_lines(tmp_path)
    cells = lines[3].split(",")
    cells[5] = "loud"  # mfcc04 of data row 3 (file line 4)
    lines[3] = ",".join(cells)
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=r"line 4, column 'mfcc04': 'loud' is not a number"):
        read_authors_table(path)


def test_table_pandas_index_and_float_ids(tmp_path: Path):
    # pandas writes an unnamed index column and floats for id columns holding NaN
    path = tmp_path / "pd.csv"
    mfcc = ",".join(f"mfcc{k:02d}" for k in range(13))
    vals = ",".join("0.5" for _ in range(13))
    path.write_text(
        f",{mfcc},cur_depth_id,cur_hand_id,cur_hand_weight,data_dir,now_timegap,label\n"
        f"0,{vals},3.0,,12.5,/home/them/data/book_forward_3,0.1,0\n"
    )
    table = read_authors_table(path)
    assert table.ids.tolist() == [0] and table.depth_id.tolist() == [3] and table.hand_id.tolist() == [-1]


def test_table_load_images(tmp_path: Path):
    _write(tmp_path / "book_forward_3")  # eraser_backward_1 is absent on purpose
    table = read_authors_table(write_synced_table(tmp_path / "t.csv", **_table_arrays()))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        hand, depth = table.load_images(tmp_path, size=32)
    assert hand.shape == (6, 3, 32, 32) and depth.shape == (6, 1, 32, 32) and hand.dtype == np.float32
    # row 1: hand frame 1 -> mostly red, RGB channel order
    assert hand[1, 0].mean() > 0.9 and hand[1, 2].mean() < 0.05
    assert np.nanmax(hand[:4]) <= 1.0 and np.nanmin(hand[:4]) >= 0.0
    # depth frame 1 is 1.1 m -> 1100 mm / 5000 mm (the NaN corner became 0, area-averaged at the edge)
    assert depth[1, 0, 16, 16] == pytest.approx(1.1 / 5.0, abs=1e-4)
    assert np.isnan(depth[3]).all() and np.isnan(hand[3]).all()  # depth id -1, hand frame 9 has no PNG
    assert not np.isnan(hand[:3]).any() and not np.isnan(depth[:3]).any()
    assert np.isnan(hand[4:]).all() and np.isnan(depth[4:]).all()  # trial folder missing
    assert any("eraser_backward_1" in str(w.message) for w in caught)
    assert any("missing or unreadable" in str(w.message) for w in caught)


@pytest.mark.filterwarnings("ignore::slipviz.errors.RecordingWarning")
def test_table_load_images_matches_cv2_resize(tmp_path: Path):
    trial = _write(tmp_path / "book_forward_3")
    table = read_authors_table(write_synced_table(tmp_path / "t.csv", **_table_arrays()))
    hand, _ = table.load_images(tmp_path, size=8)
    bgr = cv2.imread(str(trial / "data" / "img" / "hand" / "2.png"))
    want = cv2.resize(bgr, (8, 8), interpolation=cv2.INTER_AREA)[:, :, ::-1].transpose(2, 0, 1) / 255.0
    np.testing.assert_allclose(hand[2], want, atol=1e-6)


def test_find_trial_folders(tmp_path: Path):
    a = _write(tmp_path / "set" / "book_forward_1")
    b = _write(tmp_path / "set" / "sub" / "eraser_rotation_2", audio=None)
    assert find_trial_folders(tmp_path) == [a, b]
    assert find_trial_folders(a / "data") == [a]
    assert is_authors_trial_folder(a) and is_authors_trial_folder(a / "data") and not is_authors_trial_folder(tmp_path)
    with pytest.warns(RecordingWarning, match="output.wav is missing"):
        rec = AuthorsTrialFolder(b)
    assert "audio" not in rec.streams and rec.audio().samples.shape == (0, 2)


@pytest.mark.parametrize(
    ("column", "value", "want"),
    [("label", "2", "0 or 1"), ("cur_hand_id", "1.5", "an integer"), ("now_timegap", "inf", "a number"),
     ("now_timegap", "", "a number")],
)
def test_table_bad_cells(tmp_path: Path, column: str, value: str, want: str):
    lines = _csv_lines(tmp_path)
    j = lines[0].split(",").index(column)
    cells = lines[2].split(",")
    cells[j] = value
    lines[2] = ",".join(cells)
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(RecordingError, match=rf"line 3, column '{column}': .* is not {want}"):
        read_authors_table(path)


def test_table_empty_and_missing(tmp_path: Path):
    with pytest.raises(RecordingError, match="not found"):
        read_authors_table(tmp_path / "none.csv")
    path = tmp_path / "empty.csv"
    path.write_text(_csv_lines(tmp_path)[0] + "\n")
    with pytest.raises(RecordingError, match="no rows"):
        read_authors_table(path)


def test_table_uint8_depth_and_progress(tmp_path: Path):
    _write(tmp_path / "book_forward_3", depth_png="uint8")
    arrays = _table_arrays()
    arrays["data_dir"] = ["book_forward_3"] * 6
    arrays["hand_id"] = np.array([0, 1, 2, 3, 4, 5])
    table = read_authors_table(write_synced_table(tmp_path / "t.csv", **arrays))
    calls = []
    _, depth = table.load_images(tmp_path, size=4, progress=lambda done, total: calls.append((done, total)))
    assert calls == [(1, 1)]
    assert depth[0, 0, 2, 2] == pytest.approx(round(255 / 5.0) / 255, abs=1e-6)  # 1.0 m over a 5 m range


def test_export_any_recording(trial: Path, tmp_path: Path):
    rec = AuthorsTrialFolder(trial)
    copy = AuthorsTrialFolder(write_recording_as_trial_folder(rec, tmp_path / "copy" / "book_forward_3"))
    for role in ("hand_rgb", "head_depth", "audio"):
        np.testing.assert_array_equal(copy.stamps(role), rec.stamps(role))
    assert copy.meta.start_ns == rec.meta.start_ns and copy.meta.drop_ns == rec.meta.drop_ns
    assert copy.drop_end_ns == rec.meta.drop_ns + 500_000_000
    np.testing.assert_array_equal(next(copy.images("hand_rgb")).image, next(rec.images("hand_rgb")).image)
    np.testing.assert_array_equal(copy.audio().samples, rec.audio().samples)
    np.testing.assert_allclose(copy.weight().values, rec.weight().values)
