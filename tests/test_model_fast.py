"""Fast scoring paths: the single-reduction NAP equals the block-by-block sum; bfloat16 is opt-in."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from slipviz.model import ModelError, NAPDetector, SlipDetector, load_model
from test_model import SMALL, random_features, random_rows


@pytest.fixture(scope="module")
def fitted():
    X, X_val = random_rows(300), random_rows(100, seed=1)
    return NAPDetector(**SMALL).fit(X, X_val), X_val


def test_nap_single_reduction_equals_blockwise_float64_sum(fitted):
    det, X_val = fitted
    scorer = det._scorer
    with torch.inference_mode():
        d, _ = scorer.differences_pre(torch.from_numpy(X_val))
        blockwise = torch.zeros(len(X_val), dtype=torch.float64)
        for a, block, offset in zip(scorer.starts, scorer.blocks, scorer.offsets):
            z = torch.addmm(offset, d[:, a:], block.T, alpha=1.0, beta=-1.0)
            blockwise += z.square().sum(dim=1, dtype=torch.float64)
        fused = scorer.nap(d)
    np.testing.assert_allclose(fused.numpy(), blockwise.numpy(), rtol=1e-12)


def test_batch_one_equals_batch(fitted):
    det, X_val = fitted
    batch = det.score_samples(X_val)
    single = np.array([det.score_samples(X_val[i : i + 1])[0] for i in range(10)])
    np.testing.assert_allclose(single, batch[:10], rtol=1e-5)


def test_bfloat16_is_opt_in_close_and_persisted(fitted, tmp_path):
    det, X_val = fitted
    assert det.inference_dtype == "float32" and det._scorer.dtype == torch.float32
    exact = det.score_samples(X_val)
    det.set_inference_dtype("bfloat16")
    try:
        approx = det.score_samples(X_val)
        assert approx.dtype == np.float64 and np.isfinite(approx).all()
        ranks = lambda s: np.argsort(np.argsort(s))
        assert np.corrcoef(ranks(exact), ranks(approx))[0, 1] > 0.5  # an approximation, not a copy
        path = tmp_path / "bf16.slipviz"
        det.save(path)
        loaded = NAPDetector.load(path)
        assert loaded.inference_dtype == "bfloat16"
        np.testing.assert_array_equal(loaded.score_samples(X_val), approx)
    finally:
        det.set_inference_dtype("float32")
    np.testing.assert_array_equal(det.score_samples(X_val), exact)
    with pytest.raises(ModelError, match="inference_dtype"):
        det.set_inference_dtype("float8")  # float16 is a (weight-only) choice now
    assert det.inference_dtype == "float32"


def test_slip_detector_inference_dtype_round_trip(tmp_path):
    train, val = random_features(80), random_features(20, seed=1)
    model = SlipDetector(bottleneck=16, max_epochs=1).fit(train, val)
    exact = model.score_samples(val)
    model.set_inference_dtype("bfloat16")
    path = tmp_path / "slip.slipviz"
    model.save(path)
    loaded = load_model(path)
    assert loaded.detector_.inference_dtype == "bfloat16"
    loaded.set_inference_dtype("float32")
    np.testing.assert_allclose(loaded.score_samples(val), exact, rtol=1e-6)


def test_paper_width_fast_path_equals_the_formula():
    """1728 integrated inputs (the paper's width): fused float32 scores vs the dense float64 formula."""
    from slipviz.model.nap import default_rtol
    from test_model import manual_differences

    train, val = random_features(160), random_features(12, seed=1)
    model = SlipDetector(bottleneck=16, max_epochs=1).fit(train, val)
    det = model.detector_
    D = manual_differences(det.autoencoder_, model.transform(train)[det_rows(det)])
    mu = D.mean(axis=0)
    _, s, vt = np.linalg.svd(D - mu, full_matrices=False)
    keep = s > s[0] * default_rtol(*D.shape)
    d_val = manual_differences(det.autoencoder_, model.transform(val))
    expected = np.sum(((d_val - mu) @ vt[keep].T / s[keep]) ** 2, axis=1)
    np.testing.assert_allclose(model.score_samples(val), expected, rtol=1e-5)
    single = np.array([model.score_samples({k: v[i : i + 1] for k, v in val.items()})[0] for i in range(4)])
    np.testing.assert_allclose(single, expected[:4], rtol=1e-5)


def det_rows(det: NAPDetector) -> slice:
    """fit(X, X_val) with X_val given trains (and fits NAP) on every row of X."""
    return slice(0, det.n_train_)


def test_parameters_are_declared_once_and_clone_works():
    from sklearn.base import clone

    det = NAPDetector(bottleneck=7, max_epochs=3)
    assert det.get_params()["bottleneck"] == 7 and clone(det).get_params() == det.get_params()
    assert det.set_params(lr=0.01).lr == 0.01
    model = SlipDetector(("ft", "mic"), seed=4, bottleneck=8)
    params = model.get_params()
    assert params["modalities"] == ("ft", "mic") and params["bottleneck"] == 8 and params["batch_size"] == 7000
    copy = clone(model)
    assert copy is not model and copy.get_params() == params
    assert model.set_params(max_epochs=2, modalities=["mic"]).get_params()["max_epochs"] == 2
    with pytest.raises(ModelError, match="unknown parameter"):
        model.set_params(bogus=1)
    with pytest.raises(ModelError, match="unknown parameter"):
        SlipDetector(botleneck=8)
