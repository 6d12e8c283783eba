"""Threshold analysis on a small generated dataset with a real (tiny) trained model."""

from __future__ import annotations

import numpy as np
import pytest

from slipviz.cli import run
from slipviz.evaluation.experiment import TrainConfig, fit_detector
from slipviz.evaluation.split import make_split
from slipviz.evaluation.threshold import ThresholdError, analyse, apply, best_f1_threshold, tuning_and_test_masks
from slipviz.features.dataset import FeatureTable
from slipviz.model.pipeline import SlipDetector

TICKS = 40  # 4 s of 10 Hz rows per trial, the last 5 the slip window


def make_table(n_trials: int = 30, seed: int = 0) -> FeatureTable:
    rng = np.random.default_rng(seed)
    parts = {k: [] for k in ("trial_id", "object", "pattern", "condition", "stamp_ns", "t_s", "t_drop_s", "label", "ft", "mic")}
    for i in range(n_trials):
        label = np.zeros(TICKS, np.int8)
        label[-5:] = 1
        t_s = np.arange(TICKS) * 0.1
        ft = rng.normal(300, 5, (TICKS, 1)) + np.where(label[:, None] == 1, -250.0, 0.0)  # the weight falls
        mic = rng.normal(0, 1, (TICKS, 13)) + np.where(label[:, None] == 1, 4.0, 0.0)  # an impact
        parts["trial_id"].append(np.full(TICKS, f"t{i:02d}"))
        parts["object"].append(np.full(TICKS, ("book", "cup")[i % 2]))
        parts["pattern"].append(np.full(TICKS, "forward"))
        parts["condition"].append(np.full(TICKS, "moving"))
        parts["stamp_ns"].append(1_700_000_000_000_000_000 + i * 10**10 + (t_s * 1e9).astype(np.int64))
        parts["t_s"].append(t_s)
        parts["t_drop_s"].append(t_s - t_s[-5])
        parts["label"].append(label)
        parts["ft"].append(ft.astype(np.float32))
        parts["mic"].append(mic.astype(np.float32))
    cat = {k: np.concatenate(v) for k, v in parts.items()}
    return FeatureTable(
        features={"ft": cat.pop("ft"), "mic": cat.pop("mic")}, stale=np.zeros((len(cat["label"]), 2), bool),
        modalities=("ft", "mic"), **{k: (v.astype(str) if v.dtype.kind == "U" else v) for k, v in cat.items()},
    )


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("threshold")
    table = make_table()
    config = TrainConfig(seed=3, max_epochs=3, patience=2, batch_size=256, extra={"bottleneck": 8})
    detector = fit_detector(table, make_split(table, "trial", 3), config)
    table.save(root / "data.npz")
    detector.save(root / "model.slipviz")
    return table, detector, root


def test_tuning_rows_are_validation_trials_only(trained):
    table, detector, _ = trained
    split = make_split(table, "trial", 3)
    tuning, test = tuning_and_test_masks(table, split)
    val_trials = set(table.trial_id[split.val])
    assert set(table.trial_id[tuning]) == val_trials
    assert not (tuning & test).any() and not (tuning & split.train).any()
    assert table.label[tuning].sum() == 5 * len(val_trials)  # their slip rows come along
    paper = make_split(table, "paper", 3)
    assert table.label[tuning_and_test_masks(table, paper)[0]].sum() == 0  # paper: every slip row is in test


def test_quantile_reproduces_the_training_threshold(trained):
    table, detector, _ = trained
    result = analyse(detector, table, quantile=0.9)
    assert result.chosen.threshold == pytest.approx(detector.threshold_, rel=1e-6)  # same split, same rows, same scores
    assert not result.warnings
    names = [c.name for c in result.candidates]
    assert {"q0.5", "q0.999", "current", "chosen"} <= set(names)
    thresholds = [c.threshold for c in result.candidates]
    assert thresholds == sorted(thresholds)
    recalls = [c.recall for c in result.candidates]
    assert all(a >= b for a, b in zip(recalls, recalls[1:]))  # higher threshold, never more recall
    assert result.tuning.slip > 0 and "validation trials" in result.tuning.description
    assert result.test is not None and result.test_rows.slip > 0
    for c in result.candidates:
        assert c.false_alarms_per_min >= 0 and 0 <= c.quantile <= 1


def test_fpr_and_best_f1(trained):
    table, detector, _ = trained
    fpr = analyse(detector, table, fpr=0.05)
    assert fpr.chosen.frame_fpr <= 0.05 + 1e-9 and fpr.chosen.quantile == pytest.approx(0.95, abs=0.02)
    best = analyse(detector, table, best_f1_on="validation")
    assert best.chosen.f1 >= max(c.f1 for c in best.candidates if c.name != "chosen") - 1e-12
    score = np.array([0.1, 0.2, 0.3, 0.9, 1.0])
    assert best_f1_threshold(score, np.array([0, 0, 0, 1, 1])) == 0.3  # alarm = score > 0.3


def test_bad_requests_are_one_clear_error(trained):
    table, detector, _ = trained
    for kwargs, needle in (
        (dict(quantile=1.5), "strictly between 0 and 1"),
        (dict(quantile=0.9, fpr=0.1), "one way"),
        (dict(), "one way"),
        (dict(best_f1_on="test"), "only 'validation'"),
        (dict(best_f1_on="validation", protocol="paper"), "no slip rows in validation"),
        (dict(quantile=0.9, protocol="random"), "unknown split protocol"),
    ):
        with pytest.raises(ThresholdError, match=needle):
            analyse(detector, table, **kwargs)
    other_seed = analyse(detector, table, quantile=0.9, seed=11)
    assert any("trained on another" in w for w in other_seed.warnings)


def test_apply_keeps_history_and_saves(trained, tmp_path):
    table, detector, root = trained
    model = SlipDetector.load(root / "model.slipviz")
    result = analyse(model, table, quantile=0.97)
    apply(model, result, tmp_path / "m.slipviz")
    again = SlipDetector.load(tmp_path / "m.slipviz")
    assert again.threshold_ == pytest.approx(result.chosen.threshold)
    assert [h["value"] for h in again.threshold_history_] == pytest.approx([detector.threshold_, result.chosen.threshold])
    assert "quantile 0.97" in again.threshold_history_[-1]["source"]


def test_threshold_cli_table_plot_apply(trained, tmp_path, capsys):
    table, detector, root = trained
    model = tmp_path / "model.slipviz"
    model.write_bytes((root / "model.slipviz").read_bytes())
    png = tmp_path / "thr.png"
    assert run(["threshold", str(model), "--dataset", str(root / "data.npz"), "--quantile", "0.95", "--plot", str(png)]) == 0
    text = capsys.readouterr().out
    assert "chosen" in text and "FA/min" in text and "reported only" in text and "nothing written" in text
    assert png.read_bytes().startswith(b"\x89PNG")
    assert SlipDetector.load(model).threshold_ == detector.threshold_  # not applied
    assert run(["threshold", str(model), "--dataset", str(root / "data.npz"), "--best-f1-on", "validation", "--apply"]) == 0
    assert len(SlipDetector.load(model).threshold_history_) == 2
    capsys.readouterr()
    for argv, needle in (
        (["threshold", str(model), "--dataset", str(root / "data.npz"), "--quantile", "2"], "strictly between"),
        (["threshold", str(tmp_path / "none.slipviz"), "--dataset", str(root / "data.npz"), "--quantile", "0.9"], "no such model"),
        (["threshold", str(model), "--dataset", str(tmp_path / "none.npz"), "--quantile", "0.9"], "dataset not found"),
        # the plot's path, before the table (it was printed whole, then the path refused; a .jpg got PNG bytes)
        (["threshold", str(model), "--dataset", str(root / "data.npz"), "--quantile", "0.9", "--plot", str(tmp_path)],
         "ending in .png"),
        (["threshold", str(model), "--dataset", str(root / "data.npz"), "--quantile", "0.9", "--plot",
          str(tmp_path / "t.jpg")], "the plot is a PNG"),
    ):
        code = run(argv)
        captured = capsys.readouterr()
        errors = captured.err.strip().splitlines()
        assert code == 2 and len(errors) == 1 and errors[0].startswith("error:") and needle in errors[0], (argv, errors)
        assert "NAP thr" not in captured.out  # refused before any table
    assert not (tmp_path / "t.jpg").exists()


def test_apply_with_another_datasets_split_is_refused_unless_forced(trained, tmp_path, capsys):
    table, detector, root = trained
    model = tmp_path / "model.slipviz"
    model.write_bytes((root / "model.slipviz").read_bytes())
    other = make_table(n_trials=12, seed=9)  # another dataset: its split has other validation rows
    other.save(tmp_path / "other.npz")
    argv = ["threshold", str(model), "--dataset", str(tmp_path / "other.npz"), "--quantile", "0.5", "--apply"]
    before = model.read_bytes()
    assert run(argv) == 2
    errors = [line for line in capsys.readouterr().err.strip().splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "not applied" in errors[0] and "--force" in errors[0]
    assert model.read_bytes() == before  # nothing written
    assert run(argv + ["--force"]) == 0
    assert len(SlipDetector.load(model).threshold_history_) == 2


def test_apply_is_refused_when_the_models_validation_trials_are_not_in_the_dataset(trained, tmp_path, capsys):
    import dataclasses

    table, detector, root = trained
    model = tmp_path / "model.slipviz"
    model.write_bytes((root / "model.slipviz").read_bytes())
    # the same trials under other ids: the rebuilt split's validation rows count the same, none validated the model
    other = dataclasses.replace(table, trial_id=np.char.add("other-", table.trial_id))
    other.save(tmp_path / "other.npz")
    n_val = int(make_split(other, "trial", 3).val.sum())
    assert n_val == detector.detector_.n_val_  # the count alone cannot tell the datasets apart
    argv = ["threshold", str(model), "--dataset", str(tmp_path / "other.npz"), "--quantile", "0.5", "--apply"]
    before = model.read_bytes()
    assert run(argv) == 2
    errors = [line for line in capsys.readouterr().err.strip().splitlines() if line.strip()]
    assert len(errors) == 1 and "not applied" in errors[0] and "none of the" in errors[0], errors
    val = detector.training_context_["trials"]["validation"][0]
    assert val in errors[0] and "--force" in errors[0]
    assert model.read_bytes() == before


def test_training_tunes_an_alarm_policy_that_the_model_file_keeps(trained, tmp_path):
    from slipviz.evaluation.experiment import run
    from slipviz.model.io import read_model_file, write_model_file

    table, _, _ = trained
    config = TrainConfig(seed=3, max_epochs=2, patience=2, batch_size=256, extra={"bottleneck": 8})
    detector, result, _ = run(table, config)
    policy = detector.alarm_policy_
    assert policy is not None and "false alarms/min" in detector.alarm_policy_source_
    at = result.policy_events()
    assert at is not None and at["drops"] == len(set(result.trial_id.tolist())) and at["normal_min"] > 0
    # the budget holds on the validation trials by construction
    validation = result.extra["policy_tuning"]["validation"]
    assert validation["false_alarms"] <= 1.0 * validation["normal_min"] + 1e-9
    detector.save(tmp_path / "m.slipviz")
    loaded = SlipDetector.load(tmp_path / "m.slipviz")
    assert loaded.alarm_policy_ == policy
    np.testing.assert_array_equal(loaded.alarms(table.features, table.trial_id), detector.alarms(table.features, table.trial_id))
    header, tensors = read_model_file(tmp_path / "m.slipviz")
    header["alarm_policy"] = {"policy": {"kind": "someone.elses", "threshold": 1.0}, "source": "x"}
    write_model_file(tmp_path / "bad.slipviz", header.pop("class"), header, tensors)
    with pytest.raises(Exception, match="not a slipviz alarm policy") as info:
        SlipDetector.load(tmp_path / "bad.slipviz")
    assert "\n" not in str(info.value) and str(tmp_path / "bad.slipviz") in str(info.value)


def test_threshold_cli_tunes_and_applies_an_alarm_policy(trained, tmp_path, capsys):
    table, detector, root = trained
    model = tmp_path / "model.slipviz"
    model.write_bytes((root / "model.slipviz").read_bytes())
    argv = ["threshold", str(model), "--dataset", str(root / "data.npz"), "--max-false-alarms-per-min", "1"]
    assert run(argv) == 0
    text = capsys.readouterr().out
    assert "chosen policy" in text and "FA/min" in text and "test trials at it" in text
    assert "add --apply to save the chosen alarm policy" in " ".join(text.split())  # not "threshold": a policy is chosen
    assert SlipDetector.load(model).alarm_policy_ is None  # not applied
    assert run(argv + ["--apply"]) == 0
    stored = SlipDetector.load(model).alarm_policy_
    assert stored is not None and "alarm policy" in capsys.readouterr().out
    assert run(["threshold", str(model), "--dataset", str(root / "data.npz"), "--max-false-alarms-per-min", "-1"]) == 2
