"""Model layer: integration network, autoencoder, RaPP NAP scores, detectors and their file format."""

from .detector import NAPDetector
from .errors import ModelError
from .integration import IntegrationNetwork
from .contract import MODEL_CLASSES, FrameDetector, load_model
from .io import read_header
from .pipeline import SlipDetector, integration_network

__all__ = [
    "FrameDetector",
    "IntegrationNetwork",
    "MODEL_CLASSES",
    "ModelError",
    "NAPDetector",
    "SlipDetector",
    "integration_network",
    "load_model",
    "read_header",
]
