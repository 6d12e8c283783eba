"""Alarm policy: causal, streaming == offline, budget met on the tuning rows, plain-dict round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from slipviz.evaluation.metrics import trial_events
from slipviz.evaluation.policy import AlarmPolicy, Episodes, PolicyError, evaluate, tune


def episodes(n_trials=20, ticks=60, seed=0, gap=3.0, spikes=0.03):
    """Normal ticks ~N(0,1) with rare spikes, then a 5-tick slip window shifted by `gap`."""
    rng = np.random.default_rng(seed)
    scores, trial, t_drop, label = [], [], [], []
    for i in range(n_trials):
        s = rng.normal(0, 1, ticks)
        s[rng.random(ticks) < spikes] += 5.0
        s[-5:] += gap
        t = (np.arange(ticks) - (ticks - 5)) * 0.1
        scores.append(s); trial.append(np.full(ticks, f"tr{i:02d}")); t_drop.append(np.round(t, 6))
        lab = np.zeros(ticks, np.int8); lab[-5:] = 1; label.append(lab)
    return np.concatenate(scores), np.concatenate(trial), np.concatenate(t_drop), np.concatenate(label)


POLICIES = [
    AlarmPolicy(1.0),
    AlarmPolicy(0.5, k=2, n=3, refractory_ticks=4),
    AlarmPolicy(1.5, k=3, n=5, refractory_ticks=1, rearm_below=0.0),
    AlarmPolicy(-0.5, k=1, n=2, refractory_ticks=10, rearm_below=-1.0),
]


@pytest.mark.parametrize("policy", POLICIES, ids=lambda p: p.describe())
def test_streaming_equals_offline(policy):
    scores, trial, _, _ = episodes(seed=1)
    offline = policy.alarms(scores, trial)
    online = []
    for tr in dict.fromkeys(trial.tolist()):
        stream = policy.stream()
        online.extend(stream.push(s) for s in scores[trial == tr])
    assert np.array_equal(offline, np.array(online))
    assert offline.any()


@pytest.mark.parametrize("policy", POLICIES, ids=lambda p: p.describe())
def test_causal_future_never_changes_the_past(policy):
    scores, trial, _, _ = episodes(n_trials=1, ticks=200, seed=2)
    full = policy.alarms(scores)
    rng = np.random.default_rng(3)
    for cut in (1, 7, 50, 120, 199):
        changed = scores.copy()
        changed[cut:] = rng.normal(0, 10, len(changed) - cut)
        assert np.array_equal(policy.alarms(changed)[:cut], full[:cut])
        assert np.array_equal(policy.alarms(scores[:cut]), full[:cut])


def test_alarms_are_pulses_and_counting_matches_metrics():
    scores, trial, t_drop, label = episodes(seed=4)
    policy = AlarmPolicy(0.8, k=1, n=1, refractory_ticks=1)
    alarm = policy.alarms(scores, trial)
    assert not (alarm[1:] & alarm[:-1] & (trial[1:] == trial[:-1])).any()  # never two neighbouring ticks
    counts = evaluate(policy, scores, trial, t_drop)
    events = trial_events(trial, t_drop, label, alarm)
    assert counts.false_alarms == sum(e.false_alarms for e in events)
    assert counts.detected == sum(e.detected for e in events)
    assert counts.normal_min == pytest.approx(sum(e.normal_s for e in events) / 60)


def test_refractory_and_hysteresis():
    s = np.array([5, 5, 5, 5, 5, 0, 5, 5, 5], float)
    assert np.flatnonzero(AlarmPolicy(1.0, refractory_ticks=1).alarms(s)).tolist() == [0, 2, 4, 6, 8]
    assert np.flatnonzero(AlarmPolicy(1.0, refractory_ticks=3).alarms(s)).tolist() == [0, 4, 8]
    assert np.flatnonzero(AlarmPolicy(1.0, rearm_below=1.0).alarms(s)).tolist() == [0, 6]
    assert np.flatnonzero(AlarmPolicy(1.0, k=2, n=2, rearm_below=1.0).alarms(s)).tolist() == [1, 7]


@pytest.mark.parametrize("budget", [0.0, 0.5, 1.0, 3.0])
def test_tuned_policy_meets_the_budget_on_the_tuning_trials(budget):
    scores, trial, t_drop, _ = episodes(seed=5, spikes=0.03)
    tuned = tune(scores, trial, t_drop, budget_per_min=budget)
    counts = evaluate(tuned.policy, scores, trial, t_drop)
    assert counts == tuned.counts
    assert counts.false_alarms <= budget * counts.normal_min + 1e-9
    # the trade-off table is monotone: more false alarms allowed, never fewer drops detected
    rates = [row["detection_rate"] for row in tuned.table]
    assert rates == sorted(rates)
    if budget >= 1.0:
        assert counts.detection_rate >= 0.9  # an easy problem: the policy finds most drops


def test_tuning_without_separation_falls_back_to_silence():
    rng = np.random.default_rng(6)
    scores = rng.normal(0, 1, 600)
    trial = np.repeat([f"t{i}" for i in range(10)], 60)
    t_drop = np.tile(np.round((np.arange(60) - 55) * 0.1, 6), 10)
    tuned = tune(scores, trial, t_drop, budget_per_min=0.0)
    assert tuned.counts.false_alarms == 0


def test_round_trip_and_refusals():
    for policy in POLICIES + [AlarmPolicy(float("inf"))]:
        data = json.loads(json.dumps(policy.to_dict()))
        assert AlarmPolicy.from_dict(data) == policy
    good = POLICIES[1].to_dict()
    bad = [
        {"kind": "something.else", "threshold": 1.0},
        "not a dict",
        {**good, "version": 99},
        {**good, "k": 4},
        {**good, "k": 0},
        {**good, "threshold": "high"},
        {**good, "extra": 1},
        {k: v for k, v in good.items() if k != "threshold"},
        {**good, "refractory_ticks": 0},
        {**good, "n": True},
    ]
    for data in bad:
        with pytest.raises(PolicyError) as err:
            AlarmPolicy.from_dict(data)
        assert "\n" not in str(err.value) and str(err.value).startswith("alarm policy:")


def test_episodes_count_trials_without_drop_as_normal():
    t_drop = np.array([np.nan] * 10 + [-0.2, -0.1, 0.0, 0.1])
    trial = np.array(["a"] * 10 + ["b"] * 4)
    ep = Episodes(trial, t_drop)
    alarm = np.zeros(14, bool); alarm[[3, 11, 13]] = True
    c = ep.count(alarm)
    assert (c.drops, c.detected, c.false_alarms) == (1, 1, 2)
    assert c.normal_min == pytest.approx(12 * 0.1 / 60)
    assert c.delays_s == (0.1,)
