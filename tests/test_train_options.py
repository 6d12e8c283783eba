"""Training recipes and `slipviz train`'s training options (--recipe, --batch-size, --lr, --bottleneck,
--hidden-layer-sizes): they reach the model, training takes the steps it reports, bad values are one line."""

from __future__ import annotations

import math

import numpy as np
import pytest

from conftest import build_dataset
from slipviz.cli import run
from slipviz.evaluation.experiment import TrainConfig
from slipviz.model.contract import load_model
from slipviz.model.defaults import NAP_DEFAULTS, RECIPES
from slipviz.model.detector import NAPDetector
from slipviz.model.errors import ModelError


@pytest.fixture(scope="module")
def built(tiny_bags, tmp_path_factory):
    return build_dataset(tiny_bags, tmp_path_factory.mktemp("train_options"))


def _low_rank(n=400, d=30, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(0, 1, (n, 3)) @ rng.normal(0, 1, (3, d)) + 0.05 * rng.normal(0, 1, (n, d))).astype(np.float32)


def test_recipes_resolve_and_explicit_fields_override():
    assert RECIPES["default"] == {k: NAP_DEFAULTS[k] for k in RECIPES["default"]}
    assert RECIPES["default"] == RECIPES["paper"]  # the measured choice on the real tables (model/defaults.py)
    assert RECIPES["default"]["nap_shrinkage"] == 0.0  # the paper's NAP; "auto" is opt-in
    # shrinking widths are one setting away, in the recipe for image-like data and by bottleneck=None
    X = _low_rank(60, 64)
    assert NAPDetector(max_epochs=1, bottleneck=None).fit(X).autoencoder_.widths == [64, 52, 41, 30, 19, 8]
    assert NAPDetector(**{**RECIPES["rapp"], "max_epochs": 1}).fit(X).autoencoder_.widths[-1] == 8
    assert NAPDetector(max_epochs=1).fit(X).autoencoder_.widths[-1] == 100
    paper = TrainConfig(recipe="paper").detector_kwargs()
    assert paper["bottleneck"] == 100 and paper["batch_size"] == 7000 and paper["max_epochs"] == 20
    assert paper["batchnorm_stats"] == "running"
    mine = TrainConfig(recipe="paper", batch_size=64, lr=3e-4, hidden_layer_sizes=[16, 4]).detector_kwargs()
    assert (mine["batch_size"], mine["lr"], mine["hidden_layer_sizes"], mine["max_epochs"]) == (64, 3e-4, (16, 4), 20)
    with pytest.raises(ModelError, match="recipe 'fast'"):
        TrainConfig(recipe="fast")


def test_hidden_layer_sizes_build_the_network_and_survive_save(tmp_path):
    X = _low_rank()
    det = NAPDetector(hidden_layer_sizes=(16, 8, 4), batch_size=64, max_epochs=3, patience=3, seed=0).fit(X[:320], X[320:])
    assert det.autoencoder_.widths == [30, 16, 8, 4]
    assert [m.out_features for m in det.autoencoder_.decoder if hasattr(m, "out_features")] == [30]
    # 320 rows in batches of 64 = 5 steps per epoch: Adam's step count says what training did
    assert det.n_epochs_ == 3 and len(det.train_loss_) == 3
    det.save(tmp_path / "m.safetensors")
    again = NAPDetector.load(tmp_path / "m.safetensors")
    assert again.autoencoder_.widths == [30, 16, 8, 4]
    np.testing.assert_allclose(again.score_samples(X[:20]), det.score_samples(X[:20]), rtol=1e-5)


def test_bad_settings_are_model_errors_before_training():
    X = _low_rank(50)
    for params, text in (({"hidden_layer_sizes": (8, 0)}, "positive widths"), ({"bottleneck": 1.5}, "ratio"),
                         ({"lr": -1.0}, "lr=-1.0"), ({"n_layers": 0}, "n_layers=0")):
        with pytest.raises(ModelError, match=text):
            NAPDetector(**params).fit(X)


def test_train_options_reach_the_model_and_the_summary(built, capsys):
    work = built
    model = work / "opts.slipviz"
    code = run(["train", str(work / "ds.npz"), "-o", str(model), "--modalities", "ft,mic", "--epochs", "3",
                "--patience", "3", "--batch-size", "32", "--lr", "0.002", "--hidden-layer-sizes", "48,12"])
    assert code == 0, capsys.readouterr().err
    text = capsys.readouterr().out
    detector = load_model(model)
    ae = detector.detector_
    assert (ae.batch_size, ae.lr, tuple(ae.hidden_layer_sizes)) == (32, 0.002, (48, 12))
    assert ae.autoencoder_.widths[1:] == [48, 12]
    steps_per_epoch = math.ceil(ae.n_train_ / 32)
    assert f"{ae.n_epochs_ * steps_per_epoch} gradient steps ({steps_per_epoch} per epoch)" in text, text
    assert f"kept epoch {ae.best_epoch_ + 1}" in text  # counted from 1, as the epochs are
    # the paper's recipe: batch 7000 is one step per epoch here, bottleneck 100 as it is
    paper = work / "paper.slipviz"
    assert run(["train", str(work / "ds.npz"), "-o", str(paper), "--modalities", "ft,mic", "--recipe", "paper",
                "--epochs", "2", "--bottleneck", "auto"]) == 0
    captured = capsys.readouterr()
    ae = load_model(paper).detector_
    assert ae.batch_size == 7000 and ae.batchnorm_stats == "running" and ae.bottleneck is None
    assert ae.autoencoder_.widths[-1] < ae.autoencoder_.widths[0]
    assert "(1 per epoch)" in captured.out
    assert "NAP shrinkage 0 (the paper's)" in captured.out
    # opt-in shrinkage: the summary says what "auto" chose and why
    auto = work / "auto.slipviz"
    assert run(["train", str(work / "ds.npz"), "-o", str(auto), "--modalities", "ft,mic", "--epochs", "2",
                "--nap-shrinkage", "auto"]) == 0
    ae = load_model(auto).detector_
    assert ae.nap_shrinkage == "auto" and ae.nap_held_out_ratio_ is not None
    assert f"NAP shrinkage {ae.nap_shrinkage_:g}" in capsys.readouterr().out


@pytest.mark.parametrize("args, expected", [
    (["--batch-size", "1"], "--batch-size 1"),
    (["--lr", "0"], "--lr 0"),
    (["--hidden-layer-sizes", "64,x"], "--hidden-layer-sizes '64,x'"),
    (["--hidden-layer-sizes", "64,0"], "--hidden-layer-sizes '64,0'"),
    (["--bottleneck", "-3"], "--bottleneck '-3'"),
    (["--bottleneck", "wide"], "--bottleneck 'wide'"),
    (["--recipe", "fast"], "--recipe 'fast'"),
    (["--nap-shrinkage", "-1"], "--nap-shrinkage '-1'"),
    (["--nap-shrinkage", "lots"], "--nap-shrinkage 'lots'"),
])
def test_bad_training_options_are_one_line(built, capsys, args, expected):
    assert run(["train", str(built / "ds.npz"), "-o", str(built / "never.slipviz"), *args]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not (built / "never.slipviz").exists()


def test_training_and_scoring_do_not_depend_on_the_thread_count(tiny_table):
    """`train` (experiment.run) on a machine of 2 cores and of 1 gives the same model: the fit and the scores run
    on one thread, as `ablate`'s and `score`'s tasks do (fitted on 2 threads the synth-4 demo's test AUROC was .723, on 1 .706)."""
    import torch

    from slipviz.evaluation.experiment import run as train_run

    config = TrainConfig(seed=0, max_epochs=3, batch_size=64)
    before = torch.get_num_threads()
    results = []
    try:
        for threads in (2, 1):
            torch.set_num_threads(threads)
            detector, result, _ = train_run(tiny_table, config)
            results.append((detector.threshold_, result.score))
            assert torch.get_num_threads() == threads  # restored after the pinned block
    finally:
        torch.set_num_threads(before)
    (threshold_2, score_2), (threshold_1, score_1) = results
    assert threshold_2 == threshold_1
    np.testing.assert_array_equal(score_2, score_1)
