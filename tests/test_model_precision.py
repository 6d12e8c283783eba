"""Opt-in weight-only scoring (float16, int8; float32 accumulation): close to float32, persisted, float32 untouched.

Tolerances, stated per precision (measured with >= 5x margin on this small random
model): NAP / SAP / recon scores within TOLERANCE[p] = (median, worst) relative
error of float32, Spearman rank correlation >= 0.99. What they cost in AUROC on
trained models: benchmarks/bench_detector.py --auroc / --real.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from slipviz.model import ModelError, NAPDetector, SlipDetector
from slipviz.model.autoencoder import fold_batchnorm
from slipviz.model.io import read_model_file, write_model_file
from slipviz.model.nap import scored_difference_matrix
from slipviz.model.weight_only import Float16Linear, Int8Linear, Int8SuffixBlocks
from test_model import SMALL, random_features, random_rows

#: (median, worst) relative score error allowed against float32
TOLERANCE = {"float16": (1e-3, 1e-2), "int8": (0.05, 0.25)}


@pytest.fixture(scope="module")
def fitted():
    X, X_val = random_rows(300), random_rows(120, seed=1)
    return NAPDetector(**SMALL).fit(X, X_val), X_val


def _ranks(v: np.ndarray) -> np.ndarray:
    return np.argsort(np.argsort(v))


@pytest.mark.parametrize("layer_type, bound", [(Int8Linear, 5e-2), (Float16Linear, 2e-3)])
def test_weight_only_layer_matches_its_dequantized_matrix_for_any_width_and_batch(layer_type, bound):
    rng = np.random.default_rng(0)
    # columns spanning 4 orders of magnitude (like folded BatchNorm scales), a zero column, widths not multiples of 16
    for n_out, n_in, batch in ((7, 37, 1), (33, 101, 5), (64, 128, 3)):
        w = rng.normal(size=(n_out, n_in)) * np.logspace(-2, 2, n_in) * 1e3  # beyond float16's range unscaled
        w[:, 3] = 0.0
        layer = layer_type.quantize(w, torch.zeros(n_out))
        x = torch.from_numpy(rng.normal(size=(batch, n_in)).astype(np.float32))
        exact = x.double() @ torch.from_numpy(w).t()
        y = layer(x)
        assert y.dtype == torch.float32 and y.shape == (batch, n_out)
        deq = x.double() @ layer.dequantized().t()
        scale = deq.abs().amax(dim=1, keepdim=True)
        assert ((y.double() - deq).abs() / scale).max() < 5e-2  # int8: 7-bit activations over each row's range
        assert ((deq - exact).abs() / exact.abs().amax(dim=1, keepdim=True)).max() < bound
        # a row does not depend on the batch: exactly for int8; FBGEMM's fp16 kernel blocks 1 row differently from
        # several on some CPUs (seen on an AMD EPYC), so there to float32 rounding (online == offline is checked to a
        # tolerance anyway)
        if layer_type is Int8Linear:
            np.testing.assert_array_equal(layer(x[:1]).numpy(), y[:1].numpy())
        else:
            np.testing.assert_allclose(layer(x[:1]).numpy(), y[:1].numpy(), rtol=1e-5)


def test_int8_rows_do_not_depend_on_their_batch():
    """Each row is mapped onto [0, 1] before FBGEMM picks one input scale per call, so it picks the same one for
    any batch: rows of very different ranges, a constant row and a zero row score alike alone and together."""
    rng = np.random.default_rng(3)
    w = rng.normal(size=(40, 300)) * np.logspace(-1, 1, 300)
    layer = Int8Linear.quantize(w, torch.from_numpy(rng.normal(size=40)).float())
    x = torch.from_numpy(rng.normal(size=(64, 300)).astype(np.float32)) * torch.logspace(-3, 3, 64)[:, None]
    x[5], x[9] = 2.5, 0.0
    together = layer(x)
    alone = torch.cat([layer(x[i : i + 1]) for i in range(len(x))])
    np.testing.assert_array_equal(alone.numpy(), together.numpy())
    np.testing.assert_array_equal(layer(x[7:30]).numpy(), together[7:30].numpy())
    np.testing.assert_allclose(together[9].numpy(), layer.bias.numpy(), rtol=1e-6)  # a zero row: the bias
    # without a column scale a constant row stays constant: c 1 -> c (Q_s 1) + bias, exact up to the weights' rounding
    plain = Int8Linear.quantize(w, layer.bias, column_scale=False)
    deq = x[5:6].double() @ plain.dequantized().t() + plain.bias.double()
    np.testing.assert_allclose(plain(x[5:6]).double().numpy(), deq.numpy(), rtol=1e-5, atol=1e-4)


def test_int8_suffix_blocks_share_one_input_mapping_and_match_their_blocks():
    rng = np.random.default_rng(4)
    width, starts = 90, [0, 30, 60]
    blocks = [rng.normal(size=(30, width - a)) * np.logspace(-2, 2, width - a) for a in starts]
    stored = Int8SuffixBlocks.quantize(blocks, starts)
    c = torch.from_numpy(rng.normal(size=(17, width)).astype(np.float32))
    z = stored(c)
    exact = torch.cat([c[:, a:].double() @ torch.from_numpy(b).t() for a, b in zip(starts, blocks)], dim=1)
    deq = torch.cat([c[:, a:].double() @ b.t() for a, b in zip(starts, stored.dequantized())], dim=1)
    assert z.shape == (17, 90) and z.dtype == torch.float32
    assert ((z.double() - deq).abs() / deq.abs().amax(dim=1, keepdim=True)).max() < 5e-2
    assert ((deq - exact).abs() / exact.abs().amax(dim=1, keepdim=True)).max() < 5e-2
    np.testing.assert_array_equal(torch.cat([stored(c[i : i + 1]) for i in range(17)]).numpy(), z.numpy())
    assert stored.weight_bytes == sum(b.size for b in blocks)


@pytest.mark.parametrize("precision", sorted(TOLERANCE))
def test_weight_only_scores_close_to_float32_and_ranking_kept(fitted, precision):
    det, X_val = fitted
    exact = {k: det.score_samples(X_val, kind=k) for k in ("nap", "sap", "recon")}
    median, worst = TOLERANCE[precision]
    det.set_inference_dtype(precision)
    try:
        for kind, ref in exact.items():
            approx = det.score_samples(X_val, kind=kind)
            rel = np.abs(approx - ref) / ref
            assert approx.dtype == np.float64 and np.median(rel) < median and rel.max() < worst, kind
            assert np.corrcoef(_ranks(ref), _ranks(approx))[0, 1] >= 0.99, kind
        batch = det.score_samples(X_val)
        single = np.array([det.score_samples(X_val[i : i + 1])[0] for i in range(8)])
        # every step before an int8 quantisation is exact per row; only the last float32 GEMM ((R V_m) y,
        # MKL: other kernels for 1 and n rows) rounds differently
        np.testing.assert_allclose(single, batch[:8], rtol=1e-6)
    finally:
        det.set_inference_dtype("float32")
    # switching back rebuilds the exact scorer: bit-identical to before
    np.testing.assert_array_equal(det.score_samples(X_val), exact["nap"])


def test_float32_stays_the_default_and_exact(fitted):
    det, X_val = fitted
    assert NAPDetector().inference_dtype == "float32" and det._scorer.dtype == torch.float32
    assert not det._scorer.weight_only
    with torch.inference_mode():  # the float32 path is the blockwise float32 algebra, untouched by int8
        d, _ = det._scorer.differences_pre(torch.from_numpy(X_val))
        z = torch.cat([torch.addmm(o, d[:, a:], b.T, beta=-1.0)
                       for a, b, o in zip(det._scorer.starts, det._scorer.blocks, det._scorer.offsets)], dim=1)
    np.testing.assert_array_equal(det.score_samples(X_val), z.square().sum(dim=1, dtype=torch.float64).numpy())


@pytest.mark.parametrize("precision", sorted(TOLERANCE))
def test_weight_only_is_saved_and_loaded_with_identical_scores(fitted, tmp_path, precision):
    det, X_val = fitted
    det.set_inference_dtype(precision)
    try:
        scores = det.score_samples(X_val)
        path = tmp_path / f"{precision}.slipviz"
        det.save(path)
    finally:
        det.set_inference_dtype("float32")
    loaded = NAPDetector.load(path)
    assert loaded.inference_dtype == precision and loaded._scorer.weight_only
    np.testing.assert_array_equal(loaded.score_samples(X_val), scores)


def test_slip_detector_float16_round_trip(tmp_path):
    feats, val = random_features(60), random_features(20, seed=1)
    model = SlipDetector(**SMALL, inference_dtype="float16").fit(feats, val)
    assert model.get_params()["inference_dtype"] == "float16"
    scores = model.score_samples(val)
    model.save(tmp_path / "m.slipviz")
    loaded = SlipDetector.load(tmp_path / "m.slipviz")
    assert loaded.detector_.inference_dtype == "float16"
    np.testing.assert_array_equal(loaded.score_samples(val), scores)
    loaded.set_inference_dtype("float32")
    assert loaded.get_params()["inference_dtype"] == "float32"


def test_invalid_precision_is_one_clear_line(fitted, tmp_path):
    det, X_val = fitted
    for bad in ("int4", "fp8"):
        with pytest.raises(ModelError) as info:
            det.set_inference_dtype(bad)
        message = str(info.value)
        assert "\n" not in message and bad in message and all(c in message for c in ("float32", "bfloat16", "float16", "int8"))
    assert det.inference_dtype == "float32"
    with pytest.raises(ModelError, match="inference_dtype"):
        NAPDetector(inference_dtype="int4").fit(random_rows(30))
    # a model file naming a precision this version does not know
    path = tmp_path / "m.slipviz"
    det.save(path)
    header, tensors = read_model_file(path)
    header["params"]["inference_dtype"] = "int4"
    write_model_file(path, "NAPDetector", {k: v for k, v in header.items() if k not in ("format", "format_version", "class")}, tensors)
    with pytest.raises(ModelError, match="int4") as info:
        NAPDetector.load(path)
    assert "\n" not in str(info.value)


def test_float16_without_fbgemm_is_one_clear_line(fitted, monkeypatch):
    det, _ = fitted
    monkeypatch.setattr(Float16Linear, "unsupported", staticmethod(lambda: "float16 needs FBGEMM; use float32"))
    with pytest.raises(ModelError, match="FBGEMM") as info:
        det.set_inference_dtype("float16")
    assert "\n" not in str(info.value) and det.inference_dtype == "float32"


@pytest.mark.parametrize("precision", sorted(TOLERANCE))
def test_fit_at_a_precision_fits_nap_and_threshold_on_its_own_forward_pass(fitted, precision):
    det, X_val = fitted
    X = random_rows(300)
    at = NAPDetector(**SMALL, inference_dtype=precision).fit(X, X_val)
    assert at.nap_precision_ == precision and det.nap_precision_ == "float32"
    # the autoencoder trains in float32 either way; the statistics come from the scorer's differences
    np.testing.assert_array_equal(at.autoencoder_.state_dict()["encoder.0.linear.weight"].numpy(),
                                  det.autoencoder_.state_dict()["encoder.0.linear.weight"].numpy())
    d = scored_difference_matrix(fold_batchnorm(at.autoencoder_), at._scorer.dtype, X)
    np.testing.assert_allclose(at.nap_.mean, d.mean(axis=0, dtype=np.float64), rtol=1e-12)
    assert not np.allclose(at.nap_.mean, det.nap_.mean, rtol=1e-6, atol=0)
    assert at.threshold_ == np.quantile(at.validation_scores_, at.threshold_quantile)
    assert f"({precision})" in at.threshold_history_[-1]["source"]
    # switching a float32 detector and refitting on the same rows is the same detector
    before = list(det.threshold_history_)
    det.set_inference_dtype(precision)
    try:
        det.refit_nap(X, X_val)
        assert det.nap_precision_ == precision and det.threshold_ == at.threshold_
        assert det.threshold_history_[:-1] == before  # the previous thresholds are kept
        np.testing.assert_array_equal(det.score_samples(X_val), at.score_samples(X_val))
    finally:
        det.set_inference_dtype("float32")
        det.refit_nap(X, X_val)
    assert det.nap_precision_ == "float32"


def test_nap_precision_round_trips_and_older_files_read_as_float32(tmp_path):
    X, X_val = random_rows(300), random_rows(120, seed=1)
    det = NAPDetector(**SMALL, inference_dtype="int8").fit(X, X_val)
    det.save(tmp_path / "m.slipviz")
    loaded = NAPDetector.load(tmp_path / "m.slipviz")
    assert loaded.nap_precision_ == "int8" and loaded.inference_dtype == "int8"
    np.testing.assert_array_equal(loaded.score_samples(X_val), det.score_samples(X_val))
    header, tensors = read_model_file(tmp_path / "m.slipviz")
    del header["nap"]["precision"]  # a file written before the field
    write_model_file(tmp_path / "old.slipviz", "NAPDetector",
                     {k: v for k, v in header.items() if k not in ("format", "format_version", "class")}, tensors)
    assert NAPDetector.load(tmp_path / "old.slipviz").nap_precision_ == "float32"
    # an int8 file from before the kernel marker (aten's bfloat16-activation kernel): refused, not mis-scored
    header, tensors = read_model_file(tmp_path / "m.slipviz")
    del header["nap"]["kernel"]
    write_model_file(tmp_path / "int8-old.slipviz", "NAPDetector",
                     {k: v for k, v in header.items() if k not in ("format", "format_version", "class")}, tensors)
    with pytest.raises(ModelError, match="earlier slipviz") as info:
        NAPDetector.load(tmp_path / "int8-old.slipviz")
    message = str(info.value)
    assert "\n" not in message and "int8-old.slipviz" in message and "--precision int8" in message


def test_deflation_takes_most_of_the_int8_whitening_error(fitted):
    det, X_val = fitted
    exact_scorer = det._scorer  # float32, same statistics
    det.set_inference_dtype("int8")
    try:
        scorer = det._scorer
        with torch.inference_mode():
            d, _ = scorer.differences_pre(torch.from_numpy(X_val))  # one d for all three: R's error alone
            exact = exact_scorer.nap(d).numpy()
            deflated = scorer.nap(d).numpy()
            kept = scorer.weight_only_r
            scorer.weight_only_r = dataclasses.replace(kept, rv_t=None)  # the same quantised R, not deflated
            plain = scorer.nap(d).numpy()
            scorer.weight_only_r = kept
        err = lambda v: np.median(np.abs(v - exact) / exact)  # noqa: E731
        assert err(deflated) < 0.5 * err(plain), (err(deflated), err(plain))
    finally:
        det.set_inference_dtype("float32")
