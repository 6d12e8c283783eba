"""Splits, metrics, the experiment runner and reports."""

from __future__ import annotations

import json

import numpy as np
import pytest
from sklearn.metrics import auc, average_precision_score, precision_recall_curve, roc_auc_score

from slipviz.evaluation import metrics, report
from slipviz.evaluation.experiment import TrainConfig, run
from slipviz.evaluation.split import by_trial, make_split, per_sample

FAST = dict(max_epochs=2, patience=1, batch_size=256)


def _rows(n_trials=40, per_trial=10):
    trial = np.repeat([f"t{i:02d}" for i in range(n_trials)], per_trial)
    obj = np.repeat([f"o{i % 8}" for i in range(n_trials)], per_trial)
    label = np.tile([0] * (per_trial - 2) + [1, 1], n_trials)
    return trial, obj, label


def test_trial_split_keeps_trials_whole_and_is_stratified():
    trial, obj, label = _rows()
    split = by_trial(trial, obj, label, seed=3)
    train_trials = set(trial[split.train])
    val_trials = set(trial[split.val])
    test_trials = set(trial[split.test])
    assert not (train_trials & val_trials) and not (train_trials & test_trials) and not (val_trials & test_trials)
    assert len(train_trials) + len(val_trials) + len(test_trials) == 40
    assert 20 <= len(train_trials) <= 28 and 5 <= len(test_trials) <= 11
    # train and validation are normal rows only; test keeps its slips
    assert label[split.train].sum() == 0 and label[split.val].sum() == 0 and label[split.test].sum() > 0
    # every object (5 trials each) has training trials
    for o in set(obj):
        assert (split.train & (obj == o)).any()
    # seeded
    again = by_trial(trial, obj, label, seed=3)
    assert (again.test == split.test).all()
    assert not (by_trial(trial, obj, label, seed=4).test == split.test).all()


def test_the_demo_sets_validation_trials_see_every_condition():
    """The committed demo set, one trial per (object, pattern, condition): ordered by object first, seed 0 handed
    the validation part standing trials only, and the policy tuned on them fired 78 times a minute on the
    moving test trials. Condition first, validation and test see every condition, for the demo's seed and most."""
    from pathlib import Path
    from types import SimpleNamespace

    from slipviz.labels.store import LabelStore

    demo = Path(__file__).resolve().parents[1] / "recordings" / "demo"
    excluded = {t for t, r in LabelStore(demo / "labels.toml").all().items() if r.excluded}
    names = sorted(p.name for p in demo.iterdir() if p.is_dir() and p.name not in excluded)
    assert len(names) == 22 and len(excluded) == 2
    parts = [n.split("-") for n in names]  # object-pattern-condition-index-seed
    table = SimpleNamespace(trial_id=np.repeat(names, 5), label=np.tile([0, 0, 0, 0, 1], len(names)),
                            **{f: np.repeat([p[i] for p in parts], 5) for i, f in enumerate(("object", "pattern", "condition"))})
    conditions = set(table.condition)
    assert len(conditions) == 3
    covered = []
    for seed in range(20):
        split = make_split(table, "trial", seed)
        seen = [set(table.condition[part]) for part in (split.val, split.test)]
        assert all(len(s) >= 2 for s in seen), (seed, seen)  # never one condition alone
        covered.append(all(s == conditions for s in seen))
        if seed == 0:
            assert covered[0], seen
    assert sum(covered) >= 15, covered


def test_paper_protocol_splits_per_sample():
    trial, _, label = _rows()
    split = per_sample(label, seed=0)
    assert split.test[label == 1].all()
    normal = label == 0
    assert split.train.sum() == pytest.approx(0.6 * normal.sum(), abs=1)
    assert not (split.train & split.test).any() and not (split.train & split.val).any()
    # the leak the paper's protocol has: one trial in train and test
    assert set(trial[split.train]) & set(trial[split.test])


def test_metrics_against_sklearn_and_event_level():
    rng = np.random.default_rng(0)
    label = (rng.random(300) < 0.2).astype(int)
    score = rng.normal(size=300) + 1.5 * label
    m = metrics.frame_metrics(label, score, threshold=1.0)
    assert m.auroc == pytest.approx(roc_auc_score(label, score))
    assert m.auprc_ap == pytest.approx(average_precision_score(label, score))
    p, r, _ = precision_recall_curve(label, score)
    assert m.auprc_trapezoid == pytest.approx(auc(r, p))
    single = metrics.frame_metrics(np.zeros(5, int), np.arange(5.0), 1.0)
    assert np.isnan(single.auroc)
    # one trial: alarm onsets at t=-1.0 (false) and +0.2 (hit), 10 s of normal operation
    t = np.round(np.arange(-10.0, 0.51, 0.1), 2)
    lab = (t >= 0).astype(int)
    alarm = np.zeros(len(t), bool)
    alarm[(t == -1.0) | (t == -0.9)] = True
    alarm[t >= 0.2] = True
    (event,) = metrics.trial_events(np.full(len(t), "a"), t, lab, alarm)
    assert event.detected and event.delay_s == pytest.approx(0.2) and event.false_alarms == 1
    summary = metrics.event_summary([event])
    assert summary["false_alarms_per_min"] == pytest.approx(1 / (event.normal_s / 60))


def test_normalisation_never_sees_test_rows(tiny_table):
    table = tiny_table
    split = make_split(table, "trial", 0)
    poisoned = table.select(np.ones(len(table), bool))
    poisoned.features = {k: v.copy() for k, v in table.features.items()}
    poisoned.features["ft"][split.test] = 1e6  # absurd values only in test rows
    poisoned.features["mic"][split.test] = -1e6
    detector, result, split2 = run(poisoned, TrainConfig(seed=0, **FAST), ["ft", "mic"])
    assert (split2.test == split.test).all()
    train = split.train
    for modality in ("ft", "mic"):
        lo = table.features[modality][train].reshape(train.sum(), -1).min(axis=0)
        np.testing.assert_allclose(np.ravel(detector.scaler_min_[modality]), lo, rtol=1e-6)
    assert np.isfinite(result.score).all()


def test_run_scores_test_rows_and_is_seeded(tiny_table):
    _, a, _ = run(tiny_table, TrainConfig(seed=1, **FAST), ["ft", "mic"])
    _, b, _ = run(tiny_table, TrainConfig(seed=1, **FAST), ["ft", "mic"])
    np.testing.assert_array_equal(a.score, b.score)
    assert a.metrics()["n"] == len(a.score)
    assert set(a.extra["scores"]) == {"sap", "recon"}
    assert a.extra["training"]["n_train"] > 0


def test_report_files(tiny_table, tmp_path):
    results = []
    for mods in (("ft",), ("mic",)):
        _, res, _ = run(tiny_table, TrainConfig(seed=0, **FAST), mods)
        results.append(res)
    for res in results:
        report.save_result(res, tmp_path / report.result_filename(res))
    loaded = [report.load_result(p) for p in sorted(tmp_path.glob("*.npz"))]
    np.testing.assert_array_equal(sorted(r.score.sum() for r in loaded), sorted(r.score.sum() for r in results))
    paths = report.write_report(loaded, tmp_path / "rep", ["all"])
    md = paths["md"].read_text()
    assert "| force-torque | slipviz, split by trial |" in md and "paper (book only)" in md
    data = json.loads(paths["json"].read_text())
    assert {r["sensor_set"] for r in data["results"]} == {"force-torque", "microphone"}
    for key in ("roc", "scores", "box"):
        assert paths[key].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_model_file_remembers_its_split(tiny_table, tmp_path):
    from slipviz.evaluation.threshold import model_split
    from slipviz.model.pipeline import SlipDetector

    detector, _, split = run(tiny_table, TrainConfig(seed=2, protocol="paper", **FAST), ["ft"])
    detector.save(tmp_path / "m.slipviz")
    loaded = SlipDetector.load(tmp_path / "m.slipviz")
    context = dict(loaded.training_context_)
    assert 0 < context.pop("longest_trial_s") <= float(tiny_table.t_s.max()) + 0.1 + 1e-9  # the span of its fitted rows
    assert context == {"protocol": "paper", "seed": 2, "condition": "all", "trials": split.trials(tiny_table.trial_id)}
    # the paper protocol puts rows of every trial into training: the viewer marks each as trained on
    assert loaded.training_context_["trials"]["train"] == sorted(set(map(str, tiny_table.trial_id)))
    again, notes = model_split(tiny_table, loaded)  # no --protocol / --seed needed
    assert again.protocol == "paper" and (again.val == split.val).all() and not notes


def test_demo_verdict_says_plainly_whether_the_alarm_target_is_met():
    from slipviz.demo import alarm_verdict

    met = {"drops": 5, "detected": 5, "false_alarms": 0, "normal_min": 2.0, "false_alarms_per_min": 0.0,
           "delay_median_s": 0.1, "delay_p90_s": 0.2}
    assert alarm_verdict(met).startswith("verdict: target met:")
    short = {**met, "detected": 3, "false_alarms": 1, "normal_min": 0.4, "false_alarms_per_min": 2.5, "delay_median_s": 0.3}
    text = alarm_verdict(short)
    assert text.startswith("verdict: target NOT met:")
    assert "missed 2 of 5 drops" in text and "2.50/min" in text and "median delay 0.30 s" in text


def test_ceiling_at_one_false_alarm_per_minute_is_an_upper_bound_of_the_policy():
    """The oracle (policy chosen on the test rows) detects at least what the validation-tuned policy does within budget."""
    import dataclasses

    from slipviz.evaluation.report import Result

    rng = np.random.default_rng(0)
    n_trials, ticks = 8, 60
    t = np.tile((np.arange(ticks) - 50) * 0.1, n_trials)  # drop at tick 50
    label = ((t >= 0) & (t <= 0.5)).astype(int)
    score = rng.normal(0, 1, len(t)) + 4 * label
    trial = np.repeat([f"t{i}" for i in range(n_trials)], ticks)
    r = Result(modalities=("ft",), condition="all", protocol="trial", threshold=2.0, score=score, label=label,
               trial_id=trial, object=trial, pattern=trial, row_condition=np.full(len(t), "standing"), t_drop_s=t)
    ceiling = r.detection_at_budget(1.0)
    assert ceiling["drops"] == n_trials and ceiling["false_alarms_per_min"] <= 1.0
    assert ceiling["detected"] >= 6  # a 4-sigma step: nearly every drop at <= 1 FA/min
    assert "detection_at_1_false_alarm_per_min_oracle" in r.summary()
    paper = dataclasses.replace(r, protocol="paper")
    assert paper.detection_at_budget() is None


def test_a_model_of_every_condition_reports_each_condition_at_its_policy():
    from slipviz.model.policy import AlarmPolicy

    # six test trials of 30 ticks, the drop at tick 25; standing ones show it, moving ones raise a false alarm
    n, trials = 30, [("s0", "standing"), ("s1", "standing"), ("m0", "moving"), ("m1", "moving"), ("d0", "disturbance"), ("d1", "disturbance")]
    t_drop = np.tile((np.arange(n) - 25) / 10.0, len(trials))
    label = ((t_drop >= 0) & (t_drop <= 0.5)).astype(np.int8)
    score = np.where(label == 1, 5.0, 0.0)
    score[30 + 5] = 9.0  # a false alarm in s1 ... and a missed drop in m0
    score[60 + 25 : 60 + 30] = 0.0
    tid = np.repeat([t for t, _ in trials], n)
    cond = np.repeat([c for _, c in trials], n)
    policy = AlarmPolicy(1.0)
    result = report.Result(modalities=("ft",), condition="all", protocol="trial", threshold=1.0, score=score,
                           label=label, trial_id=tid, object=np.repeat("book", len(tid)), pattern=np.repeat("forward", len(tid)),
                           row_condition=cond, t_drop_s=t_drop, extra={"policy": {"rule": policy.to_dict()}})
    assert result.per_condition() and result.row_conditions() == ["standing", "moving", "disturbance"]
    whole = result.policy_events()
    parts = {c: result.policy_events(c) for c in result.row_conditions()}
    assert (whole["drops"], whole["detected"], whole["false_alarms"]) == (6, 5, 1)
    assert [(p["detected"], p["drops"], p["false_alarms"]) for p in parts.values()] == [(2, 2, 1), (1, 2, 0), (2, 2, 0)]
    assert sum(p["normal_min"] for p in parts.values()) == pytest.approx(whole["normal_min"])
    summary = result.summary()["by_condition_at_policy"]
    assert list(summary) == ["standing", "moving", "disturbance"] and summary["moving"]["events_at_policy"] == parts["moving"]
    assert summary["standing"]["detection_at_1_false_alarm_per_min_oracle"]["drops"] == 2
    table = report.alarm_table_markdown([result])
    assert all(f"| all: {c} |" in table for c in parts) and "| 1/2 (50%) |" in table, table


def test_a_model_split_comes_from_its_stored_trials_on_a_dataset_that_changed(tiny_table):
    from slipviz.evaluation.scores import split_column
    from slipviz.evaluation.threshold import model_split

    detector, _, split = run(tiny_table, TrainConfig(seed=0, **FAST), ["ft", "mic"])
    trials = detector.training_context_["trials"]
    assert model_split(tiny_table, detector)[0].val.tolist() == split.val.tolist()
    # one test trial fewer: a split rebuilt from the seed deals every trial out again; the stored one stays exact
    def without(trial):
        return tiny_table.select(tiny_table.trial_id != trial)

    # a test trial whose absence deals the others out differently (the seed alone would not give the stored split)
    dropped = next(t for t in trials["test"]
                   if set(without(t).trial_id[make_split(without(t), "trial", 0).val]) != set(trials["validation"]))
    smaller = without(dropped)
    rebuilt = make_split(smaller, "trial", 0)
    again, notes = model_split(smaller, detector)
    assert not notes and sorted(set(smaller.trial_id[again.val])) == trials["validation"]
    assert sorted(set(smaller.trial_id[again.train])) == trials["train"]
    assert set(smaller.trial_id[rebuilt.val]) != set(trials["validation"])  # what the seed alone would have given
    column = split_column(detector, smaller)  # `slipviz score`'s split column: no "unknown" any more
    assert set(column) <= {"train", "validation", "test", "unused"} and "unknown" not in set(column)


def test_evaluate_says_when_the_trials_run_longer_than_any_the_model_was_tuned_on(tiny_table):
    """The model records how long its training and validation trials ran; `evaluate` on trials well past that
    says, in one warning, that its alarm policy never saw carrying so long. Old models (no record) say nothing."""
    import dataclasses
    import warnings

    from slipviz.evaluation.unseen import evaluate_model

    detector, _, split = run(tiny_table, TrainConfig(seed=0, **FAST), ["ft", "mic"])
    fitted = split.train | split.val
    lengths = [np.ptp(tiny_table.t_s[fitted & (tiny_table.trial_id == t)]) for t in np.unique(tiny_table.trial_id[fitted])]
    assert detector.training_context_["longest_trial_s"] == pytest.approx(max(lengths) + 0.1)

    def said(table) -> list[str]:
        renamed = dataclasses.replace(table, trial_id=np.array([f"new-{t}" for t in table.trial_id]),
                                      drop_sources={f"new-{k}": v for k, v in table.drop_sources.items()})
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            evaluate_model(detector, renamed, "session.npz")
        return [str(w.message) for w in caught if "never tuned" in str(w.message)]

    assert said(tiny_table) == []
    longer = dataclasses.replace(tiny_table, t_s=tiny_table.t_s * 3)  # the same ticks, three times the carrying
    lines = said(longer)
    assert len(lines) == 1 and lines[0].startswith("session.npz:") and "train on trials as long as the robot carries" in lines[0]
    detector.training_context_.pop("longest_trial_s")  # a model saved before the record
    assert said(longer) == []
