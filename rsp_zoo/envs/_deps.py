"""The robot extra's optional imports and MuJoCo's rendering backend: one place for both.

MuJoCo reads ``MUJOCO_GL`` once, when it is first imported, so :func:`use_gl_backend` runs before
every import of it here. A user's own ``MUJOCO_GL`` always wins; otherwise the backend is the one
that renders off-screen on this platform (``mujoco.gl_context`` lists what each platform accepts).
"""

from __future__ import annotations

import ctypes.util
import importlib
import os
import platform
from collections.abc import Callable
from types import ModuleType

from rsp_zoo.errors import RenderingError

INSTALL_HINT = "pip install 'rsp-zoo[robot]'"
# What a machine without an off-screen OpenGL needs, per family: said once, in every message.
RENDER_HINT = (
    "Debian/Ubuntu: apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri; Fedora: dnf install mesa-libEGL "
    "mesa-dri-drivers; Arch: pacman -S mesa; or MUJOCO_GL=osmesa where OSMesa is installed"
)


def gl_backend(system: str | None = None, find_library: Callable[[str], str | None] = ctypes.util.find_library) -> str:
    """The ``MUJOCO_GL`` value that renders without a display on ``system`` (``platform.system()``).

    macOS has its own off-screen context (``cgl``), Windows ``wgl``; Linux uses Mesa's EGL, or
    OSMesa where only that library is installed (the EGL error then names what to install)."""
    system = system or platform.system()
    if system == "Darwin":
        return "cgl"
    if system == "Windows":
        return "wgl"
    if find_library("EGL") is None and find_library("OSMesa") is not None:
        return "osmesa"
    return "egl"


def use_gl_backend() -> str:
    """Set ``MUJOCO_GL`` to :func:`gl_backend` unless the user chose one; returns the value in force."""
    if "MUJOCO_GL" not in os.environ:  # gl_backend may search the library paths: once, not at every require()
        os.environ["MUJOCO_GL"] = gl_backend()
    return os.environ["MUJOCO_GL"]


def require(module: str) -> ModuleType:
    """Import ``module`` (metaworld, mujoco) or raise a one-line ImportError naming the extra to install."""
    use_gl_backend()
    # torchvision's C extension segfaults when it loads after Mesa's EGL driver has rendered a frame
    # (timm imports it, e.g. in rsp_zoo.load after a metaworld-davis export): load it first.
    importlib.import_module("torchvision")
    try:
        return importlib.import_module(module)
    except ImportError as err:
        raise ImportError(f"the MetaWorld probe needs {module!r} ({err}): install it with {INSTALL_HINT}") from None
    except RuntimeError as err:  # mujoco refuses a MUJOCO_GL it does not know at import
        raise RenderingError(f"MuJoCo cannot start ({err}); unset MUJOCO_GL or set one this platform has") from None
