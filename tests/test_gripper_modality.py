"""The gripper modality (joint_states, not in the paper) works everywhere a paper modality does.

It was added as one spec module plus one registration line: these tests prove
that the table carries it through dataset build, train, score, view, replay
and ablate, and that datasets without it are unchanged.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from slipviz.evaluation.experiment import TrainConfig, ablate
from slipviz.features.dataset import FeatureTable, assemble, build_dataset, load_trials
from slipviz.features.modalities import MODALITIES, PAPER_MODALITIES, default_dataset_modalities, sensor_sets
from slipviz.model.contract import load_model
from slipviz.model.pipeline import SlipDetector
from slipviz.online import replay_recording
from conftest import write_bags

WITH_GRIPPER = (*PAPER_MODALITIES, "gripper")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    return write_bags(tmp_path_factory.mktemp("gripper_bags"), 6, ["book", "metal_cup"], seed=11)


@pytest.fixture(scope="module")
def trials(bags):
    return load_trials(bags)


@pytest.fixture(scope="module")
def model(trials) -> SlipDetector:
    table = assemble(trials, modalities=WITH_GRIPPER)
    return SlipDetector(WITH_GRIPPER, bottleneck=8, max_epochs=2, patience=2).fit(table.features, table.features)


def test_dataset_build_reads_the_gripper_only_when_asked(bags, trials, tmp_path):
    assert "gripper" in trials[0].modalities and "gripper" not in default_dataset_modalities(trials[0].modalities)
    table = build_dataset(bags, cache_dir=tmp_path / "cache", modalities=WITH_GRIPPER)
    grip = table.features["gripper"]
    assert grip.shape == (len(table), 2) and grip.dtype == np.float32 and np.isfinite(grip).all()
    # the hand is closed on the object before the drop and opens at the drop: position rises
    before, after = table.t_drop_s < -0.5, table.t_drop_s >= 0.2
    assert grip[after, 0].mean() > grip[before, 0].mean()
    default = build_dataset(bags, cache_dir=tmp_path / "cache")
    assert "gripper" not in default.modalities
    # the grid is the cameras' / F/T's / microphone's: adding the gripper moves no row
    np.testing.assert_array_equal(default.stamp_ns, table.stamp_ns)
    np.testing.assert_array_equal(default.features["ft"], table.features["ft"])
    table.save(tmp_path / "ds.npz")
    assert FeatureTable.load(tmp_path / "ds.npz").modalities == WITH_GRIPPER


def test_train_score_save_load(model, trials, tmp_path):
    table = assemble(trials, modalities=WITH_GRIPPER)
    assert model.integration_.output_dim == 1728 + 2 * 64
    assert "gripper" in model.scaler_min_  # min-max scaled like F/T and MFCC
    scores = model.score_samples(table.features)
    model.save(tmp_path / "m.slipviz")
    loaded = load_model(tmp_path / "m.slipviz")
    np.testing.assert_array_equal(loaded.score_samples(table.features), scores)


def test_replay_equals_offline(bags, trials, model):
    result = replay_recording(bags[0], model, speed=None, keep_features=True)
    trial = trials[0]
    table = assemble([replace(trial, meta=replace(trial.meta, drop_ns=None))], None, model.modalities)
    assert np.array_equal(result.stamps_ns, table.stamp_ns)
    online = np.concatenate([t.features["gripper"] for t in result.ticks])
    np.testing.assert_allclose(online, table.features["gripper"], rtol=1e-6)
    np.testing.assert_allclose(result.scores, model.score_samples(table.features), rtol=1e-4, atol=1e-6)


def test_ablate_trains_the_gripper_alone(trials):
    assert sensor_sets()["gripper"] == ("gripper",)
    table = assemble(trials, modalities=WITH_GRIPPER)
    results = ablate(table, TrainConfig(max_epochs=1, patience=1), sensor_sets=["multimodal", "gripper"],
                     conditions=["all"], protocols=["paper"])
    assert [r.sensor_set for r in results] == ["multimodal", "gripper"]
    assert np.isfinite(results[1].metrics()["auroc"])


def test_view_scores_a_gripper_model(bags, model, tmp_path):
    from rerun.chunk import RrdReader

    from slipviz.recordings.bag import BagRecording
    from slipviz.viz import entities as E
    from slipviz.viz.view import NamedDetector, save_trial, score_tracks

    target = tmp_path / "trial.rrd"
    recording = BagRecording(bags[0])
    try:
        save_trial(recording, target, scores=score_tracks(recording, [NamedDetector("grip", model)]))
    finally:
        recording.close()
    nap = RrdReader(target).stream().filter(content=E.detector_entity("grip", "nap"), is_static=False).to_chunks()
    assert sum(c.num_rows for c in nap) > 10
    assert MODALITIES["gripper"].entity == E.GRIPPER
