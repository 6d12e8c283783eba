"""The detector's default settings: the one place they are written.

NAPDetector's signature, the training configuration and the CLI's help all
read them from here; this module imports nothing heavy, so the CLI can show
them without loading torch.
"""

from __future__ import annotations

import math

#: NAPDetector parameters and their defaults (the paper's recipe, REFERENCE.md section 2; why: RECIPES below)
NAP_DEFAULTS: dict[str, object] = {
    # 100 as it is (the paper's), also where it *expands* the input (F/T 64, microphone 100 or fewer features):
    # on the four real tables the shrinking rule (None, autoencoder.auto_bottleneck: 64 -> 8) lost F/T AP on
    # every file and the 1-false-alarm/min detection on three of four (RECIPES below); opt in with bottleneck=None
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
    # 0: the paper's NAP. "auto" (opt-in) shrinks the whitening until held-out normal rows score like training
    # rows (model/nap.py choose_shrinkage): 0 on every real table; on generated trials split by trial it raised
    # standing / moving multimodal .905 / .923 -> .946 / .963 but cut disturbance .800 -> .595 (RECIPES below)
    "nap_shrinkage": 0.0,
    "inference_dtype": "float32",
    "batchnorm_stats": "running",
    "verbose": False,
}

def is_shrinkage(value: object) -> bool:
    """What ``nap_shrinkage`` accepts: "auto", or a finite number >= 0 (not a bool; 0 is the paper's NAP).

    Here, not in nap.py: the CLI checks it before it reads a dataset, without importing torch."""
    if value == "auto":
        return True
    return (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            and value >= 0)


#: The settings a training recipe fixes (NAPDetector parameters).
RECIPE_KEYS = ("bottleneck", "n_layers", "hidden_layer_sizes", "lr", "batch_size", "max_epochs", "patience",
               "batchnorm_stats", "nap_shrinkage")

#: Named training recipes (`slipviz train --recipe NAME`; explicit options override them):
#:
#: * "default" = NAP_DEFAULTS = the paper's training and widths (batch 7000 = one or two gradient steps per
#:   epoch on tables of a few thousand rows, 20 epochs, bottleneck 100, running BatchNorm statistics). On the
#:   authors' real F/T + microphone tables that barely trained network beat every variant measured (issue 14's
#:   report, benchmarks/real_tables.py): batch 256 lost .03-.41 AUROC on every file and sensor set, exact BatchNorm
#:   statistics (the eval network = the trained one) lost up to .23 on F/T + mic, a NAP cut-off did not help.
#:   Its NAP is a whitened distance in random nonlinear features of the input, which keeps the slip (a change
#:   of the weight and the sound that stays within what normal operation spans), while an autoencoder trained
#:   to reconstruct normal rows reconstructs those rows too. Shrinking widths (bottleneck None) were neutral on
#:   AUROC but lost F/T precision, so they are opt-in. The NAP whitening is the paper's (nap_shrinkage 0): with
#:   fewer training rows than difference values its weakest directions are noise (a held-out normal row of the
#:   demo scores 60-900x a training row), and nap_shrinkage="auto" takes the smallest shrinkage under which they
#:   score alike (2x). It chose 0 on all 24 real-table models (4 files x 2 protocols x F/T, mic, F/T+mic), raised
#:   the demo's test AUROC on 4 split seeds (.837 / .569 / .570 / .466 -> .854 / .633 / .787 / .612), and on the
#:   generated book reference set (120 trials, by condition) raised standing and moving (by trial .905 / .923 ->
#:   .946 / .963) but cut disturbance (.800 -> .595; paper protocol .847 -> .793): there a walker fills the
#:   strongest directions, and the slip lies in the weak ones that shrinkage damps. So it stays opt-in.
#: * "paper": the same settings spelled out, kept fixed if the defaults change.
#: * "rapp": trained as RaPP trains on images (Kim et al. 2020; mini-batches of 256, widths shrinking from the
#:   input to `auto_bottleneck`): for high-dimensional inputs whose novelties lie off what normal data spans
#:   (MNIST protocol, benchmarks/mnist_rapp.py: mean NAP AUROC .733 at batch 7000 -> .816, better on every digit); it
#:   loses on the real slip tables. Its 20 epochs are not a cut-off that costs AUROC: on the 5,000-image MNIST
#:   4x the gradient steps (batch 64) gave .806, and 5 to 200 epochs kept every digit measured flat or lower,
#:   while the validation loss kept falling. More data alone is not the fix: on the full 70,000 images it scored
#:   digits 1 / 9 at .437 / .534 (5,000: .521 / .676), while ten layers down to 20 reached .870 there.
RECIPES: dict[str, dict[str, object]] = {
    "default": {k: NAP_DEFAULTS[k] for k in RECIPE_KEYS},
    "paper": {"bottleneck": 100, "n_layers": 5, "hidden_layer_sizes": None, "lr": 1e-3, "batch_size": 7000,
              "max_epochs": 20, "patience": 5, "batchnorm_stats": "running", "nap_shrinkage": 0.0},
    "rapp": {"bottleneck": None, "n_layers": 5, "hidden_layer_sizes": None, "lr": 1e-3, "batch_size": 256,
             "max_epochs": 20, "patience": 5, "batchnorm_stats": "running", "nap_shrinkage": 0.0},
}
DEFAULT_RECIPE = "default"
