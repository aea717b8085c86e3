"""rsp_zoo: pre-trained RSP encoders as timm ViTs, their preprocessing, and label propagation."""

from .factory import load
from .features import Features, extract_features
from .registry import list_models, model_info

DEFAULT_MODEL = "vit_t16_skvideo"

__all__ = ["DEFAULT_MODEL", "Features", "extract_features", "list_models", "load", "model_info"]
__version__ = "0.1.0"
