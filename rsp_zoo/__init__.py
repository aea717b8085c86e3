"""rsp_zoo: pre-trained RSP encoders as timm ViTs, their preprocessing, and label propagation.

The public names are loaded on first use (PEP 562), so ``import rsp_zoo`` and the
``rsp-zoo --help`` / ``list`` / ``info`` commands do not pay for importing torch and timm.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .version import __version__

if TYPE_CHECKING:
    from . import weights
    from .errors import CheckpointError, ChecksumError, DatasetError, RspZooError, WeightsUnavailableError
    from .factory import load
    from .features import Features, extract_features
    from .preprocessing import Preprocess, preprocess
    from .registry import list_models, model_info, resolve_name

DEFAULT_MODEL = "vit_t16_metaworld"

# public name -> the submodule that defines it ("" for a submodule itself; the ones that were
# imported eagerly before stay reachable as attributes after a bare `import rsp_zoo`)
_LAZY = {
    "errors": "",
    "factory": "",
    "features": "",
    "registry": "",
    "weights": "",
    "CheckpointError": "errors",
    "ChecksumError": "errors",
    "DatasetError": "errors",
    "RspZooError": "errors",
    "WeightsUnavailableError": "errors",
    "load": "factory",
    "Features": "features",
    "extract_features": "features",
    "Preprocess": "preprocessing",
    "preprocess": "preprocessing",
    "list_models": "registry",
    "model_info": "registry",
    "resolve_name": "registry",
}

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
    "list_models",
    "load",
    "model_info",
    "preprocess",
    "resolve_name",
    "weights",
]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = importlib.import_module(f".{module or name}", __name__)
    if module:
        value = getattr(value, name)
    globals()[name] = value  # later lookups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
