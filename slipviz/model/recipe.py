"""NAPDetector with the training recipe of issue 14 (a proposal to fold into NAPDetector).

Differences from NAPDetector's training loop, nothing else:

* before every validation loss, and so in the kept state, each BatchNorm's
  running statistics are the exact averages over the training rows
  (`autoencoder.recalibrate_batchnorm`): the validated / saved network is the
  trained one, whatever the number of steps per epoch;
* the kept epoch is the best *validation* loss of that exact network.

Use ``bottleneck=None`` (widths that shrink from the input) and a batch size
that gives tens of steps per epoch (256) with it. The saved file is an
model file of class RecipeDetector (`RecipeDetector.load`); the tensors and header are NAPDetector's.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import torch

from .autoencoder import Autoencoder, recalibrate_batchnorm
from .detector import NAPDetector, _mean_loss


class RecipeDetector(NAPDetector):
    def _train(self, model: Autoencoder, X: np.ndarray, X_val: np.ndarray, rng: np.random.Generator) -> None:
        optimizer = torch.optim.Adam(model.parameters(), lr=self.lr)
        train = torch.from_numpy(X)
        val = torch.from_numpy(X_val)
        n_batches = math.ceil(len(X) / min(self.batch_size, len(X)))
        recalibrate_batchnorm(model, train)
        best_loss, best_state, waited = _mean_loss(model, val), copy.deepcopy(model.state_dict()), 0
        self.train_loss_, self.val_loss_, self.best_epoch_ = [], [], -1  # -1: the initial network was best
        for epoch in range(self.max_epochs):
            model.train()
            total, seen = 0.0, 0
            for index in np.array_split(rng.permutation(len(X)), n_batches):
                batch = train[torch.from_numpy(index)]
                loss = (model(batch) - batch).square().sum()
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
                total += float(loss.detach())
                seen += len(index)
            self.train_loss_.append(total / seen)
            recalibrate_batchnorm(model, train)
            val_loss = _mean_loss(model, val)
            self.val_loss_.append(val_loss)
            if val_loss < best_loss:
                best_loss, best_state, waited, self.best_epoch_ = val_loss, copy.deepcopy(model.state_dict()), 0, epoch
            else:
                waited += 1
                if waited >= self.patience:
                    break
        self.n_epochs_ = len(self.train_loss_)
        model.load_state_dict(best_state)
