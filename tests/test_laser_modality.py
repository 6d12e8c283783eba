"""The base laser scan: a new message kind (one entry of recordings/messages.py) and an opt-in modality (one spec
module), through synth (`--with laser_scan`), the bag reader, dataset build, train, view, replay and live."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from slipviz.features.dataset import assemble, build_dataset, load_trials
from slipviz.features.modalities import PAPER_MODALITIES, default_dataset_modalities
from slipviz.features.modalities.laser import FAR_M, SECTORS, scan_sectors
from slipviz.model.pipeline import SlipDetector
from slipviz.online import replay_recording
from slipviz.recordings import messages as M
from slipviz.recordings.bag import BagRecording
from conftest import write_bags

WITH_LASER = (*PAPER_MODALITIES, "laser")
SCAN_TOPIC = M.HSR_TOPICS["base_scan"][0]
BEAMS = M.SCAN_BEAMS  # the HSR's base scan
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def bags(tmp_path_factory) -> list[Path]:
    return write_bags(tmp_path_factory.mktemp("laser_bags"), 4, ["book", "metal_cup"], seed=17, extra=("laser_scan",))


@pytest.fixture(scope="module")
def model(bags) -> SlipDetector:
    table = assemble(load_trials(bags), modalities=WITH_LASER)
    return SlipDetector(WITH_LASER, bottleneck=8, max_epochs=2, patience=2).fit(table.features, table.features)


def test_the_bag_reader_decodes_the_scan_with_its_kind(bags):
    recording = BagRecording(bags[0])
    assert recording.streams["base_scan"].topic == SCAN_TOPIC and M.kind_of("base_scan").name == "laser_scan"
    stamps, payloads = recording.payloads("base_scan")
    assert len(payloads) == len(stamps) and payloads[0].shape == (BEAMS,)
    assert np.isnan(payloads[0]).any() and np.nanmin(payloads[0]) > 1.5  # no returns are NaN; nothing near before the drop


def test_sectors_are_the_nearest_range_of_each_and_any_beam_count_works():
    ranges = np.full(BEAMS, 3.0, np.float32)
    ranges[0] = 0.5
    ranges[-3:] = np.nan
    sectors = scan_sectors(ranges)
    assert sectors.shape == (SECTORS,) and sectors[0] == 0.5 and sectors[-1] == 3.0
    assert scan_sectors(np.full(720, np.nan)).tolist() == [FAR_M] * SECTORS
    assert scan_sectors(np.ones(10)) is None  # fewer beams than sectors: no row


def test_dataset_build_reads_the_scan_only_when_asked_and_sees_the_fallen_object(bags, tmp_path):
    trials = load_trials(bags[:1])
    assert "laser" in trials[0].modalities and "laser" not in default_dataset_modalities(trials[0].modalities)
    table = build_dataset(bags, cache_dir=tmp_path / "cache", modalities=WITH_LASER)
    laser = table.features["laser"]
    assert laser.shape == (len(table), SECTORS) and np.isfinite(laser).all()
    nearest = laser.min(axis=1)
    assert (nearest[table.t_drop_s < 0] > 1.5).all() and (nearest < 0.5).any()  # the object once it has landed
    default = build_dataset(bags, cache_dir=tmp_path / "cache")
    np.testing.assert_array_equal(default.stamp_ns, table.stamp_ns)  # the grid is unchanged


def test_train_replay_equal_offline_and_view(bags, model, tmp_path):
    from rerun.chunk import RrdReader

    from slipviz.viz.view import NamedDetector, save_trial, score_tracks

    assert model.integration_.output_dim == 1728 + 2 * 64 and "laser" in model.scaler_min_
    result = replay_recording(bags[0], model, speed=None, keep_features=True)
    trial = load_trials(bags[:1])[0]
    table = assemble([replace(trial, meta=replace(trial.meta, drop_ns=None))], None, model.modalities)
    assert np.array_equal(result.stamps_ns, table.stamp_ns)
    np.testing.assert_allclose(np.concatenate([t.features["laser"] for t in result.ticks]), table.features["laser"])
    np.testing.assert_allclose(result.scores, model.score_samples(table.features), rtol=1e-4, atol=1e-6)
    target = tmp_path / "trial.rrd"
    recording = BagRecording(bags[0])
    save_trial(recording, target, scores=score_tracks(recording, [NamedDetector("laser", model)]))
    chunks = RrdReader(target).stream().filter(content=M.SCAN_MIN_RANGE, is_static=False).to_chunks()
    assert sum(c.num_rows for c in chunks) == len(recording.stamps("base_scan"))


def test_live_over_a_real_server_equals_the_replay(bags, model, tmp_path):
    from test_live import live_equals_replay

    live_equals_replay(bags[0], model, tmp_path, "base_scan", "laser")
