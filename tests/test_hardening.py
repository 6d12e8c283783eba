"""Regression tests of issue 11: bad bags, model files, profiles and paths give one line and exit 2."""

from __future__ import annotations

import sqlite3
import warnings
from pathlib import Path

import numpy as np
import pytest

from slipviz.cli import run
from slipviz.errors import RecordingError, RecordingWarning
from slipviz.recordings.bag import BagRecording
from slipviz.recordings.inspect import inspect_recording

from test_bag_reader import WRENCH, trial_messages, write_bag  # noqa: E402

pytestmark = pytest.mark.filterwarnings("ignore::slipviz.errors.RecordingWarning")


def _cli(capsys, *argv) -> tuple[int, str]:
    code = run([str(a) for a in argv])
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err
    return code, captured.err


@pytest.fixture
def sqlite_bag(tmp_path) -> Path:
    return write_bag(tmp_path / "t_sqlite3", trial_messages(audio=False, duration_s=1.0), "sqlite3")


# --- finding 1: metadata counts messages that cannot be read --------------------------------------

def _db3(path: Path) -> Path:
    return next(path.glob("*.db3"))


@pytest.mark.parametrize("edit", ["delete from messages", "update topics set serialization_format='json'"])
def test_ros2_bag_whose_messages_cannot_be_read(sqlite_bag, edit, capsys):
    with sqlite3.connect(_db3(sqlite_bag)) as db:
        db.execute(edit)
    with pytest.raises(RecordingError, match="none can be read"):
        inspect_recording(sqlite_bag)
    with pytest.raises(RecordingError):
        BagRecording(sqlite_bag)
    code, err = _cli(capsys, "dataset", "build", sqlite_bag, "-o", sqlite_bag.parent / "ds.npz")
    assert code == 2 and "error:" in err


def test_counts_are_what_can_be_read(sqlite_bag):
    with sqlite3.connect(_db3(sqlite_bag)) as db:
        db.execute("delete from messages where topic_id = (select id from topics where name = '/hsrb/joint_states')")
    summary = inspect_recording(sqlite_bag)
    counts = {row["topic"]: row["count"] for row in summary["topics"]}
    assert counts["/hsrb/joint_states"] == 0 and counts[WRENCH] == 100


def test_metadata_without_storage_files(tmp_path, capsys):
    path = write_bag(tmp_path / "t_mcap", trial_messages(audio=False, duration_s=1.0), "mcap")
    meta = path / "metadata.yaml"
    text = meta.read_text()
    import re

    meta.write_text(re.sub(r"  relative_file_paths:\n  - .*\n", "  relative_file_paths: []\n", text))
    code, err = _cli(capsys, "inspect", path)
    assert code == 2 and "none can be read" in err


def test_sqlite_timestamp_as_text(sqlite_bag):
    with sqlite3.connect(_db3(sqlite_bag)) as db:
        db.execute("update messages set timestamp='abc' where id=5")
    with pytest.warns(RecordingWarning, match="not an integer"):
        rec = BagRecording(sqlite_bag)
    assert "wrench" in rec.streams


# --- finding 2: stamps and rates are checked before anything is sized from them -------------------

def test_far_future_stamp_is_dropped_with_a_warning(tmp_path):
    from test_bag_reader import T0, wrench_msg

    ms = trial_messages(audio=False, duration_s=1.0)
    ms.append((WRENCH, "geometry_msgs/msg/WrenchStamped", T0 + 500_000,
               lambda ts: wrench_msg(ts, 2147483000 * 10**9, [0, 0, -5, 0, 0, 0])))
    path = write_bag(tmp_path / "t.bag", ms)
    with pytest.warns(RecordingWarning, match="far from the others"):
        rec = BagRecording(path)
    assert rec.stamps("wrench").max() < T0 + 2 * 10**9
    from slipviz.features.extract import extract_trial

    assert len(extract_trial(rec).ticks_ns) < 100


def test_absurd_audio_rate_drops_the_audio_info(tmp_path):
    from test_bag_reader import AUDIO_INFO_TOPIC, audio_info_msg
    from slipviz.recordings.typestore import AUDIO_INFO

    ms = [m for m in trial_messages(duration_s=1.0) if m[0] != AUDIO_INFO_TOPIC]
    ms.append((AUDIO_INFO_TOPIC, AUDIO_INFO, ms[0][2], lambda ts: audio_info_msg(ts, rate=4_000_000_000)))
    path = write_bag(tmp_path / "t.bag", ms)
    with pytest.warns(RecordingWarning, match="4000000000 Hz"):
        rec = BagRecording(path)
    assert "audio_info" not in rec.streams


def test_window_and_grid_sizes_are_bounded():
    from slipviz.errors import SlipvizError
    from slipviz.features import mfcc
    from slipviz.features.sync import grid

    with pytest.raises(ValueError, match="outside"):
        mfcc.tick_windows(np.zeros(10, np.float32), 4_000_000_000, 0, np.arange(3))
    with pytest.raises(SlipvizError, match="hours"):
        grid(0, 2147483000 * 10**9)


# --- finding 3: model and dataset headers ---------------------------------------------------------

@pytest.fixture(scope="module")
def small_model(tmp_path_factory):
    from slipviz.model import SlipDetector
    from test_model import random_features

    path = tmp_path_factory.mktemp("model") / "m.slipviz"
    SlipDetector(bottleneck=16, max_epochs=1).fit(random_features(60), random_features(20, seed=1)).save(path)
    return path


def _rewrite_header(src: Path, dst: Path, make) -> Path:
    import json

    from safetensors import safe_open
    from safetensors.numpy import save_file

    with safe_open(str(src), "np") as h:
        header = json.loads(h.metadata()["slipviz"])
        tensors = {k: h.get_tensor(k) for k in h.keys()}
    text = make(header)
    save_file(tensors, str(dst), metadata={"slipviz": text if isinstance(text, str) else json.dumps(text)})
    return dst


HOSTILE_HEADERS = {
    "infinity": lambda h: {**h, "n_features_in": float("inf")},
    "deep": lambda h: "[" * 50_000 + "]" * 50_000,
    "list": lambda h: "[1, 2]",
    "string": lambda h: '"model"',
    "wide": lambda h: {**h, "n_features_in": 18000, "detector": {**h["detector"], "n_features_in": 18000}},
    "nan_threshold": lambda h: {**h, "threshold": float("nan"), "detector": {**h["detector"], "threshold": float("nan")}},
    "many_layers": lambda h: {**h, "detector": {**h["detector"], "params": {**h["detector"]["params"], "n_layers": 10**9}}},
    "bounds": lambda h: {**h, "detector": {**h["detector"], "nap": {**h["detector"]["nap"], "bounds": [0, 10**12]}}},
}


@pytest.mark.parametrize("case", sorted(HOSTILE_HEADERS))
def test_hostile_model_headers_are_one_line_errors(small_model, tmp_path, case):
    from slipviz.model import ModelError, load_model

    path = _rewrite_header(small_model, tmp_path / f"{case}.slipviz", HOSTILE_HEADERS[case])
    with pytest.raises(ModelError) as info:
        load_model(path)
    assert len(str(info.value)) < 400 and "\n" not in str(info.value)


def test_dataset_arrays_are_checked_before_loading(tmp_path, capsys):
    import io
    import zipfile

    from slipviz.features.dataset import DatasetError, FeatureTable

    # a small file whose .npy header claims 4 GB
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "<f4", "fortran_order": False, "shape": (10**9, 1)})
    npy = buf.getvalue() + bytes(64)
    header = io.BytesIO()
    np.save(header, np.frombuffer(b'{"modalities": ["ft"], "ft_mode": "weight"}', np.uint8))
    path = tmp_path / "bomb.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("feature__ft.npy", npy)
        z.writestr("__header__.npy", header.getvalue())
    with pytest.raises(DatasetError):
        FeatureTable.load(path)
    for text in (b"[1]", b"1e999", b'{"modalities": 5, "ft_mode": []}', b"[" * 10000):
        bad = tmp_path / "h.npz"
        np.savez(bad, __header__=np.frombuffer(text, np.uint8), label=np.zeros(3, np.int8))
        with pytest.raises(DatasetError):
            FeatureTable.load(bad)


# --- finding 4: output paths are checked before any work ------------------------------------------

@pytest.fixture
def ros1_bag(tmp_path) -> Path:
    from test_bag_reader import INFO

    return write_bag(tmp_path / "trial.bag", trial_messages(duration_s=1.5, info=INFO))


@pytest.mark.parametrize("target", [".", "DIR", "DIR.rrd"])
def test_directory_as_output_is_one_line(tmp_path, ros1_bag, capsys, monkeypatch, target):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "DIR").mkdir()
    (tmp_path / "DIR.rrd").mkdir()
    for argv in (["dataset", "build", ros1_bag, "-o", target], ["train", "ds.npz", "-o", target],
                 ["score", "m.slipviz", "ds.npz", "-o", target]):
        code, err = _cli(capsys, *argv)
        assert code == 2 and ("directory" in err or "not a file name" in err), err
    code, err = _cli(capsys, "view", ros1_bag, "--save", "DIR.rrd", "--no-audio")
    assert code == 2 and "directory" in err
    assert not [p for p in tmp_path.iterdir() if ".tmp-" in p.name]


def test_failed_commit_leaves_no_temp(tmp_path):
    from slipviz.atomic import commit, temp_beside
    from slipviz.errors import SlipvizError

    target = tmp_path / "x.rrd"
    temp = temp_beside(target)
    target.mkdir()
    with pytest.raises(SlipvizError):
        commit(temp, target)
    assert not temp.exists()


# --- finding 7: temp files of killed saves are removed on the next write --------------------------

def test_stale_temps_of_dead_writers_are_removed(tmp_path):
    import os
    import subprocess
    import sys

    from slipviz.atomic import atomic_write_bytes, temp_prefix

    target = tmp_path / "model.slipviz"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    stale = tmp_path / f"{temp_prefix(target)}{int(dead.stdout)}-deadbeef"
    stale.write_bytes(b"x" * 1000)
    os.utime(stale, (1, 1))
    alive = tmp_path / f"{temp_prefix(target)}{os.getppid()}-cafecafe"  # a live writer: kept
    alive.write_bytes(b"y")
    os.utime(alive, (1, 1))
    atomic_write_bytes(target, b"new")
    assert not stale.exists() and alive.exists() and target.read_bytes() == b"new"


# --- findings 8 and 9: long and repeated trial ids in a --save folder ------------------------------

def test_trial_file_names_are_short_and_unique():
    from slipviz.viz.rrdfile import trial_file_name

    used: set[str] = set()
    long_name = trial_file_name("t" * 300, used)
    assert len(long_name.encode()) <= 110
    assert trial_file_name("a", used) == "a.rrd" and trial_file_name("a", used) == "a-2.rrd"
    assert trial_file_name("compare", used) == "compare-2.rrd"
    assert len(trial_file_name("é" * 300, used).encode()) <= 110


def test_compare_never_replaces_a_file_beside_the_save(tmp_path, ros1_bag, capsys):
    out = tmp_path / "r11"
    out.mkdir()
    (out / "compare.rrd").write_text("precious")
    code, err = _cli(capsys, "view", ros1_bag, "--compare", "--save", out / "x.rrd", "--no-audio", "--no-images")
    assert code == 0, err
    assert (out / "compare.rrd").read_text() == "precious"
    assert (out / "x.compare.rrd").exists()


def test_two_recordings_with_one_trial_id_both_saved(tmp_path, ros1_bag, capsys):
    import shutil

    copy = tmp_path / "copy.bag"
    shutil.copy(ros1_bag, copy)
    code, err = _cli(capsys, "view", ros1_bag, copy, "--save", tmp_path / "out", "--no-audio", "--no-images")
    assert code == 0, err
    assert len(list((tmp_path / "out").glob("*.rrd"))) == 2


# --- finding 5: label stamps stay int64 -----------------------------------------------------------

@pytest.mark.parametrize("args", [["--stamp", str(2**70)], ["--drop-at", "1e308"], ["--drop-at", "1e12"], ["--stamp", "-1"]])
def test_label_stamps_beyond_int64_are_refused(tmp_path, capsys, args):
    from slipviz.labels.store import LabelStore

    store = tmp_path / "labels.toml"
    code, err = _cli(capsys, "label", "set", "t1", "--store", store, *args)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert LabelStore(store).get("t1") is None


def test_stored_stamp_beyond_int64_is_one_line(tmp_path, capsys):
    store = tmp_path / "labels.toml"
    store.write_text(f'[trials.t1]\ndrop_ns = {2**63}\nsource = "manual"\n')
    code, err = _cli(capsys, "label", "list", "--store", store)
    assert code == 2 and "int64" in err


# --- finding 9: recover with an incomplete journal keeps the live labels --------------------------

def test_recover_refuses_to_drop_labels_an_incomplete_journal_lacks(tmp_path, capsys):
    from slipviz.labels.errors import LabelError
    from slipviz.labels.store import LabelStore

    store = LabelStore(tmp_path / "labels.toml")
    store.set_drop("a", drop_s=1.0)
    store.set_drop("b", drop_s=2.0)
    lines = store.journal.path.read_bytes().splitlines(keepends=True)
    store.journal.path.write_bytes(lines[0])
    before = store.path.read_bytes()
    with pytest.raises(LabelError, match="incomplete"):
        store.recover()
    assert store.path.read_bytes() == before and set(LabelStore(store.path).all()) >= {"a", "b"}
    code, err = _cli(capsys, "label", "recover", "--store", store.path)
    assert code == 2 and "nothing was changed" in err


# --- finding 6: symlink loops ---------------------------------------------------------------------

def test_symlink_loops_do_not_hang_the_walk(tmp_path, ros1_bag, capsys):
    import os
    import time

    from slipviz.recordings.source import find_recordings

    loop = tmp_path / "loop"
    loop.mkdir()
    for name in "abcd":
        os.symlink(".", loop / name)
    os.symlink(ros1_bag, loop / "again.bag")
    os.symlink(loop / "x1", loop / "x2")
    os.symlink(loop / "x2", loop / "x1")
    started = time.monotonic()
    found = find_recordings([loop, ros1_bag])
    assert time.monotonic() - started < 5
    assert len(found) == 1  # the bag and its symlink are one recording
    code, err = _cli(capsys, "inspect", tmp_path / "empty_loop")
    assert code == 2
    (tmp_path / "empty").mkdir()
    os.symlink(".", tmp_path / "empty" / "self")
    code, err = _cli(capsys, "inspect", tmp_path / "empty")
    assert code == 2 and "no recordings found" in err


# --- findings 8 and 11: topic profiles ------------------------------------------------------------

@pytest.mark.parametrize("text", ["topics = 5\n", "[topics]\nwrench = 5\n", "[topics]\nwrench = [1, 2]\n", "name = 3\n",
                                  "[topics]\nwrench = []\n", "[topics]\nbogus = '/x'\n", "\x00\xff"])
def test_bad_profiles_are_one_line(tmp_path, ros1_bag, capsys, text):
    profile = tmp_path / "p.toml"
    profile.write_bytes(text.encode("latin-1"))
    code, err = _cli(capsys, "inspect", "--profile", profile, ros1_bag)
    assert code == 2 and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("special", ["dir", "/dev/zero"])
def test_profile_that_is_no_file(tmp_path, ros1_bag, capsys, special):
    path = tmp_path / "d.toml" if special == "dir" else Path(special)
    if special == "dir":
        path.mkdir()
    code, err = _cli(capsys, "inspect", "--profile", path, ros1_bag)
    assert code == 2 and ("not a regular file" in err or "directory" in err)


def test_relative_topic_names_in_profiles(tmp_path):
    from test_bag_reader import T0, wrench_msg

    from slipviz.recordings.profile import TopicProfile

    ms = [(name, "geometry_msgs/msg/WrenchStamped", T0 + i * 10_000_000,
           lambda ts, t=T0 + i * 10_000_000: wrench_msg(ts, t, [0, 0, -5, 0, 0, 0]))
          for i in range(50) for name in ("chatter",)]
    path = write_bag(tmp_path / "t.bag", ms)
    profile = tmp_path / "p.toml"
    profile.write_text('[topics]\nwrench = "chatter"\n')
    rec = BagRecording(path, TopicProfile.from_toml(profile))
    assert rec.has("wrench")
    profile.write_text('[topics]\nwrench = "/chatter"\n')
    assert BagRecording(path, TopicProfile.from_toml(profile)).has("wrench")


def test_joint_states_only_names_what_features_need(tmp_path, capsys):
    from test_bag_reader import JOINTS

    ms = [m for m in trial_messages(duration_s=1.0, audio=False) if m[0] == JOINTS]
    path = write_bag(tmp_path / "joints.bag", ms)
    from slipviz.features.extract import extract_trial

    with pytest.raises(RecordingError, match="wrench") as info:
        extract_trial(BagRecording(path))
    assert "hand_rgb" in str(info.value) and len(str(info.value)) < 400


# --- finding 10: every message is one capped, printable line --------------------------------------

def test_format_problem_caps_and_escapes():
    from slipviz.errors import format_problem, one_line

    text = format_problem("/x/" + "d" * 500 + "/f.bag", "cannot open (" + "\x00\x1b[31m" * 4000 + ")", "check it", "/t\nopic")
    assert len(text) <= 400 and text.isprintable() and text.endswith("check it")
    assert one_line("a\nb\x1b[31mred") == "a b\\x1b[31mred"


def test_the_command_an_advice_names_is_never_cut():
    """The longest advice (the policy that never fires: ~180 characters with its command) stays whole, and the line
    with it still fits the CLI's cap; cut at 160, it read `sl ... ld MODEL`."""
    from slipviz.errors import MAX_LINE, format_problem
    from slipviz.evaluation.report import MODEL_FIX, NO_MODEL_FIX

    for fix in (MODEL_FIX, NO_MODEL_FIX):
        for path in ("results/" + "r" * 100 + ".json", "/" + "p" * 300 + "/result.json"):
            text = format_problem(path, "the alarm policy never fires " + "x" * 300, fix)
            assert text.endswith(fix) and len(text) <= MAX_LINE, text


def test_sqlite_file_named_bag_is_a_short_line(sqlite_bag, tmp_path, capsys):
    import shutil

    fake = tmp_path / "x.bag"
    shutil.copy(_db3(sqlite_bag), fake)
    code, err = _cli(capsys, "inspect", fake)
    assert code == 2 and len(err.strip()) < 400 and "rename it to x.db3" in err


def test_trial_ids_from_a_bag_are_printable(tmp_path, capsys):
    info = {"trial_id": "a\nb\x1b[31mred", "object": "book"}
    path = write_bag(tmp_path / "t.bag", trial_messages(duration_s=1.0, info=info, audio=False))
    assert BagRecording(path).meta.trial_id.isprintable()
    code = run(["inspect", str(path)])
    out = capsys.readouterr().out
    assert code == 0 and "\x1b[31m" not in out


# --- found by benchmarks/fuzz.py ------------------------------------------------------------------

def test_metadata_counts_that_are_no_numbers(tmp_path, capsys):
    import re

    path = write_bag(tmp_path / "t_mcap", trial_messages(audio=False, duration_s=1.0), "mcap")
    meta = path / "metadata.yaml"
    meta.write_text(re.sub(r"(message_count|nanoseconds): .*", r"\1: x", meta.read_text()))
    code, err = _cli(capsys, "inspect", path)
    assert code in (0, 2)


def test_replay_of_a_bag_corrupt_part_way(ros1_bag, small_model, tmp_path, capsys):
    data = bytearray(ros1_bag.read_bytes())
    middle = len(data) // 2
    data[middle : middle + 4096] = bytes(4096)
    broken = tmp_path / "broken.bag"
    broken.write_bytes(bytes(data))
    code, err = _cli(capsys, "replay", broken, "-m", small_model, "--as-fast-as-possible", "--no-images")
    assert code in (0, 2)


def test_online_audio_buffer_never_zero_fills_a_broken_stamp():
    from slipviz.features.modalities import MODALITIES, OnlineContext

    stream = MODALITIES["mic"].online_stream(OnlineContext(), 150_000_000)
    assert stream.accept(0, (np.zeros(1600, np.float32), 16000))
    assert not stream.accept(2147483000 * 10**9, (np.zeros(1600, np.float32), 16000))  # would be 23 TiB of zeros
    assert stream.total == 1600
    assert stream.accept(200_000_000, (np.zeros(1600, np.float32), 16000)) and stream.gaps == 1  # a real gap is filled


def test_metadata_types_and_topics_that_are_numbers(tmp_path, capsys):
    import re

    path = write_bag(tmp_path / "t_mcap", trial_messages(audio=False, duration_s=1.0), "mcap")
    meta = path / "metadata.yaml"
    text = re.sub(r"(\n\s+type): .*", r"\1: 1e400", meta.read_text(), count=2)
    meta.write_text(re.sub(r"(\n\s+name): .*", r"\1: 5", text, count=1))
    code, err = _cli(capsys, "inspect", path)
    assert code in (0, 2)


@pytest.mark.parametrize("command", ["score", "evaluate", "triage", "threshold"])
def test_a_dataset_of_the_other_ft_mode_is_one_line_naming_it_and_the_build(small_model, tiny_trials, tmp_path, capsys,
                                                                            command):
    """A model that reads F/T as the weight, given a dataset built with --ft wrench: the file and the build that
    fits, before any scoring (it said "features['ft'] has shape (438, 6), expected (n, 1)", no file, no fix)."""
    from slipviz.features.dataset import assemble

    dataset = tmp_path / "wrench.npz"
    assemble(tiny_trials, ft_mode="wrench").save(dataset)
    weight = tmp_path / "weight.npz"
    assemble(tiny_trials).save(weight)
    args = {"score": ["score", small_model, dataset, "-o", tmp_path / "s.csv"],
            "evaluate": ["evaluate", "--model", small_model, weight, dataset],  # two tables: each named before they join
            "triage": ["triage", dataset, "--model", small_model],
            "threshold": ["threshold", small_model, "--dataset", dataset, "--quantile", "0.9"]}[command]
    code, err = _cli(capsys, *args)
    assert code == 2 and "Traceback" not in err
    assert f"{dataset}: the model reads F/T as 'weight', this dataset holds it as 'wrench'" in err
    assert "--ft weight" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "s.csv").exists()


def test_evaluate_given_a_dataset_without_model_says_to_add_it(tiny_table, tmp_path, capsys):
    dataset = tmp_path / "ds.npz"
    tiny_table.save(dataset)
    code, err = _cli(capsys, "evaluate", dataset)
    assert code == 2 and f"{dataset}: is a dataset, not a result file" in err and "--model MODEL" in err


def test_evaluate_refuses_a_trial_given_twice(small_model, tiny_table, tmp_path, capsys):
    """The same dataset twice, or a copy beside it, counted every drop and minute twice (a new user's sweep)."""
    dataset, copy = tmp_path / "ds.npz", tmp_path / "copy.npz"
    tiny_table.save(dataset)
    tiny_table.save(copy)
    for args in ([dataset, dataset], [dataset, copy]):
        code, err = _cli(capsys, "evaluate", "--model", small_model, *args)
        assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1
        assert f"{args[1]}: trial {tiny_table.trials()[0]} is also in {dataset}; give each dataset once" in err


def test_train_names_a_missing_dataset_before_an_existing_model(small_model, tmp_path, capsys):
    code, err = _cli(capsys, "train", tmp_path / "nothere.npz", "-o", small_model)
    assert code == 2 and "nothere.npz: dataset not found" in err and "already there" not in err


def test_modalities_that_name_none_are_refused_not_read_as_all(tiny_table, tmp_path, capsys):
    dataset = tmp_path / "ds.npz"
    tiny_table.save(dataset)
    code, err = _cli(capsys, "train", dataset, "-o", tmp_path / "m.slipviz", "--modalities", "")
    assert code == 2 and "names no modality" in err and not (tmp_path / "m.slipviz").exists()


def test_a_dataset_whose_every_trial_is_excluded_says_so(tiny_trials):
    """It said "see the warnings above" with no warning above (a new user's sweep)."""
    from slipviz.features.dataset import DatasetError, assemble
    from slipviz.recordings.types import TrialLabel

    labels = {t.meta.trial_id: TrialLabel(t.meta.trial_id, excluded=True, reason="gripper failed") for t in tiny_trials}
    with pytest.raises(DatasetError, match=rf"all {len(tiny_trials)} trial\(s\) are excluded by the labels; include some"):
        assemble(tiny_trials, labels)


def test_a_report_or_a_set_where_a_file_is_is_refused_before_any_work(tmp_path, capsys):
    """`evaluate RESULTS -o FILE` said "File exists; check the path ..." after the report was built, and
    `synth FILE` gave errno text (a new user's sweep): now one line naming the folder wanted, first."""
    taken = tmp_path / "taken.txt"
    taken.write_text("mine")
    for args in (["evaluate", tmp_path / "no-results", "-o", taken], ["synth", taken, "-n", "1"],
                 ["evaluate", tmp_path / "no-results", "-o", taken / "sub"]):
        code, err = _cli(capsys, *args)
        assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
        assert f"{taken}: " in err and ("is not a folder" in err or "is not a directory" in err), err
    assert taken.read_text() == "mine"


def test_dataset_build_counts_a_skipped_recording_in_its_summary(tiny_bags, tmp_path, capsys):
    """One unreadable bag among good ones is skipped with a warning (exit 0, the rest is usable); the summary said
    nothing of it (a new user's sweep)."""
    from slipviz.features.dataset import FeatureTable, build_dataset

    broken = tmp_path / "trunc.mcap"
    whole = next(tiny_bags[0].glob("*.mcap")) if tiny_bags[0].is_dir() else tiny_bags[0]
    broken.write_bytes(whole.read_bytes()[:2000])
    skipped: list[Path] = []
    with pytest.warns(RecordingWarning, match="trunc.mcap: skipped: cannot open"):
        build_dataset([*tiny_bags[:2], broken], workers=1, on_skip=skipped.append)
    assert skipped == [broken]
    code = run(["dataset", "build", *map(str, (*tiny_bags[:2], broken)), "-o", str(tmp_path / "ds.npz"),
                "--cache", str(tmp_path / "cache"), "-j", "1"])
    summary = " ".join(capsys.readouterr().out.split())
    assert code == 0 and "from 2 trials" in summary and "; 1 recording(s) skipped as unusable (warned above)" in summary
    assert len(FeatureTable.load(tmp_path / "ds.npz").trials()) == 2
