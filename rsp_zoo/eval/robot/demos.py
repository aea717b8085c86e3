"""Scripted-policy demonstrations, recorded once and cached on disk by their settings.

A demo is MetaWorld's scripted expert run from a layout drawn from its own seed, filmed from the
probe's camera: ``frames[t]`` is what the robot saw before taking ``actions[t]``, with ``proprio[t]``
its hand position and gripper and ``obs[t]`` the simulator's full observation (the oracle control's
input). Each demo is its own file under a folder named by the settings, written
atomically, so an interrupted recording resumes where it stopped and more demos extend a cache.
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.envs.metaworld import CAMERA, RobotEnv, scripted_policy

# Demo i of seed s uses layout seed s * 100_000 + i; test layouts 10**6 + ..., validation 2 * 10**6 + ...
DEMO_SEED_BASE = 0
EVAL_SEED_BASE = 10**6
VAL_SEED_BASE = 2 * 10**6


@dataclass(frozen=True)
class DemoSettings:
    """What a cached demo depends on (the count only says how many to read or record)."""

    task: str
    seed: int
    size: int
    horizon: int
    count: int
    camera: str = CAMERA
    crop: float = 1.0  # the centre fraction of the camera's field rendered (RobotEnv's crop)

    @property
    def folder_name(self) -> str:
        # "-obs": demos that also store the simulator observation (older caches lack it)
        crop = f"-crop{self.crop:.4f}" if self.crop != 1.0 else ""
        return f"{self.task}-seed{self.seed}-px{self.size}{crop}-h{self.horizon}-{self.camera}-obs"


@dataclass
class Demo:
    frames: np.ndarray  # (T, S, S, 3) uint8
    proprio: np.ndarray  # (T, 4) float32
    actions: np.ndarray  # (T, 4) float32
    success: bool  # MetaWorld's success flag at the last step
    obs: np.ndarray  # (T, 39) float32 MetaWorld observation before actions[t]


def demo_layout_seed(seed: int, index: int) -> int:
    return DEMO_SEED_BASE + seed * 100_000 + index


def eval_layout_seed(seed: int, episode: int) -> int:
    """Evaluation layouts: a stream disjoint from every demo's."""
    return EVAL_SEED_BASE + seed * 100_000 + episode


def val_layout_seed(seed: int, episode: int) -> int:
    """Validation layouts (choosing the checkpoint): disjoint from the demos' and the test layouts."""
    return VAL_SEED_BASE + seed * 100_000 + episode


def record_demo(env: RobotEnv, layout_seed: int, horizon: int) -> Demo:
    """Run the task's scripted expert for ``horizon`` steps from the layout of ``layout_seed``."""
    if horizon > env.max_steps:
        raise ValueError(f"horizon {horizon} exceeds MetaWorld's {env.max_steps}-step episodes: use at most that")
    expert = scripted_policy(env.task)
    obs = env.reset(layout_seed)
    frames, proprio, actions, observed = [], [], [], []
    success = False
    for _ in range(horizon):
        frames.append(env.render())
        proprio.append(env.proprio)
        observed.append(np.asarray(obs, dtype=np.float32))
        action = np.clip(expert.get_action(obs), -1.0, 1.0).astype(np.float32)
        actions.append(action)
        obs, success = env.step(action)
    return Demo(np.stack(frames), np.stack(proprio), np.stack(actions), success, np.stack(observed))


def _save(path: Path, demo: Demo) -> None:
    buffer = io.BytesIO()
    np.savez_compressed(
        buffer,
        frames=demo.frames,
        proprio=demo.proprio,
        actions=demo.actions,
        success=np.array(demo.success),
        obs=demo.obs,
    )
    atomic_write(path, buffer.getvalue())


def _load(path: Path) -> Demo:
    with np.load(path) as data:
        return Demo(data["frames"], data["proprio"], data["actions"], bool(data["success"]), data["obs"])


def load_or_record_demos(
    settings: DemoSettings, cache_dir: str | os.PathLike[str], *, progress: bool = True
) -> list[Demo]:
    """The ``settings.count`` demos of a task, recording the missing ones (with a progress bar).

    Args:
        settings: task, seed, frame size, horizon, count and camera.
        cache_dir: the cache root; demos live in ``cache_dir/<task>-seed<s>-px<size>-h<horizon>-<camera>-obs/``.
        progress: show a tqdm bar while recording.
    """
    folder = Path(cache_dir) / settings.folder_name
    paths = [folder / f"demo_{i:04d}.npz" for i in range(settings.count)]
    missing = [i for i, p in enumerate(paths) if not p.is_file()]
    if missing:
        with RobotEnv(settings.task, size=settings.size, camera=settings.camera, crop=settings.crop) as env:
            bar = tqdm(missing, desc=f"demos {settings.task}", unit="demo", disable=not progress, leave=False)
            for i in bar:
                _save(paths[i], record_demo(env, demo_layout_seed(settings.seed, i), settings.horizon))
    return [_load(p) for p in paths]
