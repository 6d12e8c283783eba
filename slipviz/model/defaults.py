"""The detector's default settings: the one place they are written.

NAPDetector's signature, the training configuration and the CLI's help all
read them from here; this module imports nothing heavy, so the CLI can show
them without loading torch.
"""

from __future__ import annotations

#: NAPDetector parameters and their defaults (the paper's recipe: REFERENCE.md section 2)
NAP_DEFAULTS: dict[str, object] = {
    "bottleneck": 100,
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

#: Named training recipes. "default" is NAP_DEFAULTS; "paper" is the authors' recipe (REFERENCE.md section 2:
#: widths 1728-...-100 linear, batch 7000, 20 epochs, running BatchNorm statistics).
RECIPES: dict[str, dict[str, object]] = {
    "default": {k: NAP_DEFAULTS[k] for k in RECIPE_KEYS},
    "paper": {"bottleneck": 100, "n_layers": 5, "hidden_layer_sizes": None, "lr": 1e-3, "batch_size": 7000,
              "max_epochs": 20, "patience": 5, "batchnorm_stats": "running"},
}
DEFAULT_RECIPE = "default"
