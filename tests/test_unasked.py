"""Issue 26, "nothing changed unasked": each command that would merge, overwrite or apply something the user did
not ask for refuses with one line (or keeps what it replaces), on small generated data."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from slipviz.cli import run

from conftest import write_bags


def _one_line(err: str) -> str:
    """The one error line of stderr (a progress bar of work done before the problem could be seen aside)."""
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("Features ")]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def two_bags(tmp_path_factory) -> Path:
    """A folder of 2 short real trials."""
    folder = tmp_path_factory.mktemp("unasked") / "A"
    folder.mkdir()
    write_bags(folder, 2, ["book", "eraser"], seed=11)
    return folder


def test_dataset_build_refuses_the_same_recordings_twice(two_bags, tmp_path, capsys):
    copy = tmp_path / "A_copy"
    shutil.copytree(two_bags, copy)
    out = tmp_path / "ds.npz"
    code = run(["dataset", "build", str(two_bags), str(copy), "-o", str(out), "--cache", str(tmp_path / "cache"),
                "-j", "1"])
    line = _one_line(capsys.readouterr().err)
    assert code == 2 and not out.exists()
    trial = sorted(d.name for d in two_bags.iterdir())[0]
    assert trial in line and "A_copy" in line and str(two_bags / trial) in line and "once" in line
    assert "2 trials" in line  # both duplicated ids are counted


def test_a_drop_past_the_end_is_refused_without_the_recording_once_the_store_knows_it(two_bags, tmp_path, capsys):
    from slipviz.labels.store import LabelStore

    bag = sorted(two_bags.iterdir())[0]
    store = tmp_path / "labels.toml"
    assert run(["label", "set", bag.name, "--drop-at", "1.0", "--recording", str(bag), "--store", str(store)]) == 0
    record = LabelStore(store).get(bag.name)
    assert record.end_ns is not None and record.end_ns > record.start_ns  # learnt with the start
    before = (store.read_bytes(), (tmp_path / "labels.toml.journal.jsonl").read_bytes())
    capsys.readouterr()
    assert run(["label", "set", bag.name, "--drop-at", "99", "--store", str(store)]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "99.000 s lies outside" in line and "--force" in line and str(store) in line
    assert (store.read_bytes(), (tmp_path / "labels.toml.journal.jsonl").read_bytes()) == before  # nothing journaled
    assert run(["label", "set", bag.name, "--drop-at", "2.0", "--store", str(store)]) == 0  # inside: as before
    assert run(["label", "set", bag.name, "--drop-at", "99", "--store", str(store), "--force"]) == 0


def test_auto_labels_teach_the_store_the_end_too(tmp_path):
    from slipviz.labels.errors import LabelError
    from slipviz.labels.store import LabelStore

    store = LabelStore(tmp_path / "labels.toml")
    store.set_meta("t1", start_ns=10**18, end_ns=10**18 + 5_500_000_000)  # what `label auto --apply` fills in
    with pytest.raises(LabelError, match="outside trial 't1' \\(0 to 5.500 s\\)"):
        store.check_drop("t1", drop_s=99.0)
    store.check_drop("t1", drop_s=5.0)


def test_a_store_written_before_ends_were_learnt_loads_and_checks_as_before(tmp_path):
    from slipviz.labels.store import LabelStore

    path = tmp_path / "old.toml"
    path.write_text('format = "slipviz-labels"\nversion = 1\njournal_seq = 0\n\n[trials.t1]\ndrop_s = 1.0\n'
                    'start_ns = 1000000000000000000\nsource = "manual"\nwho = "a"\nwhen = "2024-01-01T00:00:00.000Z"\n\n'
                    '[summary]\ntrials = 1\ncomplete = true\n')
    store = LabelStore(path)
    assert store.get("t1").end_ns is None
    store.check_drop("t1", drop_s=99.0)  # no end known: stored, as before
    store.set_drop("t1", drop_s=99.0)
    assert store.get("t1").drop_s == 99.0 and store.get("t1").end_ns is None


SYNTH = ("--resolution", "32x24", "--duration", "2.0", "--camera-rate", "10", "-j", "1", "--objects", "book")


def _manifest(folder: Path) -> dict:
    import json

    return json.loads((folder / "manifest.json").read_text())


def test_synth_into_a_folder_with_trials_keeps_them_in_the_manifest(tmp_path, capsys):
    out = tmp_path / "bags"
    assert run(["synth", str(out), "--trials", "1", "--seed", "1", *SYNTH]) == 0
    first = _manifest(out)["trials"]
    assert run(["synth", str(out), "--trials", "1", "--seed", "2", *SYNTH]) == 0
    assert "lists 2 trials" in capsys.readouterr().out
    merged = _manifest(out)
    ids = [t["trial_id"] for t in merged["trials"]]
    assert ids[0] == first[0]["trial_id"] and len(ids) == 2 and merged["trials"][0] == first[0]
    assert merged["total_bytes"] == sum(f["bytes"] for t in merged["trials"] for f in t["files"])
    assert all((out / t["path"]).exists() for t in merged["trials"])
    assert run(["synth", str(out), "--trials", "1", "--seed", "2", *SYNTH]) == 0  # the same trial again: in place
    assert [t["trial_id"] for t in _manifest(out)["trials"]] == ids


def test_synth_refuses_other_settings_or_an_id_standing_for_another_trial(tmp_path, capsys):
    out = tmp_path / "bags"
    assert run(["synth", str(out), "--trials", "2", "--seed", "1", *SYNTH]) == 0
    before = (out / "manifest.json").read_bytes()
    capsys.readouterr()
    assert run(["synth", str(out), "--trials", "1", "--seed", "3", *SYNTH, "--duration", "3.0"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "manifest.json" in line and "(duration_s differs)" in line and "another folder" in line  # which setting, by name
    # --failed-fraction 1 makes the first trial fail: the same id, another trial
    assert run(["synth", str(out), "--trials", "2", "--seed", "1", *SYNTH, "--failed-fraction", "0.5"]) == 2
    line = _one_line(capsys.readouterr().err)
    assert "is already there as another trial" in line
    assert (out / "manifest.json").read_bytes() == before
    assert sorted(p.name for p in out.iterdir()) == sorted([*(t["path"] for t in _manifest(out)["trials"]), "manifest.json"])


def test_a_merged_manifest_keeps_the_commands_that_made_its_trials():
    from slipviz.recordings.synth.generate import merged_manifest

    earlier = {"command": "slipviz synth b --seed 1", "trials": [{"trial_id": "a", "n": 1}, {"trial_id": "b", "n": 1}]}
    new = {"command": "slipviz synth b --seed 2", "trials": [{"trial_id": "b", "n": 2}, {"trial_id": "c", "n": 2}]}
    merged = merged_manifest(earlier, new)
    assert merged["trials"] == [{"trial_id": "a", "n": 1}, {"trial_id": "b", "n": 2}, {"trial_id": "c", "n": 2}]
    assert merged["command"] == "slipviz synth b --seed 2" and merged["earlier_commands"] == ["slipviz synth b --seed 1"]
    assert "earlier_commands" not in merged_manifest(new, new)  # the same command again adds nothing


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory) -> Path:
    from test_threshold import make_table

    path = tmp_path_factory.mktemp("unasked_ds") / "ds.npz"
    make_table(n_trials=18, seed=4).save(path)
    return path


def test_train_replaces_a_model_only_with_force_and_keeps_the_old_one(small_dataset, tmp_path, capsys):
    from slipviz.model.pipeline import SlipDetector

    model = tmp_path / "model.slipviz"
    train = ["train", str(small_dataset), "-o", str(model), "--epochs", "1", "--batch-size", "256"]
    assert run(train) == 0
    old = SlipDetector.load(model)
    old.set_threshold(old.threshold_ * 2, "set by hand")
    old.save(model)
    before = model.read_bytes()
    capsys.readouterr()
    assert run(train) == 2
    line = _one_line(capsys.readouterr().err)
    assert str(model) in line and "--force" in line and "model.slipviz.prev" in line
    assert model.read_bytes() == before and not (tmp_path / "model.slipviz.prev").exists()
    assert run([*train, "--force", "--seed", "1"]) == 0
    assert "kept as" in capsys.readouterr().out
    assert (tmp_path / "model.slipviz.prev").read_bytes() == before  # the old model, its history included
    kept = SlipDetector.load(tmp_path / "model.slipviz.prev")
    assert [h["source"] for h in kept.threshold_history_][-1] == "set by hand"
    assert model.read_bytes() != before and len(SlipDetector.load(model).threshold_history_) == 1


def _free_port() -> int:
    import socket

    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _accepts(host: str, port: int) -> bool:
    import socket

    try:
        socket.create_connection((host, port), timeout=2).close()
        return True
    except OSError:
        return False


def test_serve_web_listens_on_this_machine_only_unless_bind_says_otherwise():
    import rerun as rr

    from slipviz.viz.output import DEFAULT_BIND, OutputError, RerunOutput, serve_grpc

    assert RerunOutput.choose(serve_web=True).bind == DEFAULT_BIND == "127.0.0.1"
    assert RerunOutput.choose(serve_web=True, bind="0.0.0.0").bind == "0.0.0.0"
    assert RerunOutput.choose(serve_web=True, bind="localhost").bind == "127.0.0.1"
    with pytest.raises(OutputError, match="--bind 'everywhere': not an IP address"):
        RerunOutput.choose(serve_web=True, bind="everywhere")
    with pytest.raises(OutputError, match="add --serve-web"):
        RerunOutput.choose(save="x.rrd", bind="0.0.0.0")
    for bind, reached_from_another_address in (("127.0.0.1", False), ("0.0.0.0", True)):
        port = _free_port()
        rec = rr.RecordingStream("slipviz-bind-test")
        url = serve_grpc(rec, bind, None, port=port)
        try:
            assert url == f"rerun+http://127.0.0.1:{port}/proxy" and _accepts("127.0.0.1", port)
            assert _accepts("127.0.0.2", port) is reached_from_another_address  # another address of this host
        finally:
            rec.disconnect()


def test_view_help_says_where_serve_web_listens(capsys):
    assert run(["view", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--bind" in text and "127.0.0.1" in text


def test_a_policy_that_never_fires_says_so_and_is_warned_about(small_dataset, tmp_path, capsys):
    import math

    from slipviz.evaluation.policy import tune
    from slipviz.evaluation.report import load_result, save_result
    from slipviz.model.policy import NEVER_FIRES, AlarmPolicy

    silent = AlarmPolicy(math.inf, k=1, n=1)
    assert silent.never_fires and silent.describe() == NEVER_FIRES and "over inf" not in silent.describe()
    assert "over 1.5" in AlarmPolicy(1.5).describe()
    table = tune([5.0, 5.0, 5.0, 9.0], ["a"] * 4, [-0.3, -0.2, -0.1, 0.0], budget_per_min=0.0).format_table()
    assert "nan" not in table  # no delay where nothing is detected: "-"

    result_file = tmp_path / "results" / "r.npz"
    result_file.parent.mkdir()
    assert run(["train", str(small_dataset), "-o", str(tmp_path / "m.slipviz"), "--epochs", "1", "--batch-size", "256",
                "--result", str(result_file)]) == 0
    result = load_result(result_file)
    assert result.extra.get("policy"), "training tunes an alarm policy"
    result.extra["policy"]["rule"] = silent.to_dict()  # what the tuner picks when no threshold meets the budget
    save_result(result, result_file)
    from slipviz.evaluation.report import warn_silent_policies

    with pytest.warns(UserWarning, match="never fires"):  # what train and ablate call after their summary
        assert "m.slipviz" in warn_silent_policies([load_result(result_file)], tmp_path / "m.slipviz")
    capsys.readouterr()
    assert run(["evaluate", str(result_file.parent), "-o", str(tmp_path / "report")]) == 0
    captured = capsys.readouterr()
    warned = [ln for ln in captured.err.splitlines() if ln.startswith("warning:")]
    assert len(warned) == 1 and NEVER_FIRES in warned[0] and result.row_name in warned[0], captured.err
    assert "over inf" not in captured.out and "never fires" in captured.out
