"""Model layer: integration network, autoencoder, RaPP NAP scores, detectors and their file format.

Names load on first use (PEP 562), so `slipviz.model.defaults` and the CLI do
not pull torch in before a model is needed.
"""

from __future__ import annotations

import importlib

_WHERE = {
    "FrameDetector": "contract",
    "MODEL_CLASSES": "contract",
    "load_model": "contract",
    "FusedDetector": "fusion",
    "IntegrationNetwork": "integration",
    "LearnedDetector": "learned",
    "Detector": "base",
    "ModelError": "errors",
    "NAPDetector": "detector",
    "SlipDetector": "pipeline",
    "integration_network": "pipeline",
    "read_header": "io",
    "NAP_DEFAULTS": "defaults",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
