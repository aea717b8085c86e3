"""The robot extra's optional imports: one place that says what to install when they are missing."""

from __future__ import annotations

import importlib
import os
from types import ModuleType

INSTALL_HINT = "pip install 'rsp-zoo[robot]'"


def require(module: str) -> ModuleType:
    """Import ``module`` (metaworld, mujoco) or raise a one-line ImportError naming the extra to install."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # see the package docstring: before mujoco's first import
    # torchvision's C extension segfaults when it loads after Mesa's EGL driver has rendered a frame
    # (timm imports it, e.g. in rsp_zoo.load after a metaworld-davis export): load it first.
    importlib.import_module("torchvision")
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"the MetaWorld probe needs {module!r} ({err}): install it with {INSTALL_HINT}") from None
