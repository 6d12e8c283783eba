"""Model layer: integration sizes, BN folding, NAP against the paper's formula, persistence, thresholds."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from slipviz.features.modalities import PAPER_MODALITIES
from slipviz.model import ModelError, NAPDetector, SlipDetector, integration_network, load_model, read_header
from slipviz.model.autoencoder import Autoencoder, fold_batchnorm, layer_widths
from slipviz.model.nap import HELD_OUT_RATIO, SHRINKAGE_GRID, default_rtol
from slipviz.errors import SlipvizError

SMALL = dict(bottleneck=8, max_epochs=4, patience=2)


def random_rows(n: int = 300, d: int = 40, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n, 5)) @ rng.normal(size=(5, d))  # low-rank structure + noise, like real features
    return (base + 0.3 * rng.normal(size=(n, d))).astype(np.float32)


def random_features(n: int, modalities=("hand_rgb", "head_depth", "ft", "mic"), ft_width: int = 1, seed: int = 0):
    rng = np.random.default_rng(seed)
    shapes = {"hand_rgb": (3, 32, 32), "head_rgb": (3, 32, 32), "head_depth": (1, 32, 32), "ft": (ft_width,), "mic": (13,)}
    out = {m: rng.random((n, *shapes[m]), dtype=np.float32) for m in modalities}
    if "ft" in out:
        out["ft"] = out["ft"] * 400.0  # grams: the pipeline scales it
    if "mic" in out:
        out["mic"] = out["mic"] * 80.0 - 60.0  # dB-like MFCC values
    return out


@pytest.fixture(scope="module")
def fitted():
    X, X_val = random_rows(300), random_rows(100, seed=1)
    return NAPDetector(**SMALL).fit(X, X_val), X, X_val


def manual_differences(model: Autoencoder, x: np.ndarray) -> np.ndarray:
    """d(x) built by hand from the module's layers: [x - x_hat, H_l(x) - H_l(x_hat)]."""
    model.eval()
    with torch.no_grad():
        t = torch.from_numpy(x)
        hidden, h = [], t
        for layer in model.encoder:
            h = layer(h)
            hidden.append(h)
        x_hat = h
        for layer in model.decoder:
            x_hat = layer(x_hat)
        hidden_hat, h = [], x_hat
        for layer in model.encoder:
            h = layer(h)
            hidden_hat.append(h)
        parts = [t - x_hat] + [a - b for a, b in zip(hidden, hidden_hat)]
        return torch.cat(parts, dim=1).numpy().astype(np.float64)


# -- integration network ---------------------------------------------------------
@pytest.mark.parametrize(
    "modalities, ft_width, size",
    [
        (("hand_rgb", "head_depth", "ft", "mic"), 1, 1728),
        (("hand_rgb",), 1, 1024),
        (("head_depth",), 1, 512),
        (("ft",), 1, 64),
        (("mic",), 1, 128),
        (("ft",), 6, 384),
        (("head_rgb",), 1, 1024),
    ],
)
def test_integration_output_sizes(modalities, ft_width, size):
    net = integration_network(modalities, ft_mode="wrench" if ft_width == 6 else "weight", seed=0)
    out = net.transform(random_features(3, modalities, ft_width))
    assert net.output_dim == size and out.shape == (3, size) and out.dtype == np.float32


def test_integration_is_seeded_order_fixed_and_batch_independent():
    feats = random_features(5)
    a = integration_network(("mic", "ft", "head_depth", "hand_rgb"), seed=3)
    assert a.modalities == ("hand_rgb", "head_depth", "ft", "mic")
    b = integration_network(PAPER_MODALITIES, seed=3)
    c = integration_network(PAPER_MODALITIES, seed=4)
    np.testing.assert_array_equal(a.transform(feats), b.transform(feats))
    assert not np.allclose(a.transform(feats), c.transform(feats))
    # float32 rounding of a batch depends on its size and the thread count (2.9e-6 seen on 2 threads)
    np.testing.assert_allclose(a.transform(feats, batch_size=2), a.transform(feats), rtol=1e-5, atol=1e-7)
    # the weight block is the scalar repeated over the 8x8 grid, right after RGB and depth
    out = a.transform(feats)
    np.testing.assert_array_equal(out[:, 1536:1600], np.repeat(feats["ft"], 64, axis=1))


# -- autoencoder -----------------------------------------------------------------
def test_layer_widths_match_the_paper():
    assert layer_widths(1728) == [1728, 1402, 1076, 751, 425, 100]
    model = Autoencoder(1728)
    assert [m.out_features if hasattr(m, "out_features") else m.linear.out_features for m in model.decoder] == [425, 751, 1076, 1402, 1728]
    assert sum(layer_widths(1728)) == 5482


def test_batchnorm_folding_equals_eval_module():
    model = Autoencoder(40, bottleneck=8, seed=1)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():  # non-trivial BN statistics and affine parameters
        for module in model.modules():
            if isinstance(module, torch.nn.BatchNorm1d):
                module.running_mean.copy_(torch.randn(module.num_features, generator=gen))
                module.running_var.copy_(torch.rand(module.num_features, generator=gen) + 0.5)
                module.weight.copy_(torch.randn(module.num_features, generator=gen))
                module.bias.copy_(torch.randn(module.num_features, generator=gen))
    model.eval()
    folded = fold_batchnorm(model)
    x = torch.from_numpy(random_rows(50))
    with torch.no_grad():
        torch.testing.assert_close(folded.forward(x), model(x), rtol=1e-4, atol=1e-4)
        for mine, ref in zip(folded.encode_layers(x), model.encode_layers(x)):
            torch.testing.assert_close(mine, ref, rtol=1e-4, atol=1e-4)


# -- NAP / SAP / recon -----------------------------------------------------------------
def test_nap_equals_the_papers_formula(fitted):
    det, X, X_val = fitted
    D = manual_differences(det.autoencoder_, X)
    mu = D.mean(axis=0)
    _, s, vt = np.linalg.svd(D - mu, full_matrices=False)
    keep = s > s[0] * default_rtol(*D.shape)
    assert det.nap_.n_dropped == int((~keep).sum()) >= 8  # the code layer is linear in layer 4: rank loss >= 8
    V, s = vt[keep].T, s[keep]
    d_val = manual_differences(det.autoencoder_, X_val)
    expected = np.sum(((d_val - mu) @ V / s) ** 2, axis=1)
    np.testing.assert_allclose(det.score_samples(X_val), expected, rtol=1e-5)
    assert det.nap_shrinkage_ == 0.0 and det.nap_held_out_ratio_ is None  # the default is the paper's NAP
    # opt-in shrinkage, lambda > 0 on these 300 rows: each variance becomes s^2 + lambda * mean(s^2)
    auto = NAPDetector(nap_shrinkage="auto", **SMALL).fit(X, X_val)  # the same network (same seed)
    lam = auto.nap_shrinkage_
    assert lam > 0 and auto.nap_held_out_ratio_ <= 2.0
    shrunk = np.sum(((d_val - mu) @ V) ** 2 / (s**2 + lam * np.mean(s**2)), axis=1)
    np.testing.assert_allclose(auto.score_samples(X_val), shrunk, rtol=1e-5)
    np.testing.assert_allclose(det.score_samples(X_val, kind="sap"), np.sum(d_val**2, axis=1), rtol=1e-4)
    np.testing.assert_allclose(det.score_samples(X_val, kind="recon"), np.sum(d_val[:, :40] ** 2, axis=1), rtol=1e-4)
    # the authors' variant (divide by the std of each coordinate, mean of squares) is NAP * n / k
    z = (d_val - mu) @ V
    authors = np.mean((z / ((D - mu) @ V).std(axis=0)) ** 2, axis=1)
    np.testing.assert_allclose(authors, expected * len(X) / len(s), rtol=1e-6)


def test_score_kind_setting_and_validation(fitted):
    det, X, X_val = fitted
    sap = NAPDetector(score="sap", **SMALL).fit(X, X_val)
    np.testing.assert_array_equal(sap.score_samples(X_val), sap.score_samples(X_val, kind="sap"))
    with pytest.raises(ModelError):
        det.score_samples(X_val, kind="rapp")
    with pytest.raises(ModelError, match="features"):
        det.score_samples(X_val[:, :30])
    with pytest.raises(ModelError, match="NaN"):
        det.score_samples(np.full((2, 40), np.nan))


def test_few_training_rows_stay_finite():
    X = random_rows(30)  # 30 rows, 141 difference dimensions: rank <= 29
    det = NAPDetector(**SMALL).fit(X, random_rows(10, seed=2))
    scores = det.score_samples(random_rows(20, seed=3))
    assert np.isfinite(scores).all() and len(det.nap_.singular_values) <= 29


def test_truncation_is_opt_in():
    X, X_val = random_rows(300), random_rows(100, seed=1)
    det = NAPDetector(nap_components=20, **SMALL).fit(X, X_val)
    assert len(det.nap_.singular_values) == 20


def test_auto_shrinkage_is_the_papers_nap_where_the_training_rows_suffice():
    rows = random_rows(3300)  # one distribution: 3000 training rows for 141 difference values, 300 held out
    X, X_val = rows[:3000], rows[3000:]
    det = NAPDetector(nap_shrinkage="auto", **SMALL).fit(X, X_val)
    assert det.nap_shrinkage_ == 0.0 and det.nap_held_out_ratio_ <= 2.0
    paper = NAPDetector(nap_shrinkage=0.0, **SMALL).fit(X, X_val)
    np.testing.assert_array_equal(det.score_samples(X_val), paper.score_samples(X_val))


def test_auto_shrinkage_makes_held_out_normal_rows_score_like_training_rows():
    # 60 rows for 141 difference values: the paper's whitening divides by directions the rows cannot measure
    rows = random_rows(260)
    X, X_val = rows[:60], rows[60:]
    paper = NAPDetector(nap_shrinkage=0.0, **SMALL).fit(X, X_val)
    auto = NAPDetector(nap_shrinkage="auto", **SMALL).fit(X, X_val)
    ratio = lambda det: np.median(det.score_samples(X_val)) / np.median(det.score_samples(X))  # noqa: E731
    assert ratio(paper) > HELD_OUT_RATIO  # 3.4
    assert auto.nap_shrinkage_ in SHRINKAGE_GRID and auto.nap_shrinkage_ > 0
    assert ratio(auto) == pytest.approx(auto.nap_held_out_ratio_, rel=1e-4) and ratio(auto) <= HELD_OUT_RATIO
    # the smallest lambda that does it: the grid's previous one does not
    previous = SHRINKAGE_GRID[SHRINKAGE_GRID.index(auto.nap_shrinkage_) - 1]
    assert ratio(NAPDetector(nap_shrinkage=previous, **SMALL).fit(X, X_val)) > HELD_OUT_RATIO
    # an explicit lambda is taken as it is, and a model file keeps it
    fixed = NAPDetector(nap_shrinkage=0.5, **SMALL).fit(X, X_val)
    assert fixed.nap_shrinkage_ == 0.5 and fixed.nap_held_out_ratio_ is None


@pytest.mark.parametrize("value", [-1.0, "big", float("nan"), True])
def test_bad_shrinkage_is_one_line(value):
    with pytest.raises(ModelError, match="nap_shrinkage"):
        NAPDetector(nap_shrinkage=value, **SMALL).fit(random_rows(20))


# -- fitting, thresholds, determinism ----------------------------------------------------
def test_threshold_is_the_validation_quantile(fitted):
    det, X, X_val = fitted
    val_scores = det.score_samples(X_val)
    assert det.threshold_ == pytest.approx(np.quantile(val_scores, 0.9))
    assert det.predict(X_val).mean() == pytest.approx(0.1, abs=0.02)
    assert det.n_features_in_ == 40 and det.n_epochs_ == len(det.val_loss_) == len(det.train_loss_)
    assert det.val_loss_[det.best_epoch_] == min(det.val_loss_)


def test_holdout_split_and_set_threshold():
    det = NAPDetector(threshold_quantile=0.8, **SMALL).fit(random_rows(200))
    assert (det.n_train_, det.n_val_) == (180, 20)
    assert det.threshold_ == pytest.approx(np.quantile(det.validation_scores_, 0.8))
    first = det.threshold_
    det.set_threshold(first * 2, source="test")
    assert [h["value"] for h in det.threshold_history_] == [first, first * 2]
    assert det.predict(random_rows(5)).dtype == np.int8


def test_same_seed_same_scores_other_seed_differs():
    X, X_val = random_rows(200), random_rows(50, seed=1)
    a = NAPDetector(seed=5, **SMALL).fit(X, X_val).score_samples(X_val)
    b = NAPDetector(seed=5, **SMALL).fit(X, X_val).score_samples(X_val)
    c = NAPDetector(seed=6, **SMALL).fit(X, X_val).score_samples(X_val)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_early_stopping_keeps_best_epoch():
    det = NAPDetector(bottleneck=8, max_epochs=50, patience=1, lr=0.5).fit(random_rows(100))
    assert det.n_epochs_ < 50 and det.best_epoch_ == int(np.argmin(det.val_loss_))


def test_bad_settings_and_unfitted():
    with pytest.raises(ModelError):
        NAPDetector(score="x").fit(random_rows(20))
    with pytest.raises(ModelError, match="not fitted"):
        NAPDetector().score_samples(random_rows(2))
    with pytest.raises(ModelError):
        NAPDetector().fit(np.zeros((0, 3)))


# -- persistence -------------------------------------------------------------------
def test_save_load_scores_identical(fitted, tmp_path):
    det, _, X_val = fitted
    path = tmp_path / "det.slipviz"
    det.save(path)
    loaded = NAPDetector.load(path)
    for kind in ("nap", "sap", "recon"):
        np.testing.assert_array_equal(loaded.score_samples(X_val, kind), det.score_samples(X_val, kind))
    assert loaded.threshold_ == det.threshold_ and loaded.get_params() == det.get_params()
    assert (loaded.nap_shrinkage_, loaded.nap_held_out_ratio_) == (det.nap_shrinkage_, det.nap_held_out_ratio_)
    header = read_header(path)
    assert header["format"] == "slipviz-model" and header["format_version"] == 1 and header["class"] == "NAPDetector"
    assert header["training"]["n_train"] == 300 and isinstance(load_model(path, expect=None), NAPDetector)
    assert [p.name for p in tmp_path.iterdir()] == ["det.slipviz"]  # no temp file left
    rows = random_rows(260)
    auto = NAPDetector(nap_shrinkage="auto", **SMALL).fit(rows[:60], rows[60:])
    auto.save(path := tmp_path / "auto.slipviz")
    again = NAPDetector.load(path)
    assert again.nap_shrinkage_ == auto.nap_shrinkage_ > 0 and again.get_params()["nap_shrinkage"] == "auto"
    np.testing.assert_array_equal(again.score_samples(X_val), auto.score_samples(X_val))


def test_bad_model_files_give_one_line(fitted, tmp_path):
    det, _, _ = fitted
    garbage = tmp_path / "garbage.slipviz"
    garbage.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json at all")
    path = tmp_path / "ok.slipviz"
    det.save(path)
    truncated = tmp_path / "truncated.slipviz"
    truncated.write_bytes(path.read_bytes()[:1000])
    # a future format version: rewrite the header only
    from safetensors.numpy import load_file, save_file
    from safetensors import safe_open

    with safe_open(str(path), framework="np") as handle:
        header = json.loads(handle.metadata()["slipviz"])
    header["format_version"] = 99
    future = tmp_path / "future.slipviz"
    save_file(load_file(str(path)), str(future), metadata={"slipviz": json.dumps(header)})
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": np.zeros(3, np.float32)}, str(foreign))
    for bad, pattern in [
        (garbage, "not a readable"), (truncated, "not a readable"), (future, "version 99"),
        (foreign, "without a slipviz header"), (tmp_path / "missing.slipviz", "no such"),
    ]:
        with pytest.raises(ModelError, match=pattern) as info:
            NAPDetector.load(bad)
        assert "\n" not in str(info.value) and isinstance(info.value, SlipvizError)
    with pytest.raises(ModelError, match="not a SlipDetector"):
        SlipDetector.load(path)


# -- pipeline -----------------------------------------------------------------------
def test_slip_detector_four_modalities_round_trip(tmp_path):
    train, val = random_features(120), random_features(40, seed=1)
    model = SlipDetector(bottleneck=16, max_epochs=2).fit(train, val)
    assert model.transform(val).shape == (40, 1728) and model.n_features_in_ == 1728
    scores = model.score_samples(val)
    assert np.isfinite(scores).all() and model.threshold_ == pytest.approx(np.quantile(scores, 0.9))
    path = tmp_path / "slip.slipviz"
    model.save(path)
    loaded = load_model(path)
    assert isinstance(loaded, SlipDetector)
    np.testing.assert_array_equal(loaded.score_samples(val), scores)
    np.testing.assert_array_equal(loaded.predict(val), model.predict(val))


def test_slip_detector_scaling_fitted_on_training_only():
    train, val = random_features(60, ("ft", "mic")), random_features(30, ("ft", "mic"), seed=1)
    val["ft"] = val["ft"] * 10.0  # far outside the training range: clipped, not rescaled
    model = SlipDetector(modalities=("ft", "mic"), **SMALL).fit(train, val)
    np.testing.assert_array_equal(model.scaler_min_["ft"], train["ft"].min(axis=0))
    integrated = model.transform(val)
    assert integrated.shape == (30, 192) and integrated[:, :64].max() <= 1.0 and integrated[:, :64].min() >= 0.0


def test_slip_detector_wrench_mode_and_input_errors():
    feats = random_features(40, ("ft", "mic"), ft_width=6)
    model = SlipDetector(modalities=("ft", "mic"), ft_mode="wrench", **SMALL).fit(feats)
    assert model.n_features_in_ == 384 + 128
    for bad, pattern in [
        ({"ft": feats["ft"]}, "no 'mic'"),
        ({"ft": feats["ft"][:, :1], "mic": feats["mic"]}, "expected \\(n, 6\\)"),
        ({"ft": feats["ft"], "mic": feats["mic"][:5]}, "row counts"),
        ([1, 2], "dict"),
    ]:
        with pytest.raises(ModelError, match=pattern):
            model.score_samples(bad)
    with pytest.raises(ModelError, match="unknown modality"):
        SlipDetector(modalities=("sonar",)).fit(feats)
