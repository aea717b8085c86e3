"""A MetaWorld v3 task seen through CortexBench's ``top_cap2`` camera, rendered fast and headless.

CortexBench (eai-vc, ``cortexbench/mujoco_vc``) films MetaWorld from ``top_cap2``: a camera at
(0, 0.9, 0.6) that tracks the table from across it, facing the robot. MetaWorld v3's scenes lack it, so
it is added to the scene with ``mujoco.MjSpec`` (cameras do not change the physics). Rendering
uses Mesa's software renderer, without multisampling, shadows and reflections, which make a software
frame far dearer: a deviation from CortexBench's (blurrier, shadowed) frames.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np

from rsp_zoo.envs._deps import RENDER_HINT
from rsp_zoo.envs._deps import require as require  # public here: scripts import metaworld through it
from rsp_zoo.errors import RenderingError

# CortexBench's five MetaWorld tasks (paper Sec. 5: robot learning).
TASKS: tuple[str, ...] = ("assembly", "bin-picking", "button-press-topdown", "drawer-open", "hammer")
CAMERA = "top_cap2"
CAMERA_POS = (0.0, 0.9, 0.6)
CAMERA_TARGET = "tablelink"
# ``camera="random"``: a camera added like top_cap2 and aimed at the table, whose position is drawn anew
# from each reset's layout seed, around the workspace (azimuth from across the table, radians; elevation;
# distance to the table body, metres): views the encoder may never have trained on.
RANDOM_CAMERA = "random"
RANDOM_AZIMUTH = (-2.0, 2.0)
RANDOM_ELEVATION = (0.45, 1.2)
RANDOM_DISTANCE = (0.7, 1.2)
PROPRIO_DIM = 4  # hand xyz and gripper opening: the first 4 entries of a MetaWorld observation
ACTION_DIM = 4
MAX_REWARD = 10.0  # MetaWorld v3's shaped rewards (reward_function_version "v2") lie in [0, 10]


def all_tasks() -> list[str]:
    """Every MetaWorld v3 task, named without ``-v3``, sorted."""
    metaworld = require("metaworld")
    return sorted(name.removesuffix("-v3") for name in metaworld.env_dict.ALL_V3_ENVIRONMENTS)


def check_tasks(tasks: Sequence[str]) -> list[str]:
    """The tasks as MetaWorld names them without ``-v3``; an unknown one raises naming the valid ones."""
    known = all_tasks()
    bad = [t for t in tasks if t not in known]
    if bad:
        raise ValueError(f"unknown MetaWorld task(s) {bad}: choose from {', '.join(known)}")
    if not tasks:
        raise ValueError(f"no task given: choose from {', '.join(TASKS)} (CortexBench) or {', '.join(known)}")
    return list(tasks)


def random_camera_offset(seed: int) -> np.ndarray:
    """(3,) the random camera's position relative to the table body for layout ``seed`` (azimuth 0: top_cap2's side)."""
    rng = np.random.default_rng([seed, 20])
    azimuth, elevation = rng.uniform(*RANDOM_AZIMUTH), rng.uniform(*RANDOM_ELEVATION)
    distance = rng.uniform(*RANDOM_DISTANCE)
    flat = distance * np.cos(elevation)
    return np.array([flat * np.sin(azimuth), flat * np.cos(azimuth), distance * np.sin(elevation)])


def check_camera(camera: str) -> str:
    """``camera`` unless it is empty (scene cameras are checked when an env is built)."""
    if not camera.strip():
        raise ValueError(f"empty --camera: name a scene camera (default {CAMERA}) or {RANDOM_CAMERA!r}")
    return camera.strip()


def _size(size: int | tuple[int, int]) -> tuple[int, int]:
    return (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))


def _copy_model_arrays(source: Any, target: Any) -> None:
    """Copy every array of ``source`` (an MjModel) into ``target`` where both have it with one shape."""
    for name in dir(source):
        value = getattr(source, name, None)
        if name.startswith("_") or not isinstance(value, np.ndarray):
            continue
        dest = getattr(target, name, None)
        if isinstance(dest, np.ndarray) and dest.shape == value.shape:
            dest[...] = value


class RobotEnv:
    """One MetaWorld v3 task (goal observable, a new random layout per :meth:`reset`) with a camera.

    Args:
        task: a MetaWorld task without the version, e.g. ``"drawer-open"``.
        size: the RGB frame size, ``S`` or ``(height, width)``.
        camera: a camera of the scene; ``top_cap2`` is added (CortexBench's view); ``"random"`` adds one
            whose pose each :meth:`reset` draws from its seed (:func:`random_camera_offset`).
        fast: no multisampling, shadows or reflections (see the module docstring).
        extra_cameras: names of fixed cameras to add besides ``camera``, posed by :meth:`aim_camera`
            (several views of one simulation; a renderer reads any scene camera via ``env.camera``).
        crop: render only the centre ``crop`` fraction of ``camera``'s field of view (its vertical
            field narrowed so that tan(fovy/2) scales by ``crop``). An S-pixel frame then samples the
            scene at the very pixel centres of the centre S-pixel crop of an S/crop-pixel frame: what a
            resize-then-centre-crop preprocessing reads, rendered without the pixels it throws away.

    After :meth:`step`, :attr:`reward` holds MetaWorld's shaped reward of that step (0 to :data:`MAX_REWARD`).
    """

    def __init__(
        self,
        task: str,
        *,
        size: int | tuple[int, int],
        camera: str = CAMERA,
        fast: bool = True,
        extra_cameras: Sequence[str] = (),
        crop: float = 1.0,
    ) -> None:
        mujoco = require("mujoco")
        metaworld = require("metaworld")
        (self.task,) = check_tasks([task])
        if not 0.0 < crop <= 1.0:
            raise ValueError(f"crop must be in (0, 1], got {crop}")
        self.height, self.width = _size(size)
        self.camera = camera
        env = metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task}-v3-goal-observable"](seed=0)
        spec = mujoco.MjSpec.from_file(env.model_name)
        if camera in (CAMERA, RANDOM_CAMERA):
            cam = spec.worldbody.add_camera()
            cam.name, cam.pos, cam.targetbody = camera, list(CAMERA_POS), CAMERA_TARGET
            cam.mode = mujoco.mjtCamLight.mjCAMLIGHT_TARGETBODY
        for name in extra_cameras:
            spec.worldbody.add_camera().name = name  # fixed in the world frame until aimed
        model = spec.compile()
        if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            cams = [model.camera(i).name for i in range(model.ncam)]
            raise ValueError(f"camera {camera!r} is not in the {task} scene: choose from {cams} or {RANDOM_CAMERA!r}")
        # Same bodies and joints as the env's own model (a camera adds no dof), so its ids stay valid;
        # the env edits its model after loading (mocap weld, body and site positions): carry those over.
        _copy_model_arrays(env.model, model)
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
        half_angle = np.radians(model.cam_fovy[cam_id] / 2)
        model.cam_fovy[cam_id] = np.degrees(2 * np.arctan(crop * np.tan(half_angle)))
        model.opt.timestep = env.model.opt.timestep
        model.vis.global_.offwidth = max(self.width, model.vis.global_.offwidth)
        model.vis.global_.offheight = max(self.height, model.vis.global_.offheight)
        if fast:
            model.vis.quality.offsamples = 0
        env.model, env.data = model, mujoco.MjData(model)
        # A fresh layout from the env's own seeded generator at every reset (CortexBench's setting).
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        self.env = env
        self.max_steps = int(env.max_path_length)
        self._renderers: dict[tuple[int, int, bool], Any] = {}
        self._fast = fast
        self.obs = np.zeros(39)
        self.reward = 0.0

    def _renderer(self, height: int, width: int, segmentation: bool) -> Any:
        key = (height, width, segmentation)
        if key not in self._renderers:
            mujoco = require("mujoco")
            model = self.env.model
            model.vis.global_.offwidth = max(width, model.vis.global_.offwidth)
            model.vis.global_.offheight = max(height, model.vis.global_.offheight)
            try:
                renderer = mujoco.Renderer(model, height, width)
            except Exception as err:  # FatalError, or the GL binding's own ImportError/OSError/AttributeError
                raise RenderingError(
                    f"MuJoCo cannot open an off-screen OpenGL context (MUJOCO_GL={os.environ.get('MUJOCO_GL')}: "
                    f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}); install one: {RENDER_HINT}"
                ) from None
            if self._fast:
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = 0
                renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0
            if segmentation:
                renderer.enable_segmentation_rendering()
            self._renderers[key] = renderer
        return self._renderers[key]

    def reset(self, seed: int) -> np.ndarray:
        """Start an episode on the layout drawn from ``seed``; returns the 39-d observation."""
        self.env.seed(int(seed))
        self.obs, _ = self.env.reset()
        if self.camera == RANDOM_CAMERA:
            mujoco = require("mujoco")
            model, data = self.env.model, self.env.data
            cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, RANDOM_CAMERA)
            model.cam_pos[cam] = data.body(CAMERA_TARGET).xpos + random_camera_offset(int(seed))
            mujoco.mj_kinematics(model, data)  # positions are unchanged; the camera's pose is recomputed
            mujoco.mj_camlight(model, data)
        return self.obs

    def aim_camera(self, name: str, position: Sequence[float], target: Sequence[float]) -> None:
        """Place the world-fixed camera ``name`` at ``position``, looking at ``target`` with the world's z up.

        The pose holds for the episode: every physics step recomputes camera poses from the model's.
        """
        mujoco = require("mujoco")
        model, data = self.env.model, self.env.data
        cam = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam < 0 or model.cam_mode[cam] != mujoco.mjtCamLight.mjCAMLIGHT_FIXED or model.cam_bodyid[cam] != 0:
            raise ValueError(f"{name!r} is not a world-fixed camera of this env: add it with extra_cameras=[{name!r}]")
        position = np.asarray(position, dtype=np.float64)
        forward = np.asarray(target, dtype=np.float64) - position
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        if np.linalg.norm(right) < 1e-6:  # looking straight up or down: any horizontal right will do
            right = np.array([1.0, 0.0, 0.0])
        right /= np.linalg.norm(right)
        # MuJoCo cameras look along -z with y up: the columns of the camera frame are (right, up, -forward).
        frame = np.stack([right, np.cross(-forward, right), -forward], axis=1)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, frame.ravel())
        model.cam_pos[cam], model.cam_quat[cam] = position, quat
        mujoco.mj_camlight(model, data)  # the new pose in data.cam_xpos / cam_xmat, before the next step

    def step(self, action: np.ndarray) -> tuple[np.ndarray, bool]:
        """Apply a 4-d action (clipped to [-1, 1]); returns (observation, success now)."""
        if self.env.curr_path_length >= self.max_steps:
            raise ValueError(f"the episode has reached MetaWorld's {self.max_steps} steps: call reset()")
        self.obs, reward, _, _, info = self.env.step(np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0))
        self.reward = float(reward)
        return self.obs, bool(info["success"])

    @property
    def proprio(self) -> np.ndarray:
        """(4,) float32 hand xyz and gripper opening, the policy's proprioception."""
        return self.obs[:PROPRIO_DIM].astype(np.float32)

    def render(self, size: int | tuple[int, int] | None = None) -> np.ndarray:
        """(H, W, 3) uint8 RGB frame of the camera (default: the env's size)."""
        height, width = _size(size) if size is not None else (self.height, self.width)
        renderer = self._renderer(height, width, segmentation=False)
        renderer.update_scene(self.env.data, camera=self.camera)
        return renderer.render()

    def render_segmentation(self, size: int | tuple[int, int] | None = None) -> np.ndarray:
        """(H, W) int32 geom id of each pixel (-1: background), from the same camera."""
        mujoco = require("mujoco")
        height, width = _size(size) if size is not None else (self.height, self.width)
        renderer = self._renderer(height, width, segmentation=True)
        renderer.update_scene(self.env.data, camera=self.camera)
        seg = renderer.render()
        ids = seg[..., 0].astype(np.int32)
        ids[seg[..., 1] != int(mujoco.mjtObj.mjOBJ_GEOM)] = -1
        return ids

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self.env.close()

    def __enter__(self) -> RobotEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _QuietExpert:
    """A scripted expert without MetaWorld's per-step "Constant(s) may be too high" warning (it clips anyway)."""

    def __init__(self, policy: Any) -> None:
        self._policy = policy

    def get_action(self, obs: np.ndarray) -> np.ndarray:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            return self._policy.get_action(obs)


def scripted_policy(task: str) -> Any:
    """MetaWorld's scripted expert of ``task`` (``get_action(obs) -> (4,)``)."""
    policies = require("metaworld.policies")
    return _QuietExpert(policies.ENV_POLICY_MAP[f"{task}-v3"]())
