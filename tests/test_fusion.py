"""Late fusion: calibrated surprises, a rule chosen on validation, never worse than the best sensor."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from slipviz.features.context import RelativeStream, relative
from slipviz.model.errors import ModelError
from slipviz.model.fusion import FusedDetector, TailCalibrator, apply_rule, candidate_rules

TICKS = 30
SMALL = dict(bottleneck=None, max_epochs=3, patience=2, batch_size=256)


def make_rows(n_trials: int, seed: int, noise_modality: str = "mic"):
    """Trials of TICKS rows, the last 5 a slip: one informative modality, the other pure noise."""
    rng = np.random.default_rng(seed)
    label = np.tile(np.r_[np.zeros(TICKS - 5), np.ones(5)], n_trials).astype(int)
    trial = np.repeat([f"s{seed}-{i}" for i in range(n_trials)], TICKS)
    ft = rng.normal(100, 10, (len(label), 1))
    mic = rng.normal(0, 1, (len(label), 13))
    if noise_modality == "mic":
        ft[label == 1] += 60.0
    else:
        mic[label == 1] += 2.5
    return {"ft": ft.astype(np.float32), "mic": mic.astype(np.float32)}, label, trial


def select(features, mask):
    return {k: v[mask] for k, v in features.items()}


@pytest.mark.parametrize("noise", ["mic", "ft"])
def test_fusion_never_loses_to_the_best_sensor_when_one_is_pure_noise(noise):
    train, train_label, train_trial = make_rows(30, 1, noise)
    tune_f, tune_label, tune_trial = make_rows(15, 2, noise)
    test_f, test_label, test_trial = make_rows(15, 3, noise)
    normal = train_label == 0
    fused = FusedDetector(("ft", "mic"), seed=0, **SMALL).fit(
        select(train, normal), select(tune_f, tune_label == 0), tune_features=tune_f, tune_label=tune_label,
    )
    assert set(fused.detectors_) == {"ft", "mic", "early"}
    fused_auc = roc_auc_score(test_label, fused.score_samples(test_f))
    singles = {m: roc_auc_score(test_label, s) for m, s in fused.member_scores(test_f).items() if m != "early"}
    assert fused_auc >= max(singles.values()) - 0.01, (fused.rule_, fused_auc, singles)
    assert singles[noise] < 0.7  # the noise sensor really is noise
    assert "single:" + noise != fused.rule_


def test_rule_fallback_and_validation():
    train, label, _ = make_rows(20, 4)
    val, vlabel, _ = make_rows(8, 5)
    fused = FusedDetector(("ft", "mic"), seed=0, **SMALL).fit(select(train, label == 0), select(val, vlabel == 0))
    assert fused.rule_ == "single:early"  # no slip rows to tune on: the paper's early fusion
    alone = FusedDetector(("ft", "mic"), early=False, seed=0, **SMALL).fit(select(train, label == 0), select(val, vlabel == 0))
    assert alone.rule_ == "sum:ft+mic"
    assert fused.rule_table_ == []
    with pytest.raises(ModelError):
        FusedDetector(("ft", "mic"), rule="median:ft", seed=0, **SMALL).fit(select(train, label == 0), select(val, vlabel == 0))
    assert candidate_rules(["a", "b"]) == ["single:a", "single:b", "sum:a+b", "max:a+b"]
    with pytest.raises(ModelError):
        apply_rule("sum:a+zz", {"a": np.zeros(2)})


def test_tail_calibrator_is_monotone_and_does_not_saturate():
    rng = np.random.default_rng(0)
    val = rng.gamma(2.0, 1.0, 500)
    cal = TailCalibrator.fit(val)
    s = np.linspace(0.01, 3 * val.max(), 400)
    surprise = cal.surprise(s)
    assert np.all(np.diff(surprise) >= -1e-12)
    assert surprise[-1] > cal.surprise(np.array([val.max()]))[0] + 1.0  # keeps growing past the largest score
    # below the tail: the empirical tail probability
    assert cal.surprise(np.array([np.median(val)]))[0] == pytest.approx(-np.log((1 + 250) / 501), abs=0.02)


def test_a_mass_of_nearly_tied_scores_at_the_tail_quantile_does_not_shrink_the_tail():
    """A tree ensemble's log-odds: most normal rows share nearly one value (a spread of 3e-4), a few lie above.
    Fitted to the near-zero excesses, the exponential made the largest normal score 85 nats surprising and
    muted the NAP channel; the tail now starts above the cluster, so no normal score is called rarer than a
    few times what its rank says. Scores without such a cluster are calibrated as before."""
    rng = np.random.default_rng(0)
    tied = np.r_[-4.0 + rng.uniform(0, 3e-4, 820), np.linspace(-3.5, -1.0, 20)]
    cal = TailCalibrator.fit(tied)
    n = len(tied)
    assert cal.u > -4.0 + 2.9e-4 and cal.beta > 0.3, cal.to_dict()
    assert cal.surprise(np.array([tied.max()]))[0] <= np.log(n + 1) + 2.0
    assert np.all(np.diff(cal.surprise(np.linspace(-4.1, 3.0, 300))) >= -1e-12)
    smooth = rng.gamma(2.0, 1.0, 500)
    plain = TailCalibrator.fit(smooth)
    v = np.sort(np.log(smooth))  # positive scores are calibrated on their logarithm
    u = float(np.quantile(v, 0.9))
    assert plain.u == u and plain.beta == pytest.approx(float((v[v > u] - u).mean()))


def test_only_members_wider_tailed_out_of_fold_than_calibrated_ones_are_recalibrated():
    """Out of fold, a calibrated member's normal surprises have an exponential tail of scale ~1 (what -log of a
    tail probability gives); a camera's NAP on trials it never saw had 2.4-4.4 and set the policy's threshold
    at 15-27 (no drop caught). Only such a member is recalibrated, on them: its largest normal surprise comes
    back to what its rank says; a calibrated one is left as it is, and the tail is fitted on the surprises
    themselves, not their logarithm."""
    from slipviz.model.fusion import RECALIBRATE_ABOVE, out_of_fold_recalibrators

    rng = np.random.default_rng(0)
    n = 4000
    calibrated = rng.exponential(1.0, n)
    wide = 4.0 * rng.exponential(1.0, n)
    drop_rows = np.zeros(n, bool)
    drop_rows[-40:] = True  # rows that are not normal: never part of the fit
    wide[drop_rows] = 500.0
    again = out_of_fold_recalibrators({"ft": calibrated, "hand_rgb": wide}, ~drop_rows)
    assert list(again) == ["hand_rgb"] and not again["hand_rgb"].log
    assert 3.0 < again["hand_rgb"].beta < 5.0 and RECALIBRATE_ABOVE < 3.0
    assert wide[~drop_rows].max() > 25 and again["hand_rgb"].surprise(wide[~drop_rows]).max() < np.log(n) + 3
    assert np.all(np.diff(again["hand_rgb"].surprise(np.linspace(0, 60, 200))) >= -1e-12)
    assert out_of_fold_recalibrators({"ft": calibrated}, np.ones(n, bool), above=0.5)["ft"].beta == pytest.approx(1.0, abs=0.1)
    with pytest.raises(ModelError):
        TailCalibrator.fit(np.r_[0.0, 1.0, 2.0], log=True)


def test_relative_context_is_causal_and_streams_identically():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 1, (40, 2))
    trial = np.repeat(["a", "b"], 20)
    offline = relative(x, trial, lag=5)
    online = []
    for t in ("a", "b"):
        stream = RelativeStream(5)
        online.extend(stream.push(row) for row in x[trial == t])
    np.testing.assert_allclose(offline, np.array(online), atol=1e-6)
    changed = x.copy()
    changed[25:] = 99.0
    np.testing.assert_array_equal(relative(changed, trial, 5)[:25], offline[:25])
    assert np.all(offline[[0, 20]] == 0)
