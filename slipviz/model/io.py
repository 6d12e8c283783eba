"""One self-describing model file: safetensors tensors + a JSON header in its metadata.

safetensors loads without executing code (no pickle). The header holds the
format name and version, the slipviz version, the class, its parameters and
the training summary; tensors hold every weight and statistic.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save as safetensors_bytes

from slipviz import __version__

from .errors import ModelError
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


def read_model_file(
    path: Path | str, expected_class: str | None = None, with_tensors: bool = True
) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """(header, tensors) of a slipviz model file; ModelError for anything unusable."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: no such model file; train one with `slipviz train` or check the path")
    try:
        with safe_open(str(path), framework="np") as handle:
            metadata = handle.metadata() or {}
            tensors = {name: handle.get_tensor(name) for name in handle.keys()} if with_tensors else {}
    except Exception as exc:  # safetensors raises several types for damaged files
        raise ModelError(f"{path}: not a readable model file ({type(exc).__name__}); retrain or copy it again") from None
    try:
        header = json.loads(metadata[HEADER_KEY])
    except (KeyError, ValueError):
        raise ModelError(f"{path}: safetensors file without a slipviz header; it was not written by slipviz") from None
    if header.get("format") != FORMAT_NAME:
        raise ModelError(f"{path}: format {header.get('format')!r} is not {FORMAT_NAME!r}; pass a slipviz model file")
    version = header.get("format_version")
    if version != FORMAT_VERSION:
        raise ModelError(
            f"{path}: model format version {version} is not supported (this slipviz reads {FORMAT_VERSION}); "
            "retrain the model with this slipviz version"
        )
    if expected_class is not None and header.get("class") != expected_class:
        raise ModelError(
            f"{path}: holds a {header.get('class')}, not a {expected_class}; load it with slipviz.model.load_model(path, expect=None)"
        )
    return header, tensors


def read_header(path: Path | str) -> dict[str, Any]:
    """Only the JSON header (cheap: tensors are not read)."""
    return read_model_file(path, with_tensors=False)[0]
