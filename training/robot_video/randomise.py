"""Viewpoint and appearance randomisation of the MetaWorld training renders (``metaworld.py``).

Both are drawn per episode from its layout seed and task, each from its own generator, so the episode's
physics (layout, action noise) is the same with or without them.

- **Views**: camera poses around the workspace (azimuth, elevation and distance from the table, and the
  point looked at, jittered over the table and the workspace above it), each fixed for its whole video.
  The range is broader than the evaluation's ``camera="random"`` (``rsp_zoo.envs.metaworld``) and
  drawn from another seed stream: the evaluation's generator is keyed ``[layout_seed, 20]``, this one
  ``[layout_seed, VIEW_STREAM, crc32(task), view]``, so no training pose is ever one the evaluation draws.
- **Appearance**: the direction and intensity of the scene's lights and of the headlight, and a colour
  tint of the table's and the floor's materials (multiplying their textures). Neither is physics.
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ..zoo import CAMERA_TARGET, RobotEnv

VIEW_STREAM = 21  # the evaluation's random camera uses 20 in this place (random_camera_offset)
APPEARANCE_STREAM = 22
VIEW_AZIMUTH = (-np.pi, np.pi)  # radians, 0 on top_cap2's side of the table; the whole circle
VIEW_ELEVATION = (0.25, 1.4)  # radians above the table top
VIEW_DISTANCE = (0.6, 1.6)  # metres from the table body
VIEW_TARGET_JITTER = ((-0.2, 0.2), (-0.2, 0.2), (-0.5, 0.3))  # metres around the table body, per axis
LIGHT_SCALE = (0.4, 1.6)  # intensity factor of each light and of the headlight
LIGHT_DOWN = (0.3, np.pi / 2)  # radians below the horizon a light shines, from any azimuth
TINT = (0.35, 1.0)  # per channel, multiplying the material's colour
TINTED_MATERIALS = ("table_wood", "basic_floor")


def view_camera(view: int) -> str:
    """The scene name of an episode's ``view``-th random camera (also its videos' suffix)."""
    return f"view{view}"


def is_view_video(path: Path) -> bool:
    """Whether ``path`` is a random view's video (``<task>-e<episode>-view<i>.mp4``)."""
    return re.fullmatch(r".+-view\d+", path.stem) is not None


def _task_key(task: str) -> int:
    return zlib.crc32(task.encode())  # stable across processes, unlike hash()


def view_pose(layout_seed: int, task: str, view: int) -> tuple[np.ndarray, np.ndarray]:
    """(position, look-at point), each (3,) relative to the table body, of one training view."""
    rng = np.random.default_rng([layout_seed, VIEW_STREAM, _task_key(task), view])
    azimuth, elevation = rng.uniform(*VIEW_AZIMUTH), rng.uniform(*VIEW_ELEVATION)
    distance = rng.uniform(*VIEW_DISTANCE)
    flat = distance * np.cos(elevation)
    position = np.array([flat * np.sin(azimuth), flat * np.cos(azimuth), distance * np.sin(elevation)])
    target = np.array([rng.uniform(low, high) for low, high in VIEW_TARGET_JITTER])
    return position, target


def aim_views(env: RobotEnv, layout_seed: int, views: int) -> None:
    """Pose the env's cameras ``view0..`` for the episode of ``layout_seed`` (call after reset)."""
    table = env.env.data.body(CAMERA_TARGET).xpos
    for view in range(views):
        position, target = view_pose(layout_seed, env.task, view)
        env.aim_camera(view_camera(view), table + position, table + target)


class Appearance:
    """Randomises the env's lights and table and floor colours per episode, always from the original arrays."""

    def __init__(self, env: RobotEnv) -> None:
        self.env = env
        model = env.env.model
        self._materials = [model.material(name).id for name in TINTED_MATERIALS]
        self._original = {name: array.copy() for name, array in self._arrays().items()}

    def _arrays(self) -> dict[str, Any]:
        model = self.env.env.model
        head = model.vis.headlight
        return {
            "light_dir": model.light_dir,
            "light_diffuse": model.light_diffuse,
            "light_specular": model.light_specular,
            "mat_rgba": model.mat_rgba,
            "headlight_ambient": head.ambient,
            "headlight_diffuse": head.diffuse,
        }

    def restore(self) -> None:
        """The model's own appearance, as built."""
        for name, array in self._arrays().items():
            array[...] = self._original[name]
        self._update_lights()

    def _update_lights(self) -> None:
        import mujoco  # loaded by the env already (after rsp_zoo picked the GL backend)

        # The renderer reads the lights' world directions (data.light_xdir), which only the next step would
        # recompute: without this, an episode's first frame would keep the previous episode's lights.
        mujoco.mj_camlight(self.env.env.model, self.env.env.data)

    def randomise(self, layout_seed: int) -> None:
        """The appearance of the episode of ``layout_seed``: a function of the seed and task alone."""
        self.restore()  # episodes do not compound
        rng = np.random.default_rng([layout_seed, APPEARANCE_STREAM, _task_key(self.env.task)])
        arrays, original = self._arrays(), self._original
        lights = len(original["light_dir"])
        azimuth = rng.uniform(-np.pi, np.pi, size=lights)
        down = rng.uniform(LIGHT_DOWN[0], LIGHT_DOWN[1], size=lights)
        direction = np.stack([np.cos(down) * np.cos(azimuth), np.cos(down) * np.sin(azimuth), -np.sin(down)], 1)
        arrays["light_dir"][...] = direction
        scale = rng.uniform(*LIGHT_SCALE, size=(lights, 1))
        arrays["light_diffuse"][...] = original["light_diffuse"] * scale
        arrays["light_specular"][...] = original["light_specular"] * scale
        head = rng.uniform(*LIGHT_SCALE)
        arrays["headlight_ambient"][...] = original["headlight_ambient"] * head
        arrays["headlight_diffuse"][...] = original["headlight_diffuse"] * head
        for material in self._materials:
            arrays["mat_rgba"][material, :3] = original["mat_rgba"][material, :3] * rng.uniform(*TINT, size=3)
        self._update_lights()
