"""rsp_zoo: pre-trained RSP encoders as timm ViTs, their preprocessing, and label propagation.

The package is cut by concern (``docs/architecture.md``): ``hub`` (registry, weights, the
factory), ``data`` (preprocessing, features, video and LeRobot readers), ``runtime`` (inference
engines, calibration, ONNX), ``embed`` (the embedding job), ``envs`` (Gymnasium wrappers, the
MetaWorld environment), ``eval`` (label propagation, the robot probe) and ``cli``. Modules whose
names start with ``_`` are internal; each subpackage's ``__init__`` lists its public names.

Public names are loaded on first use (PEP 562), so ``import rsp_zoo`` and the
``rsp-zoo --help`` / ``list`` / ``info`` commands do not pay for importing torch and timm.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"  # the single source: pyproject.toml and the Hub's user agent read it

if TYPE_CHECKING:
    from rsp_zoo.data import Features, Preprocess, extract_features, preprocess
    from rsp_zoo.errors import CheckpointError, ChecksumError, DatasetError, RspZooError, WeightsUnavailableError
    from rsp_zoo.hub import list_models, load, model_info, resolve_name

DEFAULT_MODEL = "vit_t16_metaworld"


def lazy_exports(package: str, table: Mapping[str, str]) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """``__getattr__`` and ``__dir__`` for a package whose public names live in submodules.

    ``table`` maps a public name to the submodule (relative to ``package``) that defines it, or to
    ``""`` for a submodule exported as itself. Nothing is imported until a name is first read."""
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str) -> Any:
        module = table.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = importlib.import_module(f".{module or name}", package)
        if module:
            value = getattr(value, name)
        namespace[name] = value  # later lookups skip __getattr__
        return value

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(table))

    return __getattr__, __dir__


_EXPORTS = {
    "cli": "",
    "data": "",
    "embed": "",
    "envs": "",
    "errors": "",
    "eval": "",
    "hub": "",
    "runtime": "",
    "CheckpointError": "errors",
    "ChecksumError": "errors",
    "DatasetError": "errors",
    "RspZooError": "errors",
    "WeightsUnavailableError": "errors",
    "load": "hub",
    "list_models": "hub",
    "model_info": "hub",
    "resolve_name": "hub",
    "Features": "data",
    "extract_features": "data",
    "Preprocess": "data",
    "preprocess": "data",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)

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
