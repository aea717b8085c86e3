"""Skip the robot tests, with the reason, where the robot extra or an off-screen OpenGL is missing.

Rendering is tried once per session in a child process: a machine without a usable OpenGL may crash
the process that tries it, and the result would otherwise vary with which test rendered first."""

from __future__ import annotations

import functools
import subprocess
import sys

import pytest

_PROBE = """
from rsp_zoo.envs.metaworld import require
mujoco = require("mujoco")
model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='1'/></worldbody></mujoco>")
renderer = mujoco.Renderer(model, 8, 8)
renderer.update_scene(mujoco.MjData(model))
renderer.render()
"""


@functools.cache
def rendering_problem() -> str | None:
    """None where MuJoCo renders off-screen here, else why not (the last line of the child's error)."""
    result = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120)
    if result.returncode == 0:
        return None
    lines = (result.stderr or f"exit status {result.returncode}").strip().splitlines()
    return lines[-1] if lines else f"exit status {result.returncode}"


def require_robot() -> None:
    """At a test module's top: skip it without metaworld or without off-screen rendering."""
    pytest.importorskip("metaworld", reason="the robot extra is not installed: pip install 'rsp-zoo[robot]'")
    problem = rendering_problem()
    if problem is not None:
        pytest.skip(f"MuJoCo cannot render off-screen here ({problem})", allow_module_level=True)
