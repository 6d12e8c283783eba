"""The fused detector as a product: a FrameDetector that saves, loads, trains from the CLI, shows and replays."""

from __future__ import annotations

import numpy as np
import pytest

from slipviz.model.contract import FrameDetector, load_model
from slipviz.model.errors import ModelError
from slipviz.model.fusion import FusedDetector
from slipviz.model.policy import AlarmPolicy

TICKS = 30
SMALL = dict(bottleneck=None, max_epochs=2, patience=1, batch_size=256)


def rows(n_trials: int, seed: int):
    """Trials of TICKS rows, the last 5 a slip seen by F/T; the microphone is noise."""
    rng = np.random.default_rng(seed)
    label = np.tile(np.r_[np.zeros(TICKS - 5), np.ones(5)], n_trials).astype(int)
    ft = rng.normal(100, 10, (len(label), 1))
    ft[label == 1] += 60.0
    mic = rng.normal(0, 1, (len(label), 13))
    return {"ft": ft.astype(np.float32), "mic": mic.astype(np.float32)}, label


@pytest.fixture(scope="module")
def fused():
    train, label = rows(12, 1)
    tune, tune_label = rows(6, 2)
    return FusedDetector(("ft", "mic"), seed=0, **SMALL).fit(
        {k: v[label == 0] for k, v in train.items()}, {k: v[tune_label == 0] for k, v in tune.items()},
        context={"protocol": "trial", "seed": 0, "condition": "all"}, tune_features=tune, tune_label=tune_label,
    )


def test_fused_detector_is_a_frame_detector(fused):
    assert isinstance(fused, FrameDetector)
    test, _ = rows(3, 3)
    val = np.quantile(fused.validation_scores_, 0.9)
    assert fused.threshold_ == pytest.approx(val)
    assert "quantile 0.9" in fused.threshold_history_[0]["source"]
    assert fused.training_context_["protocol"] == "trial"
    np.testing.assert_array_equal(fused.predict(test), (fused.score_samples(test) > fused.threshold_).astype(np.int8))
    np.testing.assert_array_equal(fused.alarms(test), fused.score_samples(test) > fused.threshold_)
    with pytest.raises(ModelError, match="kind 'sap'"):
        fused.score_samples(test, kind="sap")
    with pytest.raises(ModelError, match="val_features"):
        FusedDetector(("ft", "mic")).fit(test)


def test_fused_round_trip_threshold_and_policy(fused, tmp_path):
    test, _ = rows(3, 3)
    fused.set_threshold(fused.threshold_ * 1.5, "test")
    fused.set_alarm_policy(AlarmPolicy(fused.threshold_, k=2, n=3), "test policy")
    path = tmp_path / "late.slipviz"
    fused.save(path)
    back = load_model(path)
    assert type(back) is FusedDetector and back.rule_ == fused.rule_
    np.testing.assert_array_equal(back.score_samples(test), fused.score_samples(test))
    for name, s in fused.member_surprises(test).items():
        np.testing.assert_array_equal(back.member_surprises(test)[name], s)
    assert back.threshold_ == fused.threshold_ and [h["source"] for h in back.threshold_history_] == [h["source"] for h in fused.threshold_history_]
    assert back.alarm_policy_ == fused.alarm_policy_ and back.alarm_policy_source_ == "test policy"
    np.testing.assert_array_equal(back.alarms(test, np.repeat(["a", "b", "c"], TICKS)), fused.alarms(test, np.repeat(["a", "b", "c"], TICKS)))
    assert back.training_context_ == fused.training_context_
    assert FusedDetector.load(path).rule_ == fused.rule_


def test_foreign_or_garbled_fused_file_is_one_line(fused, tmp_path):
    from safetensors.numpy import load_file, save_file
    import json

    from slipviz.model.io import HEADER_KEY, read_model_file

    path = tmp_path / "late.slipviz"
    fused.save(path)
    header, tensors = read_model_file(path)
    bad = [tmp_path / "garbage.slipviz"]
    bad[0].write_bytes(b"\x00" * 64)
    cases = {
        "no_calibration": ({k: v for k, v in tensors.items() if not k.startswith("calibrator.")}, header),
        "no_member_weights": ({k: v for k, v in tensors.items() if not k.startswith("member.ft.detector.ae.")}, header),
        "bad_rule": (tensors, {**header, "rule": "median:ft"}),
        "bad_members": (tensors, {**header, "member_order": ["ft"]}),
    }
    for name, (t, h) in cases.items():
        target = tmp_path / f"{name}.slipviz"
        save_file(dict(t), str(target), metadata={HEADER_KEY: json.dumps(h)})
        bad.append(target)
    for target in bad:
        with pytest.raises(ModelError) as info:
            load_model(target)
        message = str(info.value)
        assert len(message.splitlines()) == 1 and str(target) in message, message
    assert load_file(str(path))  # the original is untouched


def test_context_lag_fused_round_trips_and_a_garbled_lag_is_one_line(tmp_path):
    from safetensors.numpy import save_file
    import json

    from slipviz.model.io import HEADER_KEY, read_model_file

    train, label = rows(6, 4)
    trial = np.repeat([f"t{i}" for i in range(6)], TICKS)
    normal = label == 0
    det = FusedDetector(("ft", "mic"), context_lag=5, context_modality="ft", seed=0, **SMALL).fit(
        {k: v[normal] for k, v in train.items()}, {k: v[normal] for k, v in train.items()},
        trial_id=trial[normal], val_trial_id=trial[normal],
    )
    assert "ft_rel" in det.detectors_
    path = tmp_path / "ctx.slipviz"
    det.save(path)
    back = load_model(path)
    assert (back.context_lag, back.context_modality) == (5, "ft") and list(back.detectors_) == list(det.detectors_)
    test, _ = rows(2, 5)
    test_trial = np.repeat(["a", "b"], TICKS)
    np.testing.assert_array_equal(back.score_samples(test, trial_id=test_trial), det.score_samples(test, trial_id=test_trial))
    # the context member's input given row by row (online) instead of by trial (offline): the same scores
    stream = back.history_stream()
    relative_rows = np.concatenate([stream.push({m: v[i : i + 1] for m, v in test.items()})["relative_rows"]
                                    for i in range(TICKS)])
    first = {k: v[:TICKS] for k, v in test.items()}
    np.testing.assert_allclose(back.fuse(back.member_surprises(first, relative_rows=relative_rows)),
                               det.score_samples(first, trial_id=test_trial[:TICKS]), rtol=1e-6, atol=1e-6)
    with pytest.raises(ModelError, match="trial_id"):
        back.score_samples(test)
    header, tensors = read_model_file(path)
    for lag in (0, "5", 2.5):
        target = tmp_path / f"lag-{lag}.slipviz"
        save_file(dict(tensors), str(target), metadata={HEADER_KEY: json.dumps({**header, "params": {**header["params"], "context_lag": lag}})})
        with pytest.raises(ModelError) as info:
            load_model(target)
        assert len(str(info.value).splitlines()) == 1 and str(target) in str(info.value)


# ---------------------------------------------------------------- training from the library and the CLI


def test_late_fusion_tunes_on_validation_trials_only(tiny_table, monkeypatch):
    from slipviz.evaluation.experiment import TrainConfig, fit_detector, tune_policy
    from slipviz.evaluation.split import make_split
    from slipviz.evaluation.threshold import tuning_and_test_masks
    from slipviz.model.pipeline import SlipDetector

    table = tiny_table.with_modalities(("ft", "mic"))
    split = make_split(table, "trial", 0)
    seen = {}
    fit = FusedDetector.fit

    def spy(self, features, val_features=None, **kw):
        seen["tune"] = {k: np.asarray(v).copy() for k, v in kw["tune_features"].items()}
        return fit(self, features, val_features, **kw)

    monkeypatch.setattr(FusedDetector, "fit", spy)
    config = TrainConfig(max_epochs=2, patience=1, max_false_alarms_per_min=1.0, fusion="late")
    det = fit_detector(table, split, config, ("ft", "mic"))
    assert isinstance(det, FusedDetector) and set(det.detectors_) == {"ft", "mic", "early"} and det.rule_table_
    tuning, test = tuning_and_test_masks(table, split)
    assert not (tuning & test).any()
    np.testing.assert_array_equal(seen["tune"]["ft"], table.features["ft"][tuning])
    tuned = tune_policy(det, table, split, 1.0)
    assert det.alarm_policy_ == tuned.policy
    assert isinstance(fit_detector(table, split, TrainConfig(max_epochs=1), ("ft", "mic")), SlipDetector)  # default: early
    with pytest.raises(ModelError, match="fusion 'middle'"):
        TrainConfig(fusion="middle")


@pytest.fixture(scope="module")
def late_cli(tiny_bags, tmp_path_factory):
    from conftest import build_dataset

    return build_dataset(tiny_bags, tmp_path_factory.mktemp("late"), "--modalities", "ft,mic")


@pytest.fixture(scope="module")
def late_model(late_cli):
    """`slipviz train --fusion late` on the tiny F/T + mic dataset: (work folder, model path, what it printed)."""
    import contextlib
    import io

    from slipviz.cli import run

    model = late_cli / "late.slipviz"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = run(["train", str(late_cli / "ds.npz"), "-o", str(model), "--epochs", "2", "--fusion", "late"])
    assert code == 0
    return late_cli, model, printed.getvalue()


def test_train_fusion_late_cli_and_score_columns(late_model, capsys):
    import csv

    from slipviz.cli import run

    work, model, text = late_model
    assert "late fusion:" in text and "AUROC" in text, text
    det = load_model(model)
    assert isinstance(det, FusedDetector) and det.alarm_policy_ is not None
    assert run(["score", str(model), str(work / "ds.npz"), "-o", str(work / "s.csv")]) == 0
    rows = list(csv.DictReader(open(work / "s.csv")))
    assert {"nap", "surprise_ft", "surprise_mic", "surprise_early", "alarm", "split"} <= set(rows[0])
    assert "sap" not in rows[0]
    capsys.readouterr()  # score's progress bar
    assert run(["train", str(work / "ds.npz"), "-o", str(work / "x.slipviz"), "--fusion", "middle"]) == 2
    err = capsys.readouterr().err
    assert "fusion 'middle'" in err and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------- review: which sensor fired


def test_view_shows_one_lane_per_member(late_model, capsys):
    from rerun.chunk import RrdReader

    from slipviz.cli import run
    from slipviz.viz import entities as E

    work, model, _ = late_model
    bag = sorted((work / "bags").iterdir())[0]
    target = work / "view.rrd"
    assert run(["view", str(bag), "--model", str(model), "--save", str(target), "--no-images"]) == 0, capsys.readouterr().err
    stream = RrdReader(target).stream()
    nap_rows = sum(c.num_rows for c in stream.filter(content=E.detector_entity("late", "nap"), is_static=False).to_chunks())
    assert nap_rows > 10
    det = load_model(model)
    for member in det.detectors_:
        entity = E.detector_member_entity("late", member)
        assert entity == f"/detector/late/members/{member}"
        chunks = RrdReader(target).stream().filter(content=entity, is_static=False).to_chunks()
        assert sum(c.num_rows for c in chunks) == nap_rows, member
        style = RrdReader(target).stream().filter(content=entity, is_static=True).to_chunks()
        assert style, member


# ---------------------------------------------------------------- online


def online_and_offline(work, model):
    """The model, its replay of the first bag, that trial's table (every tick) and its offline scores."""
    from dataclasses import replace

    from slipviz.features.dataset import assemble, load_trials
    from slipviz.online import replay_recording

    det = load_model(model)
    bag = sorted((work / "bags").iterdir())[0]
    result = replay_recording(bag, det, speed=None)
    trial = load_trials([bag])[0]
    table = assemble([replace(trial, meta=replace(trial.meta, drop_ns=None))], None, det.modalities)
    offline = det.score_samples(table.features, trial_id=table.trial_id)
    assert np.array_equal(result.stamps_ns, table.stamp_ns)
    return det, result, table, offline


def test_online_fused_scores_and_alarms_equal_offline(late_model, one_torch_thread):
    work, model, _ = late_model
    det, result, table, offline = online_and_offline(work, model)
    # a member scores one row alone online and a batch offline: its NAP differs by float rounding (up to ~6e-4
    # relative measured here), which the continuous calibration passes on scaled by its local slope
    print("max |online - offline| fused score:", np.abs(result.scores - offline).max())
    # measured: 4e-4 on one split, 5.2e-3 on another (a steeper calibration at a low score)
    np.testing.assert_allclose(result.scores, offline, rtol=0, atol=1e-2)
    np.testing.assert_array_equal(result.alarms, det.policy.alarms(result.scores))
    if not (np.abs(offline - det.policy.threshold) < 5e-3).any():
        np.testing.assert_array_equal(result.alarms, det.alarms(table.features))


def test_replay_logs_one_lane_per_member(late_model, tmp_path, capsys, one_torch_thread):
    from rerun.chunk import RrdReader

    from slipviz.cli import run
    from slipviz.viz import entities as E

    work, model, _ = late_model
    bag = sorted((work / "bags").iterdir())[0]
    target = tmp_path / "live.rrd"
    code = run(["replay", str(bag), "--model", str(model), "--as-fast-as-possible", "--save", str(target), "--no-images"])
    assert code == 0, capsys.readouterr().err
    count = lambda entity: sum(c.num_rows for c in RrdReader(target).stream().filter(content=entity, is_static=False).to_chunks())  # noqa: E731
    ticks = count(E.detector_entity("late", "nap"))
    assert ticks > 10
    for member in load_model(model).detectors_:
        assert count(E.detector_member_entity("late", member)) == ticks, member


def test_replay_member_thread_is_opt_in_with_the_same_alarms(late_model, capsys, monkeypatch, one_torch_thread):
    """`replay` scores every member on its own thread unless `--member-thread` hands the widest member to a second
    one; the alarms and verdicts printed are the same either way."""
    import importlib

    from slipviz.cli import run

    replay_module = importlib.import_module("slipviz.online.replay")  # the package's `replay` is the function
    asked = []
    real = replay_module.OnlineDetector

    def spied(*args, **kwargs):
        online = real(*args, **kwargs)
        asked.append(online._executor is not None)
        return online

    monkeypatch.setattr(replay_module, "OnlineDetector", spied)
    work, model, _ = late_model
    bag = sorted((work / "bags").iterdir())[0]
    printed = {}
    for flag in ("--member-thread", None):
        code = run(["replay", str(bag), "--model", str(model), "--as-fast-as-possible", *([flag] if flag else [])])
        captured = capsys.readouterr()
        assert code == 0, captured.err
        printed[flag] = [line.split("latency")[0] for line in captured.out.splitlines()]
    assert asked == [True, False]
    assert printed["--member-thread"] == printed[None] and any("slips detected" in l for l in printed["--member-thread"])


# ---------------------------------------------------------------- ablation: both fusions side by side


def test_ablate_fusion_both_reports_members(late_cli, tmp_path, capsys):
    from slipviz.cli import run
    from slipviz.evaluation.report import load_result

    out = tmp_path / "abl"
    code = run(["ablate", str(late_cli / "ds.npz"), "-o", str(out), "--protocols", "trial", "--conditions", "all", "--epochs", "2",
                "--fusion", "both", "-j", "1"])
    assert code == 0, capsys.readouterr().err
    names = sorted(p.name for p in out.glob("*.npz"))
    # single sensors once; the fused set early and late, in two files
    assert names == ["trial__all__force-torque.npz", "trial__all__ft+mic.npz", "trial__all__ft+mic__late.npz",
                     "trial__all__microphone.npz"], names
    late = load_result(out / "trial__all__ft+mic__late.npz")
    assert late.fusion == "late" and late.row_name == "ft+mic (late fusion)"
    assert set(late.member_metrics()) == {"ft", "mic", "early"}
    assert load_result(out / "trial__all__ft+mic.npz").fusion == "early"
    capsys.readouterr()
    assert run(["evaluate", str(out), "-o", str(tmp_path / "rep")]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "| ft+mic (late fusion) | slipviz, split by trial |" in md
    members = md.split("## Late fusion: each member's test AUROC")[1]
    row = next(line for line in members.splitlines() if line.startswith("| ft+mic | all | trial |"))
    rule = late.extra["training"]["rule"]
    assert rule in row and f"{late.member_metrics()['ft']:.4f}".lstrip("0") in row
    capsys.readouterr()
    assert run(["ablate", str(late_cli / "ds.npz"), "-o", str(tmp_path / "x"), "--fusion", "middle"]) == 2
    err = capsys.readouterr().err
    assert "fusion 'middle'" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()


def test_view_marks_the_trials_the_model_was_fitted_on(late_model, capsys):
    """A training trial scores in-sample (far under any new trial): its card and NAP legend say so."""
    from rerun.chunk import RrdReader

    from slipviz.cli import run
    from slipviz.evaluation.split import trial_role
    from slipviz.recordings.source import open_recording
    from slipviz.viz import entities as E

    work, model, _ = late_model
    context = load_model(model).training_context_
    assert set(context["trials"]) == {"train", "validation", "test"} and context["trials"]["train"]
    by_role = {}
    for bag in sorted((work / "bags").iterdir()):
        by_role.setdefault(trial_role(context, open_recording(bag).meta.trial_id), bag)
    assert {"train", "test"} <= set(by_role)

    def logged(bag, name):
        target = work / f"{name}.rrd"
        assert run(["view", str(bag), "--model", str(model), "--save", str(target), "--no-images"]) == 0, capsys.readouterr().err
        texts = []
        for entity in (E.TRIAL, E.detector_entity("late", "nap"), E.EVENTS):
            for chunk in RrdReader(target).stream().filter(content=entity).to_chunks():
                batch = chunk.to_record_batch()  # component columns only: a timeline column needs pandas to convert
                texts += [str(batch.column(n).to_pylist()) for n in batch.schema.names if n.split(":")[-1] in ("text", "names")]
        return " ".join(texts)

    trained = logged(by_role["train"], "trained")
    assert "TRAINED ON THIS TRIAL: in-sample scores" in trained and "late fused surprise (trained on this trial: in-sample)" in trained
    assert "late was trained on this trial" in trained  # the events log too
    held_out = logged(by_role["test"], "held_out")
    assert "(test trial)" in held_out and "in-sample" not in held_out and "late fused surprise" in held_out
    assert trial_role({}, "anything") is None  # a model from before trials were stored marks nothing


# ---------------------------------------------------------------- causal context from the CLI


@pytest.fixture(scope="module")
def context_model(late_cli):
    """`slipviz train --fusion late --context-lag 5` on the tiny F/T + mic dataset: (work folder, model path, printed)."""
    import contextlib
    import io

    from slipviz.cli import run

    model = late_cli / "context.slipviz"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = run(["train", str(late_cli / "ds.npz"), "-o", str(model), "--epochs", "2", "--fusion", "late",
                    "--context-lag", "5"])
    assert code == 0
    return late_cli, model, printed.getvalue()


def test_train_context_lag_builds_the_member_and_every_scorer_gives_it_the_trials(context_model, capsys):
    import csv

    from slipviz.cli import run
    from slipviz.engine import one_thread
    from slipviz.features.context import relative
    from slipviz.features.dataset import FeatureTable

    work, model, text = context_model
    det = load_model(model)
    assert (det.context_lag, det.context_modality) == (5, "ft") and "ft_rel" in det.detectors_
    assert "ft_rel" in text, text  # the training summary names the member
    # `slipviz score` (one trial per call) gives what the model gives the whole table with its trial ids
    table = FeatureTable.load(work / "ds.npz").with_modalities(det.modalities)
    out = work / "context-scores.csv"
    assert run(["score", str(model), str(work / "ds.npz"), "-o", str(out)]) == 0, capsys.readouterr().err
    with open(out, newline="") as handle:
        written = np.array([float(r["nap"]) for r in csv.DictReader(handle)])
    with one_thread():  # as `score` scores (a matrix product's rounding depends on its thread count)
        np.testing.assert_allclose(written, det.score_samples(table.features, trial_id=table.trial_id), rtol=1e-6)
        # and its context member saw each row relative to its own trial's last 5 ticks, never the previous trial's
        member = det.detectors_["ft_rel"]
        np.testing.assert_allclose(det.member_scores(table.features, table.trial_id)["ft_rel"],
                                   member.score_samples({"ft": relative(table.features["ft"], table.trial_id, 5)}),
                                   rtol=1e-6)
    # `threshold` and `view` score through the same model (without the trial ids it refuses: "trial_id")
    assert run(["threshold", str(model), "-d", str(work / "ds.npz"), "--max-false-alarms-per-min", "1"]) == 0, \
        capsys.readouterr().err
    bag = sorted((work / "bags").iterdir())[0]
    assert run(["view", str(bag), "--model", str(model), "--save", str(work / "context.rrd"), "--no-images"]) == 0
    assert "cannot score" not in capsys.readouterr().err


def test_online_context_lag_model_equals_offline(context_model, one_torch_thread):
    work, model, _ = context_model
    det, result, table, offline = online_and_offline(work, model)
    # the same inputs (the context rows are equal exactly); the context member's NAP of one row differs from a
    # batch's by float rounding (1.2e-3 relative measured), which its calibration passes on scaled by its slope:
    # 1.9 % of the fused score at the first tick, 4e-4 elsewhere
    np.testing.assert_allclose(result.scores, offline, rtol=0.03)
    np.testing.assert_array_equal(result.alarms, det.policy.alarms(result.scores))
    if not (np.abs(offline - det.policy.threshold) < 0.03 * np.abs(offline)).any():
        np.testing.assert_array_equal(result.alarms, det.alarms(table.features, table.trial_id))


@pytest.mark.parametrize("args, expected", [
    (["--context-lag", "5"], "add --fusion late"),
    (["--context-lag", "0", "--fusion", "late"], "--context-lag 0"),
    (["--context-lag", "5", "--fusion", "late", "--protocol", "paper"], "use --protocol trial"),
    (["--context-lag", "5", "--fusion", "late", "--modalities", "mic"], "no F/T"),
])
def test_bad_context_lag_is_one_line(late_cli, capsys, args, expected):
    from slipviz.cli import run

    code = run(["train", str(late_cli / "ds.npz"), "-o", str(late_cli / "never.slipviz"), "--epochs", "1", *args])
    err = capsys.readouterr().err
    assert code != 0 and expected in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (late_cli / "never.slipviz").exists()


def test_view_and_replay_mark_the_same_alarms_the_policy_raises(late_model, tmp_path, capsys, one_torch_thread):
    """The offline view marks the model's alarm policy's alarms (not every tick over the threshold), as replay does."""
    from rerun.chunk import RrdReader

    from slipviz.cli import run
    from slipviz.viz import entities as E

    work, model, _ = late_model
    det, result, table, offline = online_and_offline(work, model)
    bag = sorted((work / "bags").iterdir())[0]
    assert det.alarm_policy_ is not None
    marks = {}
    for command, target in (("view", tmp_path / "view.rrd"), ("replay", tmp_path / "replay.rrd")):
        extra = ["--as-fast-as-possible"] if command == "replay" else []
        assert run([command, str(bag), "--model", str(model), "--save", str(target), "--no-images", *extra]) == 0, \
            capsys.readouterr().err
        marks[command] = sum(c.num_rows for c in RrdReader(target).stream().filter(
            content=E.detector_entity("late", "alarm"), is_static=False).to_chunks())
    assert marks["view"] == int(det.policy.alarms(offline).sum())  # view scores the trial offline, in one batch
    assert marks["replay"] == int(result.alarms.sum()) == int(det.policy.alarms(result.scores).sum())  # tick by tick
    # the same alarms wherever float rounding cannot flip a tick (this bag is a validation trial: the tuned
    # threshold can sit one ulp under one of its scores)
    if not (np.abs(offline - det.policy.threshold) < 5e-3).any():
        assert marks["view"] == marks["replay"]
