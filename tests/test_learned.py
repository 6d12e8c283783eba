"""Detectors that learn from labelled drops: windows, trees, the hybrid, and the honesty of their training."""

from __future__ import annotations

import contextlib
import csv
import io

import numpy as np
import pytest

from slipviz.features.windows import WindowStream, history, trial_medians, trial_window_features, window_features
from slipviz.model.contract import FrameDetector, load_model
from slipviz.model.errors import ModelError
from slipviz.model.fusion import FusedDetector
from slipviz.model.learned import NO_LABEL_MESSAGE, LearnedDetector, TreeEnsemble

TICKS = 40
SMALL_NAP = dict(bottleneck=None, max_epochs=2, patience=1, batch_size=256)
SMALL_TREES = dict(max_iter=40, min_samples_leaf=5)


def trials(n: int, seed: int, kind: str = "ft"):
    """n trials of TICKS rows in time order, the last 5 a slip: the load falls ("ft") or the microphone bangs ("mic")."""
    rng = np.random.default_rng(seed)
    label = np.tile(np.r_[np.zeros(TICKS - 5), np.ones(5)], n).astype(np.int8)
    ft = 200 + np.cumsum(rng.normal(0, 2, (len(label), 1)), axis=0) * 0.1 + rng.normal(0, 3, (len(label), 1))
    mic = rng.normal(0, 1, (len(label), 13))
    if kind == "ft":
        ft[label == 1] -= 150.0
    else:
        mic[label == 1] += 12.0
    trial_id = np.repeat([f"{kind}{seed}-{i}" for i in range(n)], TICKS)
    return {"ft": ft.astype(np.float32), "mic": mic.astype(np.float32)}, label, trial_id


@pytest.fixture(scope="module")
def learned():
    X, y, tid = trials(16, 1)
    Xv, yv, tv = trials(6, 2)
    normal = yv == 0
    det = LearnedDetector(("ft", "mic"), **SMALL_TREES).fit(
        X, y, trial_id=tid, val_features={k: v[normal] for k, v in Xv.items()}, val_trial_id=tv[normal],
        drop_sources={t: "manual" for t in set(tid)})
    return det


# ---------------------------------------------------------------- windows


def test_windows_are_causal_and_start_each_trial_afresh():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, 3))
    tid = np.repeat(["a", "b"], 10)
    base = window_features(history(x, tid, 8))
    changed = x.copy()
    changed[6:10] += 100.0  # the future of trial a (ticks 6..9)
    after = window_features(history(changed, tid, 8))
    np.testing.assert_array_equal(base[:6], after[:6])  # no earlier tick of the trial moved
    np.testing.assert_array_equal(base[10:], after[10:])  # nor any tick of the next trial
    assert not np.array_equal(base[6:10], after[6:10])
    first_b = window_features(history(x[10:], tid[10:], 8))
    np.testing.assert_array_equal(base[10:], first_b)  # trial b's windows never see trial a


def test_window_stream_gives_the_offline_features_bit_for_bit():
    x = np.random.default_rng(1).normal(size=(25, 4))
    offline = trial_window_features(x, np.zeros(25), 30)
    stream = WindowStream(30)
    online = np.concatenate([stream.push(x[i]) for i in range(25)])
    np.testing.assert_array_equal(online, offline)


def test_the_trial_median_is_causal_bounded_and_the_same_online():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(40, 3))
    tid = np.repeat(["a", "b"], [25, 15])
    medians = trial_medians(x, tid, 10)
    np.testing.assert_array_equal(medians[4], np.median(x[:5], axis=0))  # the trial so far, no padding
    np.testing.assert_array_equal(medians[20], np.median(x[11:21], axis=0))  # at most the last 10 ticks
    np.testing.assert_array_equal(medians[25], x[25])  # trial b starts afresh
    changed = x.copy()
    changed[15:25] += 100.0  # the future of trial a
    base, after = trial_window_features(x, tid, 8, 10), trial_window_features(changed, tid, 8, 10)
    np.testing.assert_array_equal(base[:15], after[:15])
    np.testing.assert_array_equal(base[25:], after[25:])
    assert base.shape == (40, 3 * 7)
    stream = WindowStream(8, 10)
    online = np.concatenate([stream.push(x[i]) for i in range(25)])
    np.testing.assert_array_equal(online, base[:25])
    fork = stream.fork()
    np.testing.assert_array_equal(fork.push(x[25]), stream.push(x[25]))


# ---------------------------------------------------------------- the learned detector


def test_stored_trees_are_the_classifiers(learned):
    from sklearn.ensemble import HistGradientBoostingClassifier

    rng = np.random.default_rng(3)
    X = rng.normal(size=(400, 6))
    y = (X[:, 0] + 0.5 * X[:, 3] > 0.8).astype(int)
    clf = HistGradientBoostingClassifier(max_iter=30, random_state=0, early_stopping=False).fit(X, y)
    np.testing.assert_allclose(TreeEnsemble.from_classifier(clf).decision_function(X), clf.decision_function(X),
                               rtol=1e-12, atol=1e-12)


def test_learned_detector_is_a_frame_detector_that_finds_the_drops(learned):
    from sklearn.metrics import roc_auc_score

    assert isinstance(learned, FrameDetector) and learned.kind_ == "learned"
    X, y, tid = trials(6, 4)
    scores = learned.score_samples(X, trial_id=tid)
    assert roc_auc_score(y, scores) > 0.95
    summary = learned.training_summary_
    assert summary["n_drops"] == 16 and summary["drop_sources"] == {"manual": 16}
    with pytest.raises(ModelError, match="trial_id"):
        learned.score_samples(X)


def test_online_history_equals_offline_and_round_trips(learned, tmp_path):
    X, _, tid = trials(2, 5)
    path = tmp_path / "learned.slipviz"
    learned.save(path)
    back = load_model(path)
    assert type(back) is LearnedDetector and back.threshold_ == learned.threshold_
    offline = learned.score_samples(X, trial_id=tid)
    np.testing.assert_array_equal(back.score_samples(X, trial_id=tid), offline)
    rows = np.flatnonzero(tid == tid[0])
    stream = back.history_stream()
    online = [back.score_samples(**stream.push({m: v[i : i + 1] for m, v in X.items()}))[0] for i in rows]
    np.testing.assert_array_equal(online, offline[rows])


def test_every_detector_clones():
    from sklearn.base import clone

    from slipviz.model.pipeline import SlipDetector

    for det in (LearnedDetector(("ft",), window_ticks=10), SlipDetector(("ft",), max_epochs=3),
                FusedDetector(("ft", "mic"), learned={"max_iter": 5}, novelty_share=0.3, max_epochs=2)):
        copy = clone(det)
        assert type(copy) is type(det) and copy.get_params() == det.get_params()


def test_no_labelled_drop_is_one_error():
    X, y, tid = trials(4, 6)
    with pytest.raises(ModelError) as info:
        LearnedDetector(("ft",)).fit(X, np.zeros_like(y), trial_id=tid)
    assert str(info.value) == NO_LABEL_MESSAGE and "--detector paper" in NO_LABEL_MESSAGE
    with pytest.raises(ModelError, match="window_ticks"):
        LearnedDetector(("ft",), window_ticks=2).fit(X, y, trial_id=tid)
    with pytest.raises(ModelError, match="declares a window"):
        LearnedDetector(("gripper",)).fit({"gripper": np.zeros((len(y), 2), np.float32)}, y, trial_id=tid)


# ---------------------------------------------------------------- the hybrid


@pytest.fixture(scope="module")
def hybrid():
    """A hybrid on F/T + microphone, labels only of drops the load shows (the microphone's bang is never labelled)."""
    X, y, tid = trials(16, 7, "ft")
    Xv, yv, tv = trials(8, 8, "ft")
    normal, vnormal = y == 0, yv == 0
    from slipviz.engine import one_thread

    with one_thread():  # as `slipviz train` fits: the same model whatever thread count the suite left behind
        return _fit_hybrid(X, y, tid, Xv, yv, tv, normal, vnormal)


def _fit_hybrid(X, y, tid, Xv, yv, tv, normal, vnormal):
    return FusedDetector(("ft", "mic"), seed=0, learned=SMALL_TREES, **SMALL_NAP).fit(
        {k: v[normal] for k, v in X.items()}, {k: v[vnormal] for k, v in Xv.items()},
        tune_features=Xv, tune_label=yv, trial_id=tid[normal], val_trial_id=tv[vnormal], tune_trial_id=tv,
        labelled_features=X, labelled_label=y, labelled_trial_id=tid)


def test_hybrid_rules_always_keep_a_nap_channel(hybrid):
    assert hybrid.kind_ == "hybrid" and set(hybrid.detectors_) == {"ft", "mic", "early", "learned"}
    assert hybrid.rule_.startswith("novelty:learned|")
    assert all(rule.startswith("novelty:learned|") and rule.split("|")[1] for rule, _ in hybrid.rule_table_)
    # every NAP channel a rule may choose sees every sensor: "ft" alone would be blind to a drop only the mic hears
    assert [rule for rule, _ in hybrid.rule_table_] == ["novelty:learned|ft+mic+early", "novelty:learned|ft+mic",
                                                       "novelty:learned|ft+early", "novelty:learned|mic+early",
                                                       "novelty:learned|early"]  # widest first: ties keep them all


def test_a_drop_kind_nobody_labelled_still_fires_through_nap(hybrid):
    """Test trials whose slip only the microphone hears: the trees never saw one, the NAP channel raises it."""
    from slipviz.evaluation.policy import Episodes, tune

    X, y, tid = trials(8, 9, "mic")
    t_drop = np.tile(np.arange(TICKS) - (TICKS - 5), 8) * 0.1
    Xv, yv, tv = trials(8, 8, "ft")
    tv_drop = np.tile(np.arange(TICKS) - (TICKS - 5), 8) * 0.1
    # tuned as `train` tunes a hybrid, on labelled kinds only
    policy = tune(hybrid.score_samples(Xv, trial_id=tv), tv, tv_drop, 1.0, estimate="tail", margin=0.5).policy
    scores = hybrid.score_samples(X, trial_id=tid)
    counts = Episodes(tid, t_drop).count(policy.alarms(scores, tid))
    assert counts.detected >= 6, counts  # 8 drops the labels never showed
    surprises = hybrid.member_surprises(X, tid)
    slip = np.flatnonzero(y == 1)
    fired = {hybrid.channel({m: v[i] for m, v in surprises.items()}) for i in slip}
    assert fired and "learned" not in fired  # caught by a NAP member, not by the trees
    learned_alone = hybrid.detectors_["learned"]
    assert (learned_alone.score_samples(X, trial_id=tid)[slip] <= learned_alone.threshold_).mean() > 0.5


def test_nap_fires_on_a_drop_kind_nobody_labelled_over_draws_of_the_data():
    """The check above on six draws of its training, validation and test trials, not only its own: the learned
    member's tied log-odds once set the policy's threshold at 11-85 (the NAP channel then caught 0-2 of 8 in 5
    of the 6 draws); with the tail fitted above the tie, at least 5 of 6 draws catch 6 or more."""
    from slipviz.engine import one_thread
    from slipviz.evaluation.policy import Episodes, tune

    t_drop = np.tile(np.arange(TICKS) - (TICKS - 5), 8) * 0.1
    caught = []
    for draw in range(6):
        X, y, tid = trials(16, 7 + 100 * draw, "ft")
        Xv, yv, tv = trials(8, 8 + 100 * draw, "ft")
        with one_thread():
            fitted = _fit_hybrid(X, y, tid, Xv, yv, tv, y == 0, yv == 0)
        policy = tune(fitted.score_samples(Xv, trial_id=tv), tv, t_drop, 1.0, estimate="tail", margin=0.5).policy
        Xt, _, tt = trials(8, 9 + 100 * draw, "mic")
        caught.append(Episodes(tt, t_drop).count(policy.alarms(fitted.score_samples(Xt, trial_id=tt), tt)).detected)
    assert sum(c >= 6 for c in caught) >= 5, caught


def test_the_smallest_nap_share_still_fires_on_a_drop_kind_nobody_labelled(hybrid):
    """The smallest NAP-channel share `train` may choose by default (0.25 since 0.15 failed this check in 5 of 12
    tuning draws under scikit-learn 1.9; 0.1 and 0.05 caught 0 of 8 here) still raises the microphone-only drops
    through a NAP member, with the policy tuned on labelled kinds only. A share added to the default is checked."""
    import copy

    from slipviz.evaluation.experiment import TrainConfig
    from slipviz.evaluation.policy import Episodes, tune

    small = copy.deepcopy(hybrid)
    Xv, yv, tv = trials(8, 8, "ft")
    small.set_novelty_share(min(TrainConfig(detector="hybrid").novelty_shares()), {k: v[yv == 0] for k, v in Xv.items()}, tv[yv == 0])
    X, y, tid = trials(8, 9, "mic")
    t_drop = np.tile(np.arange(TICKS) - (TICKS - 5), 8) * 0.1
    tv_drop = np.tile(np.arange(TICKS) - (TICKS - 5), 8) * 0.1
    policy = tune(small.score_samples(Xv, trial_id=tv), tv, tv_drop, 1.0, estimate="tail", margin=0.5).policy
    counts = Episodes(tid, t_drop).count(policy.alarms(small.score_samples(X, trial_id=tid), tid))
    assert counts.detected >= 6, counts
    surprises = small.member_surprises(X, tid)
    fired = {small.channel({m: v[i] for m, v in surprises.items()}) for i in np.flatnonzero(y == 1)}
    assert fired and "learned" not in fired


def test_hybrid_round_trips_and_online_history_equals_offline(hybrid, tmp_path):
    X, _, tid = trials(2, 10, "ft")
    back = saved_scores_as_offline_and_online(hybrid, X, tid, tmp_path / "hybrid.slipviz")
    assert back.rule_ == hybrid.rule_ and back.kind_ == "hybrid"


def saved_scores_as_offline_and_online(model, X, tid, path):
    """``model`` saved to ``path`` and loaded back: its scores offline as the model's, and one row at a time
    through its history stream (online) as offline on the first trial; the loaded model."""
    model.save(path)
    back = load_model(path)
    offline = back.score_samples(X, trial_id=tid)
    np.testing.assert_array_equal(offline, model.score_samples(X, trial_id=tid))
    rows = np.flatnonzero(tid == tid[0])
    stream = back.history_stream()
    # one row at a time (online) against the batch (offline): NAP members differ by float rounding, the trees not
    online = [back.score_samples({m: v[i : i + 1] for m, v in X.items()},
                                 **stream.push({m: v[i : i + 1] for m, v in X.items()}))[0] for i in rows]
    np.testing.assert_allclose(online, offline[rows], rtol=0, atol=5e-3)
    return back


# ---------------------------------------------------------------- honest training, from the CLI


@pytest.fixture(scope="module")
def labelled_cli(tiny_bags, tmp_path_factory):
    from conftest import build_dataset

    return build_dataset(tiny_bags, tmp_path_factory.mktemp("learned"), "--modalities", "ft,mic")


def _train(work, *args) -> tuple[int, str]:
    from slipviz.cli import run

    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = run(["train", str(work / "ds.npz"), *args])
    return code, printed.getvalue()


@pytest.fixture(scope="module")
def hybrid_cli(labelled_cli):
    """`slipviz train --detector hybrid` on the tiny F/T + mic dataset: (work folder, what it printed)."""
    code, text = _train(labelled_cli, "-o", str(labelled_cli / "hybrid.slipviz"), "--detector", "hybrid", "--epochs", "2")
    assert code == 0
    return labelled_cli, text


def test_train_learned_and_hybrid_say_what_they_learned_from(hybrid_cli, capsys):
    from slipviz.cli import run

    work, text = hybrid_cli
    assert "learned from" in text and "labelled drop(s)" in text and "auto: gripper command" in text, text
    assert "late fusion: novelty:learned|" in text
    det = load_model(work / "hybrid.slipviz")
    assert det.kind_ == "hybrid" and det.alarm_policy_ is not None and "tail estimate" in det.alarm_policy_source_
    assert run(["score", str(work / "hybrid.slipviz"), str(work / "ds.npz"), "-o", str(work / "s.csv")]) == 0
    rows = list(csv.DictReader(open(work / "s.csv")))
    assert {"nap", "surprise_learned", "alarm", "policy_alarm"} <= set(rows[0])
    # policy_alarm: 1 at each onset of the stored policy, never on two neighbouring ticks of a trial
    onsets = np.array([int(r["policy_alarm"]) for r in rows])
    same = np.array([a["trial_id"] == b["trial_id"] for a, b in zip(rows, rows[1:])])
    assert not (onsets[:-1] & onsets[1:] & same).any()
    capsys.readouterr()
    assert run(["evaluate", "--model", str(work / "hybrid.slipviz"), str(work / "ds.npz")]) == 0
    captured = capsys.readouterr()
    assert "unseen trial(s)" in captured.out and "left out" in captured.err and "AUROC" in captured.out
    assert "leave the range" not in captured.err
    # a session whose microphone spreads wider: one warning line that says so, and the report as usual
    import dataclasses

    from slipviz.features.dataset import FeatureTable

    table = FeatureTable.load(work / "ds.npz")
    dataclasses.replace(table, features={**table.features, "mic": 4 * table.features["mic"]}).save(work / "louder.npz")
    assert run(["evaluate", "--model", str(work / "hybrid.slipviz"), str(work / "louder.npz")]) == 0
    captured = capsys.readouterr()
    said = [line for line in captured.err.splitlines() if "leave the range" in line]
    assert len(said) == 1 and "louder.npz" in said[0] and "retrain" in said[0] and "AUROC" in captured.out
    evaluated = captured.out
    # `score` says it too: an unlabelled session has no false alarms counted to tell
    assert run(["score", str(work / "hybrid.slipviz"), str(work / "louder.npz"), "-o", str(work / "l.csv")]) == 0
    captured = capsys.readouterr()
    assert sum("leave the range" in line for line in captured.err.splitlines()) == 1 and (work / "l.csv").exists()
    # its false alarms at the policy, by the member that raised each: they add up, and the report names them
    from slipviz.evaluation.unseen import evaluate_model

    louder = evaluate_model(load_model(work / "hybrid.slipviz"), FeatureTable.load(work / "louder.npz"))
    by = louder.extra["policy"]["false_alarms_by"]
    assert sum(by.values()) == louder.policy_events()["false_alarms"] and set(by) <= set(det.detectors_)
    policy_lines = [line for line in evaluated.splitlines() if "at the alarm policy" in line]
    assert len(policy_lines) == 1
    assert by and ("(by " + ", ".join(f"{m} {n}" for m, n in by.items()) + ")") in policy_lines[0]  # e.g. early 7, mic 2, learned 1


@pytest.mark.parametrize("folds", [0, 3])
def test_test_labels_never_reach_training(tiny_table, monkeypatch, tmp_path, folds):
    """Flip every label of the test trials: the trained model's file is byte-identical (its alarm policy tuned on
    the validation trials, or on out-of-fold scores of every training and validation trial)."""
    import dataclasses

    from slipviz.evaluation.experiment import TrainConfig, run
    from slipviz.evaluation.split import make_split

    # what a model file records of the clock (when a threshold was set, how long the autoencoder took) held still
    monkeypatch.setattr("slipviz.model.alarming.time.strftime", lambda *a: "2026-01-01T00:00:00+0000")
    monkeypatch.setattr("slipviz.model.detector.time.perf_counter", lambda: 0.0)
    table = tiny_table.with_modalities(("ft", "mic"))
    config = TrainConfig(detector="hybrid", max_epochs=2, patience=1, learned=dict(SMALL_TREES), policy_folds=folds)
    test = make_split(table, "trial", 0).test
    flipped = dataclasses.replace(table, label=np.where(test, 1 - table.label, table.label).astype(np.int8),
                                  t_drop_s=np.where(test, -table.t_drop_s, table.t_drop_s))
    for name, t in (("a", table), ("b", flipped)):
        detector, _, _ = run(t, config, ("ft", "mic"))
        detector.save(tmp_path / f"{name}.slipviz")
    assert (tmp_path / "a.slipviz").read_bytes() == (tmp_path / "b.slipviz").read_bytes()


def test_a_hybrid_tuned_out_of_fold_chooses_its_nap_share_there(tiny_table, tmp_path):
    """Out of fold, a hybrid's NAP-channel share is chosen among novelty_share and the smaller shares: the one
    whose policy detects the most out-of-fold drops (ties: the larger), set in the model with that policy, the
    validation threshold refreshed, and kept through a save; without out-of-fold tuning it stays as given."""
    from slipviz.evaluation.experiment import (TrainConfig, fit_detector, out_of_fold_scores, tune_policy_for)
    from slipviz.evaluation.policy import tune
    from slipviz.evaluation.split import make_split
    from slipviz.model.fusion import apply_rule, recalibrated

    table = tiny_table.with_modalities(("ft", "mic"))
    config = TrainConfig(detector="hybrid", max_epochs=2, patience=1, learned=dict(SMALL_TREES), policy_folds=3,
                         smaller_novelty_shares=(0.15,))
    assert config.novelty_shares() == (0.25, 0.15) and TrainConfig().novelty_shares() == (0.25,)
    assert TrainConfig(novelty_share=0.1).novelty_shares() == (0.1,)
    assert TrainConfig(choose_novelty_share=False).novelty_shares() == (0.25,)
    split = make_split(table, "trial", 0)
    detector = fit_detector(table, split, config, ("ft", "mic"))
    tuned = tune_policy_for(detector, table, split, config)
    rows, surprises = out_of_fold_scores(table, split, config, detector, 3, members=True)
    surprises = recalibrated(surprises, detector.recalibrators_)  # as tuning saw them
    found = {s: tune(apply_rule(detector.rule_, surprises, s), table.trial_id[rows], table.t_drop_s[rows],
                     estimate="tail", margin=0.5).counts.detection_rate for s in config.novelty_shares()}
    best = max(found.values())
    assert detector.novelty_share == max(s for s, d in found.items() if d == best)
    assert tuned.counts.detection_rate == best and "NAP share" in detector.alarm_policy_source_
    assert detector.threshold_ == pytest.approx(np.quantile(detector.validation_scores_, 0.9))
    detector.save(tmp_path / "h.slipviz")
    assert load_model(tmp_path / "h.slipviz").novelty_share == detector.novelty_share
    fixed = TrainConfig(**{**config.__dict__, "choose_novelty_share": False})
    kept = fit_detector(table, split, fixed, ("ft", "mic"))
    tune_policy_for(kept, table, split, fixed)
    assert kept.novelty_share == 0.25 and "NAP share" not in kept.alarm_policy_source_


def test_a_member_wider_tailed_out_of_fold_is_recalibrated_in_the_model_that_runs(tiny_table, tmp_path, monkeypatch):
    """Out-of-fold tuning recalibrates a member whose out-of-fold surprises are wider-tailed than calibrated ones
    (here every member, the bar set to 0): the model itself scores through the second calibration (so the policy
    runs in the units it was tuned in), its validation threshold refreshed and the policy's record naming it,
    through a save and one row at a time as online; tuned again with no member over the bar, it scores as
    before."""
    import slipviz.model.fusion as fusion
    from slipviz.evaluation.experiment import TrainConfig, fit_detector, training_summary, tune_policy_for
    from slipviz.evaluation.split import make_split

    table = tiny_table.with_modalities(("ft", "mic"))
    config = TrainConfig(detector="hybrid", max_epochs=2, patience=1, learned=dict(SMALL_TREES), policy_folds=3)
    split = make_split(table, "trial", 0)
    detector = fit_detector(table, split, config, ("ft", "mic"))
    test = {m: v[split.test] for m, v in table.features.items()}
    tid = table.trial_id[split.test]
    first = detector.member_surprises(test, tid)
    monkeypatch.setattr(fusion, "RECALIBRATE_ABOVE", 0.0)
    tune_policy_for(detector, table, split, config)
    assert set(detector.recalibrators_) == set(detector.detectors_)
    assert "recalibrated on them" in detector.alarm_policy_source_
    assert "recalibrated out of fold" in str(detector.threshold_history_[-1])
    assert training_summary(detector)["recalibration"].startswith("recalibrated out of fold: ")
    assert detector.threshold_ == pytest.approx(np.quantile(detector.validation_scores_, 0.9))
    again = detector.member_surprises(test, tid)
    for name, values in first.items():
        np.testing.assert_array_equal(again[name], detector.recalibrators_[name].surprise(values))
    back = saved_scores_as_offline_and_online(detector, test, tid, tmp_path / "recalibrated.slipviz")
    assert back.describe()["recalibration"] == detector.describe()["recalibration"]
    # a file that names a second calibration it does not hold: one line naming the file, never a traceback
    from slipviz.model.errors import ModelError
    from slipviz.model.io import read_model_file, write_model_file

    header, tensors = read_model_file(tmp_path / "recalibrated.slipviz")
    del tensors[f"recalibrator.{next(iter(detector.recalibrators_))}.sorted"]
    write_model_file(tmp_path / "broken.slipviz", "FusedDetector", header, tensors)
    with pytest.raises(ModelError, match="broken.slipviz"):
        load_model(tmp_path / "broken.slipviz")
    monkeypatch.setattr(fusion, "RECALIBRATE_ABOVE", 1e9)
    tune_policy_for(detector, table, split, config)
    assert detector.recalibrators_ == {} and "recalibrated" not in detector.alarm_policy_source_
    assert "recalibration" not in training_summary(detector)
    for name, values in detector.member_surprises(test, tid).items():
        np.testing.assert_array_equal(values, first[name])


def test_out_of_fold_learned_surprises_share_the_final_models_calibration(tiny_table, monkeypatch):
    """Out of fold, the learned member's log-odds of every fold model go through the final model's calibrator
    (one map for all folds, so the policy is tuned in the units it will run in); each NAP member's through its
    fold model's own (NAP scores of different networks are not comparable); the fused score is that fold
    model's rule over them."""
    import slipviz.evaluation.experiment as experiment
    from slipviz.evaluation.split import make_split

    table = tiny_table.with_modalities(("ft", "mic"))
    config = experiment.TrainConfig(detector="hybrid", max_epochs=2, patience=1, learned=dict(SMALL_TREES))
    split = make_split(table, "trial", 0)
    detector = experiment.fit_detector(table, split, config, ("ft", "mic"))
    folds = []
    real_fit = experiment.fit_detector

    def fit_and_keep(*args, **kwargs):
        folds.append(real_fit(*args, **kwargs))
        return folds[-1]

    monkeypatch.setattr(experiment, "fit_detector", fit_and_keep)
    rows, surprises = experiment.out_of_fold_scores(table, split, config, detector, 3, members=True)
    _, fused = experiment.out_of_fold_scores(table, split, config, detector, 3)
    assert len(folds) == 6  # 3 fold models a call
    seen = {m: v[rows] for m, v in table.features.items()}
    mapped, fused_by = [], []
    for model in folds[:3]:
        raw = model.member_scores(seen, trial_id=table.trial_id[rows])
        mine = experiment.fold_surprises(model, detector, seen, table.trial_id[rows])
        np.testing.assert_array_equal(mine["learned"], detector.calibrators_["learned"].surprise(raw["learned"]))
        for name in (n for n in raw if n != "learned"):
            np.testing.assert_array_equal(mine[name], model.calibrators_[name].surprise(raw[name]))
        mapped.append(mine["learned"])
    for model in folds[3:]:
        fused_by.append(model.fuse(experiment.fold_surprises(model, detector, seen, table.trial_id[rows])))
    # every out-of-fold row is its fold model's log-odds through the final calibrator, and its fused score that
    # fold model's rule over such surprises
    assert np.all(np.min(np.abs(np.stack(mapped) - surprises["learned"]), axis=0) == 0)
    assert np.all(np.min(np.abs(np.stack(fused_by) - fused), axis=0) < 1e-6)  # NAP: batch-size rounding


def test_out_of_fold_scores_come_from_models_that_never_saw_the_trial(tiny_table, monkeypatch):
    """Each training and validation trial is scored by a fold model that neither trained nor validated on it;
    no test row is scored; the policy tuned on them says so."""
    from slipviz.evaluation import experiment
    from slipviz.evaluation.experiment import TrainConfig, fit_detector, tune_policy
    from slipviz.evaluation.split import make_split

    table = tiny_table.with_modalities(("ft", "mic"))
    config = TrainConfig(detector="learned", learned=dict(SMALL_TREES), policy_folds=3)
    split = make_split(table, "trial", 0)
    detector = fit_detector(table, split, config, ("ft", "mic"))
    scored: list[tuple[set, set]] = []  # (trials a fold model fitted or validated on, trials it scored)
    real_fit = experiment.fit_detector

    def spy(t, fold_split, *args, **kwargs):
        model = real_fit(t, fold_split, *args, **kwargs)
        seen = set(t.trial_id[fold_split.train | fold_split.val].tolist())
        real_score = model.score_samples

        def score_samples(features, trial_id=None, **kw):
            scored.append((seen, set(np.asarray(trial_id).tolist())))
            return real_score(features, trial_id=trial_id, **kw)

        model.score_samples = score_samples
        return model

    monkeypatch.setattr(experiment, "fit_detector", spy)
    rows, scores = experiment.out_of_fold_scores(table, split, config, detector, 3)
    parts = split.trials(table.trial_id)
    assert len(scored) == 3 and all(not (seen & held) for seen, held in scored)
    assert set().union(*(held for _, held in scored)) == set(parts["train"]) | set(parts["validation"])
    assert not (rows & split.test).any() and np.isfinite(scores).all() and len(scores) == rows.sum()
    monkeypatch.setattr(experiment, "fit_detector", real_fit)
    tune_policy(detector, table, split, 1.0, *config.policy_tuning(), folds=3, config=config)
    assert "out-of-fold scores of" in detector.alarm_policy_source_


def test_out_of_fold_policy_is_automatic_for_detectors_that_learn_on_enough_trials():
    from slipviz.evaluation.experiment import AUTO_POLICY_FOLDS, MIN_FOLD_TRIALS, TrainConfig

    for kind in ("learned", "hybrid"):
        config = TrainConfig(detector=kind)
        assert config.policy_folds_for(MIN_FOLD_TRIALS // 2, MIN_FOLD_TRIALS // 2) == AUTO_POLICY_FOLDS > 1
        assert config.policy_folds_for(290, 97) == AUTO_POLICY_FOLDS  # the four real tables pooled, 60/20/20
        assert config.policy_folds_for(12, MIN_FOLD_TRIALS - 13) == 0  # the demo's 17 trials: validation alone
        # few labelled training trials beside many validation ones (the learning curve's k = 5 .. 50): the fold
        # models would learn from far more labels than the final model; validation alone
        for k in (5, 10, 20, 50):
            assert config.policy_folds_for(k, 97) == 0
        assert TrainConfig(detector=kind, policy_folds=0).policy_folds_for(400, 100) == 0
        assert TrainConfig(detector=kind, policy_folds=3).policy_folds_for(5, 5) == 3
    assert TrainConfig(detector="paper").policy_folds_for(400, 100) == 0  # the paper's detector keeps its rule
    with pytest.raises(ModelError, match="--policy-folds 1"):
        TrainConfig(detector="learned", policy_folds=1)


def test_train_policy_folds_from_the_command_line(labelled_cli, capsys):
    from slipviz.cli import run

    out = labelled_cli / "oof.slipviz"
    code, _ = _train(labelled_cli, "-o", str(out), "--detector", "learned", "--policy-folds", "3")
    assert code == 0
    assert "out-of-fold scores of" in load_model(out).alarm_policy_source_
    capsys.readouterr()
    assert run(["train", str(labelled_cli / "ds.npz"), "-o", str(labelled_cli / "x.slipviz"), "--detector", "learned",
                "--policy-folds", "1"]) != 0
    err = capsys.readouterr().err
    assert "--policy-folds 1" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_training_with_no_labelled_drop_is_one_line(labelled_cli, capsys, tmp_path):
    import dataclasses

    from slipviz.features.dataset import FeatureTable

    table = FeatureTable.load(labelled_cli / "ds.npz")
    keep = table.label == 0
    unlabelled = dataclasses.replace(table.select(keep), t_drop_s=np.full(int(keep.sum()), np.nan))
    unlabelled.save(tmp_path / "ds.npz")
    for kind in ("learned", "hybrid"):
        code, _ = _train(tmp_path, "-o", str(tmp_path / "m.slipviz"), "--detector", kind, "--epochs", "1")
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if line.strip() and not line.startswith("warning")]
        assert code != 0 and "Traceback" not in err, err
        assert lines[-1].endswith("--detector paper") and "no labelled drop" in lines[-1], err
    code, _ = _train(tmp_path, "-o", str(tmp_path / "m.slipviz"), "--detector", "learnt")
    assert code == 2 and "--detector 'learnt'" in capsys.readouterr().err
    # a precision the learned detector's trees cannot take: one line, before the dataset is read, no file
    code, _ = _train(tmp_path, "-o", str(tmp_path / "p.slipviz"), "--detector", "learned", "--precision", "float16")
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert code != 0 and len(lines) == 1 and "--precision float16" in lines[0] and "hybrid" in lines[0], err
    assert not (tmp_path / "p.slipviz").exists()
    # a drift cut outside [0, 1), or for the paper's detector, which has no window features: one line each
    for args, said in ((("--detector", "learned", "--drift-cut", "1.5"), "--drift-cut 1.5 must be a share"),
                       (("--drift-cut", "0.05"), "--detector learned or hybrid")):
        code, _ = _train(tmp_path, "-o", str(tmp_path / "d.slipviz"), *args)
        lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert code != 0 and len(lines) == 1 and said in lines[0], lines
    assert not (tmp_path / "d.slipviz").exists()


def test_online_hybrid_scores_and_alarms_equal_offline(hybrid_cli, one_torch_thread):
    """The hybrid replayed message by message (windows from its history stream) = the hybrid scored offline."""
    from test_fusion_product import online_and_offline

    work, _ = hybrid_cli
    det, result, table, offline = online_and_offline(work, work / "hybrid.slipviz")
    assert det.kind_ == "hybrid" and "learned" in result.ticks[0].members
    # NAP members score one row alone online and a batch offline (float rounding); the learned member's windows
    # are the same bits, but its input MFCC rows are computed online from the audio as it comes
    np.testing.assert_allclose(result.scores, offline, rtol=0, atol=5e-3)
    np.testing.assert_array_equal(result.alarms, det.policy.alarms(result.scores))
    if not (np.abs(offline - det.policy.threshold) < 5e-3).any():
        np.testing.assert_array_equal(result.alarms, det.alarms(table.features, table.trial_id))


def test_a_hybrid_trained_at_float16_scores_there_online_as_offline(hybrid_cli, one_torch_thread):
    """`train --detector hybrid --precision float16`: every NAP member fits its statistics (hence the calibrators,
    rule and policy) on float16 scores, the file says so, and the robot scores it online as offline."""
    from test_fusion_product import online_and_offline

    work, _ = hybrid_cli
    code, text = _train(work, "-o", str(work / "hybrid16.slipviz"), "--detector", "hybrid", "--epochs", "2",
                        "--precision", "float16")
    assert code == 0, text
    det, result, table, offline = online_and_offline(work, work / "hybrid16.slipviz")
    assert det.kind_ == "hybrid" and det.nap_precision_ == "float16"
    assert {m.detector_.inference_dtype for m in det._nap_members()} == {"float16"}
    assert det.get_params()["inference_dtype"] == "float16" and "float16" in det.inference_dtypes
    np.testing.assert_allclose(result.scores, offline, rtol=0, atol=5e-3)
    np.testing.assert_array_equal(result.alarms, det.policy.alarms(result.scores))
    # the float32 twin scores other numbers: the precision is really the members'
    twin = load_model(work / "hybrid.slipviz").score_samples(table.features, trial_id=table.trial_id)
    assert not np.array_equal(twin, offline)


def test_replay_runs_a_float32_hybrid_at_float16_and_says_its_statistics_are_float32s(hybrid_cli, capsys):
    from slipviz.cli import run

    work, _ = hybrid_cli
    bag = sorted((work / "bags").iterdir())[0]
    capsys.readouterr()
    code = run(["replay", str(bag), "--model", str(work / "hybrid.slipviz"), "--as-fast-as-possible",
                "--precision", "float16"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    warning = [line for line in captured.err.splitlines() if "fitted on float32 scores" in line]
    assert len(warning) == 1 and "--precision float16" in warning[0], captured.err
    assert load_model(work / "hybrid.slipviz").nap_precision_ == "float32"  # the file is untouched


def test_view_draws_the_hybrid_and_its_members(hybrid_cli, capsys):
    from rerun.chunk import RrdReader

    from slipviz.cli import run
    from slipviz.viz import entities as E

    work, _ = hybrid_cli
    bag = sorted((work / "bags").iterdir())[0]
    target = work / "view.rrd"
    assert run(["view", str(bag), "--model", str(work / "hybrid.slipviz"), "--save", str(target), "--no-images"]) == 0
    for member in ("learned", "early"):
        chunks = RrdReader(target).stream().filter(content=E.detector_member_entity("hybrid", member), is_static=False).to_chunks()
        assert sum(c.num_rows for c in chunks) > 10, member
    styles = RrdReader(target).stream().filter(content=E.detector_entity("hybrid", "nap"), is_static=True).to_chunks()
    names = " ".join(str(c.to_record_batch().to_pylist()) for c in styles)
    assert "hybrid hybrid score" in names, names
    # one truth about alarms: the grey line is the level the stored policy raises alarms over, and says its rule
    det = load_model(work / "hybrid.slipviz")
    assert det.alarm_policy_ is not None and det.alarm_level_ == det.alarm_policy_.threshold != det.threshold_
    line = RrdReader(target).stream().filter(content=E.detector_entity("hybrid", "threshold"), is_static=False).to_chunks()
    values = np.concatenate([np.asarray(c.to_record_batch().column("Scalars:scalars").to_pylist(), float).ravel()
                             for c in line])
    np.testing.assert_allclose(values, det.alarm_level_)
    style = RrdReader(target).stream().filter(content=E.detector_entity("hybrid", "threshold"), is_static=True).to_chunks()
    assert f"alarm level: {det.alarm_policy_.describe()}" in " ".join(str(c.to_record_batch().to_pylist()) for c in style)


def test_learned_models_written_before_the_trial_median_still_load(tmp_path):
    """A learned file from before the median feature (no median_ticks) and the feature share (no max_features)
    loads as one without them and scores as saved."""
    import json

    from safetensors.numpy import save_file

    from slipviz.model.io import HEADER_KEY, read_model_file

    X, y, tid = trials(8, 12)
    det = LearnedDetector(("ft", "mic"), median_ticks=0, **SMALL_TREES).fit(X, y, trial_id=tid)
    det.save(tmp_path / "new.slipviz")
    header, tensors = read_model_file(tmp_path / "new.slipviz")
    del header["params"]["median_ticks"], header["params"]["max_features"]
    save_file(dict(tensors), str(tmp_path / "old.slipviz"), metadata={HEADER_KEY: json.dumps(header)})
    back = load_model(tmp_path / "old.slipviz")
    assert back.median_ticks == 0 and back.max_features == 1.0
    np.testing.assert_array_equal(back.score_samples(X, trial_id=tid), det.score_samples(X, trial_id=tid))
    assert LearnedDetector().median_ticks > 0  # new models take it


def test_the_feature_share_is_seeded_checked_and_changes_the_trees():
    """max_features: the same seed gives the same trees, a share outside (0, 1] is one line, 1.0 is every feature."""
    X, y, tid = trials(8, 12)
    fit = lambda **kw: LearnedDetector(("ft", "mic"), **SMALL_TREES, **kw).fit(X, y, trial_id=tid)  # noqa: E731
    a, b, every = fit(max_features=0.5), fit(max_features=0.5), fit(max_features=1.0)
    np.testing.assert_array_equal(a.score_samples(X, trial_id=tid), b.score_samples(X, trial_id=tid))
    assert not np.array_equal(a.score_samples(X, trial_id=tid), every.score_samples(X, trial_id=tid))
    for bad in (0, 1.5, True, "half"):
        with pytest.raises(ModelError, match="max_features"):
            fit(max_features=bad)


def test_recording_periods_follow_the_clock_then_the_table_order():
    """Trials are dealt into 4 runs of recording time by their first stamp, ties (the authors' tables restart the
    clock each trial) by where they come in the table; too few trials for 25 a period (one of the authors'
    tables' 72 training trials) give none."""
    from slipviz.evaluation.split import recording_periods

    trial_id = np.repeat([f"t{i:03d}" for i in range(100)], 3)
    later_first = np.repeat(np.arange(100)[::-1], 3) * 10**9  # the table lists the latest trial first
    np.testing.assert_array_equal(recording_periods(trial_id, later_first), np.repeat(np.arange(4)[::-1], 75))
    np.testing.assert_array_equal(recording_periods(trial_id, np.zeros(300, np.int64)), np.repeat(np.arange(4), 75))
    assert recording_periods(trial_id[:297], later_first[:297]) is None  # 99 trials
    assert recording_periods(trial_id[:216], later_first[:216]) is None  # 72: one table's training trials


def drifting_trials():
    """48 trials whose microphone's level (MFCC 0) steps up from one recording period to the next, as a session's
    microphone gain or room does, while the load's fall marks each drop; with their recording periods."""
    from slipviz.evaluation.split import recording_periods

    X, y, tid = trials(48, 21)
    periods = recording_periods(tid, np.zeros(len(tid), np.int64), min_trials=12)  # small trials, fast trees
    X["mic"][:, 0] += 4.0 * periods
    return X, y, tid, periods


def test_features_that_drift_between_recording_periods_are_left_out(tmp_path):
    """drift_cut: the window features whose normal level tells the recording periods apart are named and no tree
    splits on them; without periods, or at cut 0, every feature stays; the names survive a save; old files (no
    drift_cut) load with every feature kept; a cut outside [0, 1) is one line."""
    from slipviz.evaluation.experiment import learned_line

    X, y, tid, periods = drifting_trials()

    def fit(with_periods: bool = True, **settings) -> LearnedDetector:
        return LearnedDetector(("ft", "mic"), **SMALL_TREES, **settings).fit(
            X, y, trial_id=tid, periods=periods if with_periods else None)

    screened = fit(drift_cut=0.05)
    assert "mic[0].now" in screened.drifting_features_
    # the load's level wanders too (a random walk over the whole set); its fall, which marks the drops, stays
    assert "ft[0].change1" not in screened.drifting_features_
    assert (screened.score_samples(X, trial_id=tid)[y == 1].min() > screened.score_samples(X, trial_id=tid)[y == 0].max())
    assert screened.training_summary_["drifting_features"] == screened.drifting_features_
    line = learned_line(screened.training_summary_)  # what `train` prints
    assert f"left out {len(screened.drifting_features_)} window feature(s)" in line and "mic[0].now" in line
    left_out = [screened.feature_names_.index(name) for name in screened.drifting_features_]
    splits = screened.trees_.feature[~screened.trees_.is_leaf]
    assert not np.isin(splits, left_out).any()
    assert fit(drift_cut=0.05, with_periods=False).drifting_features_ == []
    kept = fit(drift_cut=0.0)
    assert kept.drifting_features_ == [] and np.isin(kept.trees_.feature[~kept.trees_.is_leaf], left_out).any()
    screened.save(tmp_path / "m.slipviz")
    back = load_model(tmp_path / "m.slipviz")
    assert back.drifting_features_ == screened.drifting_features_ and back.drift_cut == 0.05
    np.testing.assert_array_equal(back.score_samples(X, trial_id=tid), screened.score_samples(X, trial_id=tid))
    for bad in (-0.1, 1.0, True, "0.05"):
        with pytest.raises(ModelError, match="drift_cut"):
            fit(drift_cut=bad)
    with pytest.raises(ModelError, match="recording periods for"):
        LearnedDetector(("ft", "mic"), **SMALL_TREES).fit(X, y, trial_id=tid, periods=periods[:-1])


def test_learned_models_written_before_the_drift_cut_load_with_every_feature(tmp_path):
    import json

    from safetensors.numpy import save_file

    from slipviz.model.io import HEADER_KEY, read_model_file

    X, y, tid, _ = drifting_trials()
    LearnedDetector(("ft", "mic"), **SMALL_TREES).fit(X, y, trial_id=tid).save(tmp_path / "new.slipviz")
    header, tensors = read_model_file(tmp_path / "new.slipviz")
    del header["params"]["drift_cut"], header["training_summary"]["drifting_features"]
    save_file(dict(tensors), str(tmp_path / "old.slipviz"), metadata={HEADER_KEY: json.dumps(header)})
    back = load_model(tmp_path / "old.slipviz")
    assert back.drift_cut == 0.0 and back.drifting_features_ == []
    assert LearnedDetector().drift_cut == 0.05  # new models screen


def test_a_session_outside_the_training_range_is_said(learned, tmp_path):
    """The model keeps its training normal rows' range of every window feature; rows of a session whose microphone
    spreads wider leave it far more often than its validation trials did, and the features are named; the record
    survives a save, and models saved before it load with none."""
    import json

    from safetensors.numpy import save_file

    from slipviz.evaluation.unseen import OUTSIDE_RATIO
    from slipviz.model.io import HEADER_KEY, read_model_file

    X, _, tid = trials(6, 3)
    same = learned.outside_range(X, tid)
    assert same.ratio < OUTSIDE_RATIO and 0 < learned.outside_reference_ < 0.05
    wider = learned.outside_range({"ft": X["ft"], "mic": 4 * X["mic"]}, tid)
    assert wider.ratio > OUTSIDE_RATIO > same.ratio
    assert list(wider.features) and all(name.startswith("mic[") for name in wider.features)
    from slipviz.evaluation.unseen import outside_problem

    assert wider.on == "validation" and "as often as on its validation trials" in outside_problem(wider)
    # only the rows counted are counted (`evaluate` counts those not labelled a slip); the windows stay whole trials
    first = tid == tid[0]
    assert learned.outside_range(X, tid, counted=first) == learned.outside_range(
        {m: v[first] for m, v in X.items()}, tid[first])
    assert list(wider.features.values()) == sorted(wider.features.values(), reverse=True)
    # validation rows that all fell inside: the ratio is taken against the floor, not against nothing
    from slipviz.model.learned import OUTSIDE_REFERENCE_FLOOR, OutsideRange

    assert OutsideRange(0.004, 0.0, {}).ratio == pytest.approx(0.004 / OUTSIDE_REFERENCE_FLOOR)

    learned.save(tmp_path / "m.slipviz")
    back = load_model(tmp_path / "m.slipviz")
    np.testing.assert_array_equal(back.normal_range_, learned.normal_range_)
    assert back.outside_range({"ft": X["ft"], "mic": 4 * X["mic"]}, tid) == wider

    header, tensors = read_model_file(tmp_path / "m.slipviz")
    del tensors["normal_range"], header["outside_reference"]
    save_file(tensors, str(tmp_path / "old.slipviz"), metadata={HEADER_KEY: json.dumps(header)})
    assert load_model(tmp_path / "old.slipviz").outside_range(X, tid) is None


def test_the_online_range_counts_equal_offline_and_a_session_watch_says_it_once(learned):
    """A trial's history stream counts, per feature the trees split on, the ticks outside the training range: the
    same counts as offline windows (a fork counts on its own, a reset starts again); a session's `RangeWatch` sums
    its trials and says one sentence once it has WATCH_TICKS ticks over OUTSIDE_RATIO, never for rows like the
    training ones."""
    from slipviz.evaluation.unseen import WATCH_TICKS, RangeWatch

    X, _, tid = trials(16, 3)
    wider = {"ft": X["ft"], "mic": 4 * X["mic"]}
    said = {"same": [], "wider": []}
    watches = {name: RangeWatch(learned, said[name].append) for name in said}
    for trial in dict.fromkeys(tid.tolist()):
        rows = np.flatnonzero(tid == trial)
        for name, data in (("same", X), ("wider", wider)):
            stream = learned.history_stream()
            for i in rows:
                stream.push({m: v[i : i + 1] for m, v in data.items()})
                if i == rows[len(rows) // 2]:
                    fork = stream.fork()
                watches[name].update(stream, stream.outside_counts())
            counts, ticks = stream.outside_counts()
            offline = learned._outside_cells(learned.windows({m: v[rows] for m, v in data.items()}, tid[rows]))
            np.testing.assert_array_equal(counts, offline.sum(axis=0))
            assert ticks == len(rows) and fork.outside_counts()[1] == len(rows) // 2 + 1
    assert len(tid) >= WATCH_TICKS
    assert said["same"] == [] and len(said["wider"]) == 1 and "leave the range" in said["wider"][0]
    assert learned.outside_report(*stream.outside_counts()) == learned.outside_range(
        {m: v[rows] for m, v in wider.items()}, tid[rows])
    stream.reset()
    assert stream.outside_counts()[1] == 0 and not stream.outside_counts()[0].any()


def test_replay_says_once_when_the_session_leaves_the_training_range(hybrid_cli, tmp_path, monkeypatch, capsys):
    """`slipviz replay` of a session whose window features leave the hybrid's training range (here: a model whose
    recorded range was narrowed to nothing) prints one warning line for the whole replay, not one a bag."""
    from slipviz.cli import run
    from slipviz.evaluation import unseen

    work, _ = hybrid_cli
    det = load_model(work / "hybrid.slipviz")
    learned = det.detectors_["learned"]
    middle = learned.normal_range_.mean(axis=0)
    learned.normal_range_ = np.stack([middle, middle])
    det.save(tmp_path / "narrow.slipviz")
    monkeypatch.setattr(unseen, "WATCH_TICKS", 20)  # the tiny bags hold fewer ticks than a minute
    capsys.readouterr()
    for model, lines in ((work / "hybrid.slipviz", 0), (tmp_path / "narrow.slipviz", 1)):
        code = run(["replay", str(work / "bags"), "--model", str(model), "--as-fast-as-possible"])
        captured = capsys.readouterr()
        assert code == 0, captured.err
        said = [line for line in captured.err.splitlines() if "leave the range" in line]
        assert len(said) == lines, captured.err
        assert all(line.startswith("warning: replay: ") and "retrain" in line for line in said)


def test_evaluate_warns_when_a_session_leaves_the_training_range(tiny_table):
    """`evaluate_model` says in one warning when the dataset's window features leave the learned member's training
    range more than OUTSIDE_RATIO times as often as the validation trials did (a model of one of the authors'
    tables met 3.6-10.6x on the others, and 3-23 false alarms a minute), and records the ratio; not on the
    model's own test trials, and never for the paper's detector."""
    import dataclasses
    import warnings

    from slipviz.errors import RecordingWarning
    from slipviz.evaluation.experiment import TrainConfig, run
    from slipviz.evaluation.unseen import OUTSIDE_RATIO, evaluate_model

    table = tiny_table.with_modalities(("ft", "mic"))
    for kind in ("learned", "hybrid"):
        det, _, _ = run(table, TrainConfig(detector=kind, max_epochs=2, patience=1, learned=dict(SMALL_TREES),
                                           policy_folds=0), ("ft", "mic"))
        with warnings.catch_warnings():
            warnings.simplefilter("error", RecordingWarning)
            warnings.filterwarnings("ignore", ".*trained or tuned this model", RecordingWarning)
            own = evaluate_model(det, table, source="own.npz")
        assert own.extra["evaluation"]["outside_range"]["ratio"] < OUTSIDE_RATIO
        louder = dataclasses.replace(table, features={**table.features, "mic": 4 * table.features["mic"]})
        with pytest.warns(RecordingWarning, match=r"louder\.npz: its window features leave the range the model "
                                                  r"learned on [0-9.]+x as often .* most: mic\["):
            other = evaluate_model(det, louder, source="louder.npz")
        assert other.extra["evaluation"]["outside_range"]["ratio"] > OUTSIDE_RATIO
    paper, _, _ = run(table, TrainConfig(max_epochs=2, patience=1), ("ft", "mic"))
    assert paper.outside_range(table.features, table.trial_id) is None


def test_train_hands_the_learned_member_the_recording_periods(tiny_table, monkeypatch):
    """`train`'s learned and hybrid detectors get each training row's recording period (here with one trial a
    period, the tiny set being small), so their drift screen sees the training trials' order in time."""
    from slipviz.evaluation import experiment
    from slipviz.evaluation.experiment import TrainConfig, run
    from slipviz.evaluation.split import recording_periods

    monkeypatch.setattr(experiment, "recording_periods", lambda t, s: recording_periods(t, s, min_trials=1))
    seen = []
    fit = LearnedDetector.fit
    monkeypatch.setattr(LearnedDetector, "fit", lambda self, *a, **k: seen.append(k.get("periods")) or fit(self, *a, **k))
    table = tiny_table.with_modalities(("ft", "mic"))
    for kind in ("learned", "hybrid"):
        run(table, TrainConfig(detector=kind, max_epochs=2, patience=1, learned=dict(SMALL_TREES), policy_folds=0),
            ("ft", "mic"))
    assert len(seen) == 2 and all(p is not None and len(np.unique(p)) == 4 for p in seen)


def test_models_written_before_hybrids_still_load(tmp_path):
    """A late-fused file from before: members without a class name, the member sets spelled out, no hybrid keys."""
    import json

    from safetensors.numpy import save_file

    from slipviz.model.io import HEADER_KEY, read_model_file

    X, y, tid = trials(8, 11)
    normal = y == 0
    det = FusedDetector(("ft", "mic"), seed=0, **SMALL_NAP).fit({k: v[normal] for k, v in X.items()},
                                                                 {k: v[normal] for k, v in X.items()})
    det.save(tmp_path / "new.slipviz")
    header, tensors = read_model_file(tmp_path / "new.slipviz")
    for member in header["members"].values():
        del member["class"]
    params = header["params"]
    for key in ("learned", "novelty_share", "early"):
        del params[key]
    params["members"] = {"ft": ["ft"], "mic": ["mic"], "early": ["ft", "mic"]}
    header["params"] = params
    old = tmp_path / "old.slipviz"
    save_file(dict(tensors), str(old), metadata={HEADER_KEY: json.dumps(header)})
    back = load_model(old)
    assert back.kind_ == "paper" and list(back.detectors_) == list(det.detectors_)
    np.testing.assert_array_equal(back.score_samples(X), det.score_samples(X))


def test_the_nap_channel_account_counts_each_alarm_by_the_channel_that_made_it():
    """Three trials of 40 ticks, drops at tick 30: the learned member raises the first, a NAP member the second,
    nobody the third; a NAP member's normal tick raises one false alarm. The account says so, and what the
    low share would give (retuned the same way, on the same rows)."""
    import dataclasses

    from slipviz.evaluation.nap_channel import LOW_SHARE, account
    from slipviz.evaluation.policy import tune
    from slipviz.model.policy import AlarmPolicy

    tid = np.repeat(["a", "b", "c"], 40)
    t_drop = np.tile((np.arange(40) - 30) * 0.1, 3)
    learned, ft = np.zeros(120), np.zeros(120)
    learned[31] = 20.0  # trial a's drop, by the trees
    ft[40 + 32] = 20.0  # trial b's drop, by the NAP member
    ft[80 + 10] = 20.0  # trial c, long before its drop: a false alarm by the NAP member
    surprises = {"learned": learned, "ft": ft}
    retune = lambda scores: tune(scores, tid, t_drop, budget_per_min=3.0)  # noqa: E731
    rule = "novelty:learned|ft"
    fused = np.maximum(learned + np.log1p(-0.25), ft + np.log(0.25))
    tuned = dataclasses.replace(retune(fused), policy=AlarmPolicy(threshold=5.0))  # one that lets the false alarm by
    got = account(rule, 0.25, surprises, tid, t_drop, tuned, retune, "validation trials")
    assert (got.drops, got.caught, got.caught_by_nap) == (3, 2, 1)
    assert (got.false_alarms, got.false_alarms_by_nap) == (1, 1)
    low = retune(np.maximum(learned + np.log1p(-LOW_SHARE), ft + np.log(LOW_SHARE)))
    assert (got.caught_at_low_share, got.false_alarms_at_low_share) == (low.counts.detected, low.counts.false_alarms)
    line = got.line()
    assert line.startswith("NAP channel (share 0.25) on the validation trials: it raised 1 of the 2 drops")
    assert "--novelty-share" not in line  # it raised a drop: no advice to turn it down
    assert "at share" not in account(rule, LOW_SHARE, surprises, tid, t_drop, tuned, retune, "x").line()


def test_train_hybrid_prints_what_its_nap_channel_did(hybrid_cli):
    work, text = hybrid_cli
    lines = [line for line in text.splitlines() if "NAP channel (share 0.25) on the validation trials" in line]
    assert len(lines) == 1 and "drops the policy catches" in lines[0] and "false alarms" in lines[0], text
