"""The base IMU: a new message kind (one entry of recordings/messages.py) and an opt-in modality (one spec module),
through synth (`--with imu`), the bag reader, dataset build, train, view, replay and live (a real `slipviz serve`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from slipviz.features.dataset import assemble, build_dataset, load_trials
from slipviz.features.modalities import PAPER_MODALITIES, default_dataset_modalities
from slipviz.model.pipeline import SlipDetector
from slipviz.online import replay_recording
from slipviz.recordings import messages as M
from slipviz.recordings.bag import BagRecording
from conftest import write_bags

WITH_IMU = (*PAPER_MODALITIES, "imu")
IMU_TOPIC = M.HSR_TOPICS["base_imu"][0]
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    return write_bags(tmp_path_factory.mktemp("imu_bags"), 4, ["book", "metal_cup"], seed=13, extra=("imu",))


@pytest.fixture(scope="module")
def trials(bags):
    return load_trials(bags)


@pytest.fixture(scope="module")
def model(trials) -> SlipDetector:
    table = assemble(trials, modalities=WITH_IMU)
    return SlipDetector(WITH_IMU, bottleneck=8, max_epochs=2, patience=2).fit(table.features, table.features)


def test_the_bag_reader_decodes_the_imu_with_its_kind(bags):
    recording = BagRecording(bags[0])
    assert recording.streams["base_imu"].topic == IMU_TOPIC and M.kind_of("base_imu").name == "imu"
    stamps, payloads = recording.payloads("base_imu")
    values = np.stack(payloads)
    assert values.shape == (len(stamps), 6) and abs(np.median(values[:, 2]) - 9.81) < 0.1


def test_dataset_build_reads_the_imu_only_when_asked(bags, trials, tmp_path):
    assert "imu" in trials[0].modalities and "imu" not in default_dataset_modalities(trials[0].modalities)
    table = build_dataset(bags, cache_dir=tmp_path / "cache", modalities=WITH_IMU)
    imu = table.features["imu"]
    assert imu.shape == (len(table), 6) and np.isfinite(imu).all()
    default = build_dataset(bags, cache_dir=tmp_path / "cache")
    assert "imu" not in default.modalities
    np.testing.assert_array_equal(default.stamp_ns, table.stamp_ns)  # the grid is unchanged


def test_train_and_replay_equal_offline(bags, trials, model):
    assert model.integration_.output_dim == 1728 + 6 * 64 and "imu" in model.scaler_min_
    result = replay_recording(bags[0], model, speed=None, keep_features=True)
    trial = trials[0]
    table = assemble([replace(trial, meta=replace(trial.meta, drop_ns=None))], None, model.modalities)
    assert np.array_equal(result.stamps_ns, table.stamp_ns)
    np.testing.assert_allclose(np.concatenate([t.features["imu"] for t in result.ticks]), table.features["imu"], rtol=1e-6)
    np.testing.assert_allclose(result.scores, model.score_samples(table.features), rtol=1e-4, atol=1e-6)


def test_view_plots_the_imu_through_its_kind(bags, model, tmp_path):
    from rerun.chunk import RrdReader

    from slipviz.viz.view import NamedDetector, save_trial, score_tracks

    target = tmp_path / "trial.rrd"
    recording = BagRecording(bags[0])
    save_trial(recording, target, scores=score_tracks(recording, [NamedDetector("imu", model)]))
    chunks = RrdReader(target).stream().filter(content=M.IMU_ACCELERATION, is_static=False).to_chunks()
    assert sum(c.num_rows for c in chunks) == len(recording.stamps("base_imu"))


def test_live_over_a_real_server_equals_the_replay(bags, model, tmp_path):
    from test_live import live_equals_replay

    live_equals_replay(bags[0], model, tmp_path, "base_imu", "imu")
