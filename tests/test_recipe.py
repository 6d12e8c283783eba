"""Width rules, exact BatchNorm statistics and the NAPDetector's exact-BatchNorm training (batchnorm_stats='exact') (small generated arrays)."""

from __future__ import annotations

from slipviz.model.detector import NAPDetector

import numpy as np
import pytest
import torch

from slipviz.model.autoencoder import Autoencoder, auto_bottleneck, choose_widths, layer_widths, recalibrate_batchnorm


def test_widths_shrink_from_the_input_and_keep_the_paper_reachable():
    assert choose_widths(1728) == layer_widths(1728, 100) == [1728, 1402, 1076, 751, 425, 100]
    for n in (3, 13, 64, 128, 192, 784):
        widths = choose_widths(n)
        assert all(a >= b for a, b in zip(widths, widths[1:])) and widths[-1] < n, (n, widths)
    assert auto_bottleneck(64) == 8 and auto_bottleneck(128) == 16
    assert layer_widths(64, 100)[-1] == 100  # an explicit int is taken as it is (expanding: the old default)
    assert choose_widths(200, 0.1)[-1] == 20
    assert choose_widths(50, hidden_layer_sizes=[32, 16]) == [50, 32, 16]
    assert Autoencoder(50, hidden_layer_sizes=[32, 16]).widths == [50, 32, 16]
    with pytest.raises(ValueError):
        choose_widths(50, 1.5)


def test_recalibrated_batchnorm_equals_full_batch_statistics():
    torch.manual_seed(0)
    X = torch.rand(300, 20)
    model = Autoencoder(20, None, seed=0)
    recalibrate_batchnorm(model, X, batch_size=64)
    model.eval()
    with torch.no_grad():
        eval_out = model(X)
    # one full-data batch in train mode keeps the same statistics: exactly for the first layer, and up to
    # the biased variance that train mode normalises by (n / (n - 1), propagated) for the later ones
    full = Autoencoder(20, None, seed=0)
    for m in full.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.momentum = 1.0  # keep exactly this batch's statistics
    full.train()
    with torch.no_grad():
        full(X)
    norms = [(a, b) for a, b in zip(model.modules(), full.modules()) if isinstance(a, torch.nn.BatchNorm1d)]
    np.testing.assert_allclose(norms[0][0].running_mean.numpy(), norms[0][1].running_mean.numpy(), atol=1e-6)
    np.testing.assert_allclose(norms[0][0].running_var.numpy(), norms[0][1].running_var.numpy(), rtol=1e-5)
    for a, b in norms:
        np.testing.assert_allclose(a.running_var.numpy(), b.running_var.numpy(), rtol=0.02)
        assert a.momentum == 0.1
    assert torch.isfinite(eval_out).all()


def test_recipe_detector_trains_where_one_step_per_epoch_does_not():
    rng = np.random.default_rng(0)
    basis = rng.normal(0, 1, (4, 40))
    X = (rng.normal(0, 1, (600, 4)) @ basis + 0.05 * rng.normal(0, 1, (600, 40))).astype(np.float32)
    det = NAPDetector(batchnorm_stats="exact", bottleneck=None, batch_size=64, max_epochs=6, patience=3, seed=0).fit(X[:480], X[480:])
    assert det.best_epoch_ >= 1 and det.val_loss_[det.best_epoch_] < det.val_loss_[0]
    assert det.score_samples(X[:5]).shape == (5,)
