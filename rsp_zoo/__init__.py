"""rsp_zoo: pre-trained RSP encoders as timm ViTs, their preprocessing, and label propagation."""

from . import hub
from .errors import CheckpointError, ChecksumError, DatasetError, RspZooError, WeightsUnavailableError
from .factory import load
from .features import Features, extract_features
from .preprocess import Preprocess, preprocess
from .registry import list_models, model_info, resolve_name
from .version import __version__

DEFAULT_MODEL = "vit_t16_skvideo"

__all__ = [
    "DEFAULT_MODEL",
    "CheckpointError",
    "ChecksumError",
    "DatasetError",
    "Features",
    "Preprocess",
    "RspZooError",
    "WeightsUnavailableError",
    "__version__",
    "extract_features",
    "hub",
    "list_models",
    "load",
    "model_info",
    "preprocess",
    "resolve_name",
]
