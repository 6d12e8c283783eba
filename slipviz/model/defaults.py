"""The detector's default settings: the one place they are written.

NAPDetector's signature, the training configuration and the CLI's help all
read them from here; this module imports nothing heavy, so the CLI can show
them without loading torch.
"""

from __future__ import annotations

#: NAPDetector parameters and their defaults (the paper's training, widths relative to the input; why: RECIPES below)
NAP_DEFAULTS: dict[str, object] = {
    # None: shrink from the input, min(100, n_features // 8) (autoencoder.auto_bottleneck): 100 for the paper's
    # 1728 inputs as before, 8 / 16 / 24 instead of an expanding 100 for F/T (64), microphone (128), both (192)
    "bottleneck": None,
    "n_layers": 5,
    "hidden_layer_sizes": None,
    "negative_slope": 0.2,
    "lr": 1e-3,
    "batch_size": 7000,
    "max_epochs": 20,
    "patience": 5,
    "score": "nap",
    "threshold_quantile": 0.9,
    "seed": 0,
    "nap_rtol": None,
    "nap_components": None,
    "inference_dtype": "float32",
    "batchnorm_stats": "running",
    "verbose": False,
}

#: The settings a training recipe fixes (NAPDetector parameters).
RECIPE_KEYS = ("bottleneck", "n_layers", "hidden_layer_sizes", "lr", "batch_size", "max_epochs", "patience",
               "batchnorm_stats")

#: Named training recipes (`slipviz train --recipe NAME`; explicit options override them):
#:
#: * "default" = NAP_DEFAULTS: the paper's widths rule made relative to the input (bottleneck None), and the
#:   paper's training (batch 7000 = one or two gradient steps per epoch on
#:   tables of a few thousand rows, 20 epochs): on the authors' real F/T + microphone tables that barely
#:   trained network beats every trained variant measured, per file and per sensor (benchmarks/real_tables.py,
#:   issue 14's report): its NAP is a whitened distance in random nonlinear features of the input, which keeps
#:   the slip (a change of the weight and the sound *along* what normal operation spans), while an autoencoder
#:   trained to reconstruct normal rows reconstructs those too.
#: * "paper": the authors' recipe (REFERENCE.md section 2: widths linear to a bottleneck of 100 whatever the
#:   input, batch 7000, 20 epochs, running BatchNorm statistics); differs from "default" only below 800 inputs.
#: * "rapp": trained as RaPP trains on images (Kim et al. 2020; mini-batches of 256, widths shrinking from the
#:   input to `auto_bottleneck`): for high-dimensional inputs whose novelties lie off what normal data spans
#:   (MNIST's protocol, benchmarks/mnist_rapp.py); it loses on the real slip tables.
RECIPES: dict[str, dict[str, object]] = {
    "default": {k: NAP_DEFAULTS[k] for k in RECIPE_KEYS},
    "paper": {"bottleneck": 100, "n_layers": 5, "hidden_layer_sizes": None, "lr": 1e-3, "batch_size": 7000,
              "max_epochs": 20, "patience": 5, "batchnorm_stats": "running"},
    "rapp": {"bottleneck": None, "n_layers": 5, "hidden_layer_sizes": None, "lr": 1e-3, "batch_size": 256,
             "max_epochs": 20, "patience": 5, "batchnorm_stats": "running"},
}
DEFAULT_RECIPE = "default"
