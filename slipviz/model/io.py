"""One self-describing model file: safetensors tensors + a JSON header in its metadata.

safetensors loads without executing code (no pickle). The header holds the
format name and version, the slipviz version, the class, its parameters and
the training summary; tensors hold every weight and statistic.
"""

from __future__ import annotations

import json
import math
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save as safetensors_bytes

from slipviz import __version__

from .errors import ModelError
from .policy import PolicyError
from slipviz.errors import parse_json_object
from slipviz.atomic import atomic_write_bytes

FORMAT_NAME = "slipviz-model"
FORMAT_VERSION = 1
HEADER_KEY = "slipviz"


def write_model_file(path: Path | str, class_name: str, header: dict[str, Any], tensors: dict[str, np.ndarray]) -> None:
    full_header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "slipviz_version": __version__,
        "class": class_name,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **header,
    }
    arrays = {name: np.ascontiguousarray(value) for name, value in tensors.items()}
    payload = safetensors_bytes(arrays, metadata={HEADER_KEY: json.dumps(full_header, sort_keys=True)})
    atomic_write_bytes(path, payload)


#: where a replaced model file is kept (one generation: an older one is replaced)
PREVIOUS_SUFFIX = ".prev"


def previous_path(path: Path | str) -> Path:
    path = Path(path)
    return path.with_name(path.name + PREVIOUS_SUFFIX)


def check_replace(path: Path | str, force: bool) -> None:
    """ModelError (one line) when `path` already holds a file and `force` is not given; call it before training.

    A model file carries its threshold history and alarm policy, set by hand or tuned since training:
    a new model written over it would drop them unasked.
    """
    path = Path(path)
    if path.is_file() and not force:
        raise ModelError(f"{path}: a model file is already there (with its threshold history); give another -o, "
                         f"or --force to replace it (the old file is kept as {previous_path(path).name})")


def keep_previous(path: Path | str) -> Path | None:
    """Before `path` is replaced: its bytes as `<path>.prev`, written whole (an older .prev is replaced).

    Returns the .prev path, or None when there was no file. The old model and its history stay usable as they
    were: its thresholds are on its own network's scale, so they would mean nothing in the new model's history.
    """
    path = Path(path)
    if not path.is_file():
        return None
    previous = previous_path(path)
    atomic_write_bytes(previous, path.read_bytes())  # the old file stays at `path` until the new one replaces it
    return previous


@contextmanager
def model_file_errors(path: Path | str):
    """Rebuilding a model from a file: whatever its contents make fail becomes one ModelError line naming the file."""
    try:
        yield
    except (PolicyError, ModelError) as exc:
        raise ModelError(f"{path}: {exc}") from None
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError, OverflowError, RecursionError) as exc:
        raise ModelError(f"{path}: model file is incomplete or inconsistent ({exc.__class__.__name__}); retrain it") from None


def _starts_with(path: Path, magic: bytes) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(magic)) == magic
    except OSError:
        return False


def read_model_file(
    path: Path | str, expected_class: str | None = None, with_tensors: bool = True
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(header, tensors) of a slipviz model file; ModelError for anything unusable.

    The header is bounded and type-checked, and (with tensors) every size the
    model would be built from is checked against the tensors the file really
    holds, before anything is allocated from it.
    """
    path = Path(path)
    if path.is_dir():
        raise ModelError(f"{path}: is a folder, not a model file; give the .slipviz file `slipviz train -o` wrote")
    if not path.is_file():
        raise ModelError(f"{path}: no such model file; train one with `slipviz train` or check the path")
    try:
        with safe_open(str(path), framework="np") as handle:
            metadata = handle.metadata() or {}
            raw = metadata.get(HEADER_KEY)
            if raw is None:
                raise ModelError(f"{path}: safetensors file without a slipviz header; it was not written by slipviz")
            try:
                header = parse_json_object(raw)
            except ValueError as exc:
                raise ModelError(f"{path}: the slipviz header is unusable ({exc}); retrain or copy the model again") from None
            _check_header(path, header, expected_class)
            tensors = {name: handle.get_tensor(name) for name in handle.keys()} if with_tensors else {}
    except ModelError:
        raise
    except Exception:  # safetensors raises several types for damaged files
        if path.suffix.lower() == ".npz" and _starts_with(path, b"PK\x03\x04"):  # slipviz's datasets and results
            raise ModelError(f"{path}: is a .npz (a dataset or a result), not a model file; give the .slipviz file "
                             "`slipviz train -o` wrote (commands take the model first: `slipviz score MODEL DATASET`)") from None
        raise ModelError(f"{path}: not a readable model file (damaged or not written by slipviz); retrain or copy "
                         "it again") from None
    if with_tensors:
        check_tensors(path, header, tensors)
    return header, tensors


def _check_header(path: Path, header: dict[str, Any], expected_class: str | None) -> None:
    if header.get("format") != FORMAT_NAME:
        raise ModelError(f"{path}: format {_short(header.get('format'))} is not {FORMAT_NAME!r}; pass a slipviz model file")
    version = header.get("format_version")
    if version != FORMAT_VERSION or type(version) is not int:
        raise ModelError(
            f"{path}: model format version {_short(version)} is not supported (this slipviz reads {FORMAT_VERSION}); "
            "retrain the model with this slipviz version"
        )
    if expected_class is not None and header.get("class") != expected_class:
        raise ModelError(
            f"{path}: holds a {_short(header.get('class'))}, not a {expected_class}; load it with slipviz.model.load_model(path, expect=None)"
        )


def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


#: limits of what a model may claim (the paper's input is 1728 wide; the AE has 5 layers)
MAX_FEATURES = 1_000_000
MAX_LAYERS = 64


def _bad(path: Path, what: str) -> ModelError:
    return ModelError(f"{path}: model file is inconsistent ({what}); retrain it or copy it again")


def _int(path: Path, value: Any, name: str, low: int, high: int) -> int:
    if type(value) is not int or not low <= value <= high:
        raise _bad(path, f"{name} is {_short(value)}, expected an integer in {low}..{high}")
    return value


def _finite(path: Path, value: Any, name: str) -> float:
    if type(value) not in (int, float) or not math.isfinite(value):
        raise _bad(path, f"{name} is {_short(value)}, expected a finite number")
    return float(value)


def _dict(path: Path, value: Any, name: str) -> dict:
    if not isinstance(value, dict):
        raise _bad(path, f"{name} is a {type(value).__name__}, expected an object")
    return value


def check_tensors(path: Path, header: dict[str, Any], tensors: dict[str, np.ndarray]) -> None:
    """Every number a detector is rebuilt from, against the tensors of the file; ModelError when they disagree."""
    for name, value in tensors.items():
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            raise _bad(path, f"tensor {_short(name)} holds NaN or infinite values")
    cls = header.get("class")
    if cls == "SlipDetector":
        _check_slip_detector(path, header, tensors, "")
    elif cls == "NAPDetector":
        _check_nap_detector(path, header, tensors, "")
    elif cls == "LearnedDetector":
        _check_learned_detector(path, header, tensors, "")
    elif cls == "FusedDetector":
        _finite(path, header.get("threshold"), "threshold")
        members = _dict(path, header.get("members"), "members")
        order = header.get("member_order")
        if not isinstance(order, list) or not 1 <= len(order) <= 32 or sorted(map(str, order)) != sorted(members):
            raise _bad(path, f"member_order is {_short(order)}, expected the names of the members")
        calibrators = _dict(path, header.get("calibrators"), "calibrators")
        for name in order:
            member = _dict(path, members[name], f"members.{name}")
            # files before hybrids name no member class: every member was a SlipDetector
            check = _check_learned_detector if member.get("class") == "LearnedDetector" else _check_slip_detector
            check(path, member, tensors, f"member.{name}.")
            calibration = _dict(path, calibrators.get(name), f"calibrators.{_short(name)}")
            held = tensors.get(f"calibrator.{name}.sorted")
            n = _int(path, calibration.get("n"), f"calibrators.{name}.n", 2, 2**40)
            if held is None or held.ndim != 1 or len(held) != n:
                raise _bad(path, f"the calibration scores of member {_short(name)} are missing or not {n} long")


def _check_slip_detector(path: Path, header: dict[str, Any], tensors: dict[str, np.ndarray], prefix: str) -> None:
    _finite(path, header.get("threshold"), "threshold")
    params = _dict(path, header.get("params"), "params")
    modalities = params.get("modalities")
    if not isinstance(modalities, list) or not 1 <= len(modalities) <= 16 or len(set(map(repr, modalities))) != len(modalities) \
            or not all(isinstance(m, str) and len(m) <= 64 for m in modalities):
        raise _bad(path, f"params.modalities is {_short(modalities)}, expected a list of distinct modality names")
    _int(path, params.get("seed", 0), "params.seed", 0, 2**63 - 1)
    shapes = header.get("feature_shapes") or {}
    for key, shape in _dict(path, shapes, "feature_shapes").items():
        if not isinstance(shape, list) or len(shape) > 4 or not all(type(d) is int and 0 < d <= MAX_FEATURES for d in shape):
            raise _bad(path, f"feature_shapes.{_short(key)} is {_short(shape)}")
    n = _int(path, header.get("n_features_in"), "n_features_in", 1, MAX_FEATURES)
    detector = _dict(path, header.get("detector"), "detector")
    if detector.get("n_features_in") != n:
        raise _bad(path, "n_features_in differs between the pipeline and its detector")
    _check_nap_detector(path, detector, tensors, prefix + "detector.")


def _check_learned_detector(path: Path, header: dict[str, Any], tensors: dict[str, np.ndarray], prefix: str) -> None:
    """A LearnedDetector's header against its tree arrays (their structure is checked when the trees are rebuilt)."""
    _finite(path, header.get("threshold"), "threshold")
    params = _dict(path, header.get("params"), "params")
    modalities = params.get("modalities")
    if not isinstance(modalities, list) or not 1 <= len(modalities) <= 16 or not all(isinstance(m, str) for m in modalities):
        raise _bad(path, f"params.modalities is {_short(modalities)}, expected a list of modality names")
    trees = _dict(path, header.get("trees"), "trees")
    _finite(path, trees.get("baseline"), "trees.baseline")
    _int(path, trees.get("depth"), "trees.depth", 0, 64)
    _dict(path, header.get("value_widths"), "value_widths")
    nodes = tensors.get(prefix + "trees.feature")
    if nodes is None or nodes.ndim != 1 or not 1 <= len(nodes) <= 10 * MAX_FEATURES:
        raise _bad(path, "the learned detector's trees are missing")


def _check_nap_detector(path: Path, header: dict[str, Any], tensors: dict[str, np.ndarray], prefix: str) -> None:
    from .autoencoder import choose_widths

    params = _dict(path, header.get("params"), "params")
    n = _int(path, header.get("n_features_in"), "n_features_in", 1, MAX_FEATURES)
    layers = _int(path, params.get("n_layers", 5), "params.n_layers", 1, MAX_LAYERS)
    bottleneck = params.get("bottleneck", 100)
    if bottleneck is not None and bottleneck != "auto" and type(bottleneck) is not float:  # auto / a ratio of the input width
        _int(path, bottleneck, "params.bottleneck", 1, MAX_FEATURES)
    sizes = params.get("hidden_layer_sizes")
    if sizes is not None:
        if not isinstance(sizes, list) or not 1 <= len(sizes) <= MAX_LAYERS:
            raise _bad(path, "params.hidden_layer_sizes is not a list of widths")
        for width in sizes:
            _int(path, width, "params.hidden_layer_sizes", 1, MAX_FEATURES)
    _int(path, params.get("seed", 0), "params.seed", 0, 2**63 - 1)
    _finite(path, params.get("negative_slope", 0.2), "params.negative_slope")
    _finite(path, header.get("threshold"), "threshold")
    if not isinstance(header.get("threshold_history", []), list):
        raise _bad(path, "threshold_history is not a list")
    training = _dict(path, header.get("training"), "training")
    for key in ("train_loss", "val_loss"):
        if not isinstance(training.get(key), list):
            raise _bad(path, f"training.{key} is not a list")
    nap = _dict(path, header.get("nap"), "nap")
    bounds = nap.get("bounds")
    # the autoencoder the header describes, in parameters: the file must hold every one of them
    try:
        widths = choose_widths(n, bottleneck, layers, sizes)
    except (TypeError, ValueError) as exc:
        raise _bad(path, f"params.bottleneck: {exc}") from None
    needed = 2 * sum(a * b for a, b in zip(widths[:-1], widths[1:]))
    held = sum(int(v.size) for k, v in tensors.items() if k.startswith(prefix + "ae."))
    if held < needed:
        raise _bad(path, f"the header describes an autoencoder of {needed} weights over {n} features, the file holds {held}")
    first = tensors.get(prefix + "ae.encoder.0.linear.weight", tensors.get(prefix + "ae.encoder.0.weight"))
    if first is None or first.shape != (widths[1], n):
        raise _bad(path, f"the first layer's weights do not match {n} input features")
    mean = tensors.get(prefix + "nap.mean")
    if mean is None or mean.ndim != 1:
        raise _bad(path, "the NAP statistics are missing")
    if not isinstance(bounds, list) or len(bounds) < 2 or not all(type(b) is int for b in bounds) \
            or bounds[0] != 0 or bounds[-1] > mean.shape[0] or any(b >= c for b, c in zip(bounds, bounds[1:])):
        raise _bad(path, f"nap.bounds {_short(bounds)} do not fit the NAP statistics")
    for key in ("n_samples", "n_dropped"):
        _int(path, nap.get(key), f"nap.{key}", 0, 2**63 - 1)


def read_header(path: Path | str) -> dict[str, Any]:
    """Only the JSON header (cheap: tensors are not read)."""
    return read_model_file(path, with_tensors=False)[0]
