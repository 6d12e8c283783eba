"""Every command is a Python call: the library functions behind synth, dataset build, ablate, evaluate and replay."""

from __future__ import annotations

import json

import numpy as np

from slipviz.evaluation.experiment import TrainConfig, ablate_to, ablation_plan
from slipviz.evaluation.report import evaluate_results
from slipviz.features.dataset import FeatureTable, build_dataset
from slipviz.recordings.synth.request import SynthRequest, synthesize


def test_synth_dataset_ablate_evaluate_through_the_api(tmp_path, tiny_bags):
    # one worker: a fork pool inside a process that already runs torch threads can deadlock
    manifest = synthesize(tmp_path / "bags", SynthRequest(trials=2, objects=["book"], resolution="32x24", duration_s=2.0), workers=1)
    assert len(manifest["trials"]) == 2 and json.loads((tmp_path / "bags" / "manifest.json").read_text())
    steps = []
    table = build_dataset(tiny_bags, cache_dir=tmp_path / "cache", on_progress=lambda name, total: steps.append(total))
    assert steps == [len(tiny_bags)] * len(tiny_bags) and len(table.trials()) >= 10
    table.save(tmp_path / "ds.npz")
    assert FeatureTable.load(tmp_path / "ds.npz").modalities == table.modalities
    sets, conds, protos = ablation_plan(table, None, ["all"], ["paper"])
    assert sets == ["multimodal", "force-torque", "RGB", "depth", "microphone"]
    results = ablate_to(tmp_path / "abl", table, TrainConfig(max_epochs=1, patience=1), sensor_sets=["multimodal", "force-torque"],
                        conditions=["all"], protocols=["paper"])
    assert len(results) == 2 and len(list((tmp_path / "abl").glob("*.npz"))) == 2
    loaded, paths = evaluate_results([tmp_path / "abl"], tmp_path / "report")
    assert len(loaded) == 2 and "quantile 0.9 of validation nap" in paths["md"].read_text()


def test_ablation_on_an_ft_and_mic_table_runs_the_sets_it_allows(tiny_table):
    table = tiny_table.with_modalities(("ft", "mic"))
    sets, _, _ = ablation_plan(table)
    assert sets == ["force-torque", "microphone", "ft+mic"]  # their fusion too: "multimodal" on such a table


def test_replay_summary(tiny_bags):
    from slipviz.features.dataset import assemble, load_trials
    from slipviz.model.pipeline import SlipDetector
    from slipviz.online.replay import replay, replay_summary, verdict

    table = assemble(load_trials(tiny_bags[:3]))
    model = SlipDetector(bottleneck=8, max_epochs=1, patience=1).fit(table.features, table.features)
    results = replay(tiny_bags[:2], model, speed=None)
    summary = replay_summary(results)
    assert summary["trials"] <= 2 and summary["latency"]["count"] == sum(len(r.ticks) for r in results)
    assert np.isfinite(summary["normal_min"]) and all(isinstance(verdict(r), str) for r in results)


def test_dataset_build_on_two_workers_is_identical_to_one(tmp_path, tiny_bags):
    one = build_dataset(tiny_bags, cache_dir=tmp_path / "c1", workers=1)
    two = build_dataset(tiny_bags, cache_dir=tmp_path / "c2", workers=2)
    one.save(tmp_path / "one.npz")
    two.save(tmp_path / "two.npz")
    assert (tmp_path / "one.npz").read_bytes() == (tmp_path / "two.npz").read_bytes()
    entries = lambda d: {p.name: p.read_bytes() for p in sorted(d.glob("*.npz"))}  # noqa: E731
    assert entries(tmp_path / "c1") == entries(tmp_path / "c2") and len(entries(tmp_path / "c1")) == len(tiny_bags)


def test_dataset_build_reports_labels_that_cannot_apply(tiny_trials):
    import pytest

    from slipviz.errors import RecordingWarning
    from slipviz.features.dataset import assemble
    from slipviz.recordings.types import TrialLabel

    real = tiny_trials[0].meta.trial_id
    labels = {"no-such-trial": TrialLabel("no-such-trial", drop_s=1.0), real: TrialLabel(real, drop_s=100.0)}
    with pytest.warns(RecordingWarning) as caught:
        assemble(tiny_trials, labels)
    texts = [str(w.message) for w in caught]
    assert any("1 label(s) match no recording given (no-such-trial)" in t for t in texts)
    assert any(f"the label of trial {real} puts the drop outside the recording" in t for t in texts)


def test_training_summary_states_steps_and_warns_at_the_first_or_last_epoch(tiny_table):
    from slipviz.evaluation.experiment import training_summary
    from slipviz.model.pipeline import SlipDetector

    table = tiny_table.with_modalities(("ft", "mic"))
    model = SlipDetector(("ft", "mic"), bottleneck=4, batch_size=64, max_epochs=3, patience=3).fit(table.features, table.features)
    ae = model.detector_
    summary = training_summary(model)
    assert summary["steps"] == summary["steps_per_epoch"] * ae.n_epochs_ and summary["steps_per_epoch"] == -(-ae.n_train_ // 64)
    ae.best_epoch_ = 0
    assert "the kept epoch is the first" in training_summary(model)["warning"]
    ae.best_epoch_, ae.n_epochs_ = 2, 3
    assert "the kept epoch is the last" in training_summary(model)["warning"]
    assert training_summary(model)["best_epoch"] == 3  # counted from 1 where it is printed: "3 epoch(s) ... kept epoch 3"
    ae.best_epoch_ = -1  # batchnorm_stats="exact" keeps the initial network when no epoch beat it
    assert "the initial, untrained one" in training_summary(model)["warning"]
    ae.best_epoch_ = 1
    assert training_summary(model)["warning"] == ""
