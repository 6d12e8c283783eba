"""Model layer: integration network, autoencoder, RaPP NAP scores, detectors and their file format."""

from .detector import NAPDetector
from .errors import ModelError
from .integration import MODALITY_ORDER, PAPER_MODALITIES, IntegrationNetwork
from .contract import MODEL_CLASSES, FrameDetector, load_model
from .io import read_header
from .pipeline import SlipDetector

__all__ = [
    "MODALITY_ORDER",
    "PAPER_MODALITIES",
    "FrameDetector",
    "IntegrationNetwork",
    "MODEL_CLASSES",
    "ModelError",
    "NAPDetector",
    "SlipDetector",
    "load_model",
    "read_header",
]
