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


def test_context_lag_fused_refuses_to_save(tmp_path):
    train, label = rows(6, 4)
    trial = np.repeat([f"t{i}" for i in range(6)], TICKS)
    normal = label == 0
    det = FusedDetector(("ft", "mic"), context_lag=5, context_modality="ft", seed=0, **SMALL).fit(
        {k: v[normal] for k, v in train.items()}, {k: v[normal] for k, v in train.items()},
        trial_id=trial[normal], val_trial_id=trial[normal],
    )
    with pytest.raises(ModelError, match="context_lag"):
        det.save(tmp_path / "ctx.slipviz")
    assert not (tmp_path / "ctx.slipviz").exists()
