"""Robot video with true masks: scripted MetaWorld rollouts written as DAVIS 2017 sequences.

Each task gives one sequence ``mw-<task>-s<seed>``: every ``stride``-th step of the scripted expert,
filmed from ``top_cap2`` (or ``--camera``) at DAVIS's 480p size (480 x 854), with an indexed-PNG annotation per frame
from MuJoCo's segmentation render of the same camera: id 1 is the gripper (the hand and its
fingers), then one id per task object (each top-level body that is not the robot, the table or a
wall), in the DAVIS palette. Only objects visible in the first frame get an id, since
semi-supervised propagation starts from it. The layout is the official davis2017-evaluation's
(``JPEGImages/480p``, ``Annotations/480p``, ``ImageSets/2017/val.txt``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.envs.metaworld import CAMERA, TASKS, RobotEnv, check_camera, check_tasks, scripted_policy
from rsp_zoo.eval.datasets import write_indexed_png

DEFAULT_FRAMES = 40
DEFAULT_HEIGHT = 480
STRIDE = 4  # expert steps per frame: 40 frames span the first 160 steps, where the grasping happens
SCENE_ROOTS = frozenset({"world", "tablelink", "RetainingWall", "base", "mocap"})
GRIPPER_ROOT = "hand"
MIN_PIXELS = 50  # an object smaller than this in the first frame is not labelled


def sequence_name(task: str, seed: int, camera: str = CAMERA) -> str:
    """``mw-<task>-s<seed>``, with ``-<camera>`` for a camera other than top_cap2."""
    return f"mw-{task}-s{seed}" + ("" if camera == CAMERA else f"-{camera}")


def _subtree(model: object, root: int) -> set[int]:
    bodies = {root}
    for body in range(root + 1, model.nbody):  # MuJoCo orders bodies depth-first: children follow parents
        if int(model.body_parentid[body]) in bodies:
            bodies.add(body)
    return bodies


def object_groups(env: RobotEnv) -> dict[str, np.ndarray]:
    """Named groups of geom ids: ``gripper``, then each task object's top-level body."""
    model = env.env.model
    hand = next(b for b in range(model.nbody) if model.body(b).name == GRIPPER_ROOT)
    gripper = _subtree(model, hand)
    groups: dict[str, set[int]] = {"gripper": gripper}
    for body in range(1, model.nbody):
        root = int(model.body_rootid[body])
        name = model.body(root).name
        if name not in SCENE_ROOTS and body not in gripper:
            groups.setdefault(name, set()).add(body)
    geom_body = np.asarray(model.geom_bodyid)
    return {name: np.flatnonzero(np.isin(geom_body, sorted(bodies))) for name, bodies in groups.items()}


def label_map(geom_ids: np.ndarray, groups: dict[str, np.ndarray], labels: dict[str, int]) -> np.ndarray:
    """(H, W) geom ids (-1: none) -> (H, W) uint8 DAVIS ids (0: background)."""
    out = np.zeros(geom_ids.shape, dtype=np.uint8)
    for name, label in labels.items():
        out[np.isin(geom_ids, groups[name])] = label
    return out


def _write_jpeg(path: Path, frame: np.ndarray) -> None:
    atomic_write(path, lambda handle: Image.fromarray(frame).save(handle, format="JPEG", quality=90))


def export_sequence(
    root: Path,
    task: str,
    *,
    frames: int,
    height: int,
    seed: int,
    stride: int = STRIDE,
    camera: str = CAMERA,
    progress: bool = True,
) -> str:
    """Render one task's sequence into ``root`` (skipped when all its frames and annotations exist)."""
    name = sequence_name(task, seed, camera)
    image_dir, label_dir = root / "JPEGImages" / "480p" / name, root / "Annotations" / "480p" / name
    expected = [f"{i:05d}" for i in range(frames)]
    if all((image_dir / f"{s}.jpg").is_file() and (label_dir / f"{s}.png").is_file() for s in expected):
        return name
    width = int(round(height * 854 / 480)) // 2 * 2  # DAVIS 480p frames are 854 x 480
    expert = scripted_policy(task)
    with RobotEnv(task, size=(height, width), camera=camera) as env:
        obs = env.reset(seed)
        groups = object_groups(env)
        labels: dict[str, int] | None = None
        for index in tqdm(range(frames), desc=name, unit="frame", disable=not progress, leave=False):
            ids = env.render_segmentation()
            if labels is None:  # the objects of the first frame, gripper first
                visible = [g for g in groups if np.isin(ids, groups[g]).sum() >= MIN_PIXELS]
                labels = {g: i + 1 for i, g in enumerate(visible)}
            _write_jpeg(image_dir / f"{index:05d}.jpg", env.render())
            write_indexed_png(label_dir / f"{index:05d}.png", label_map(ids, groups, labels))
            for _ in range(stride):
                obs, _ = env.step(expert.get_action(obs))
    return name


def export_metaworld_davis(
    out: str | os.PathLike[str],
    *,
    tasks: Sequence[str] | None = None,
    frames: int = DEFAULT_FRAMES,
    height: int = DEFAULT_HEIGHT,
    seed: int | Sequence[int] = 0,
    camera: str = CAMERA,
    progress: bool = True,
) -> Path:
    """Write scripted rollouts of ``tasks`` as a DAVIS 2017 dataset at ``out``; returns ``out``.

    Args:
        out: the dataset root (created; finished sequences are kept, so a cut export resumes).
        tasks: MetaWorld tasks (default: CortexBench's five), one sequence each per seed.
        frames: frames per sequence (every ``STRIDE``-th expert step; at most 500 / STRIDE).
        height: frame height, at least 480 so the DAVIS propagation preset applies unchanged.
        seed: the layout seed, or several (with ``"random"``, each also another camera pose).
        camera: a scene camera, or ``"random"``: a pose around the workspace drawn from the seed.
        progress: tqdm progress bars.
    """
    tasks = check_tasks(list(tasks) if tasks else list(TASKS))
    camera = check_camera(camera)
    if height < 480:
        raise ValueError(f"--height {height} is below DAVIS's 480 px: use 480 or more so the DAVIS preset applies")
    if not 2 <= frames <= 500 // STRIDE:
        raise ValueError(f"--frames {frames} out of range: use 2..{500 // STRIDE} (MetaWorld episodes are 500 steps)")
    seeds = [int(s) for s in np.atleast_1d(seed)]
    if not seeds:
        raise ValueError("no seed given: pass a layout seed (e.g. 0) or several")
    root = Path(out)
    runs = [(t, s) for s in seeds for t in tasks]
    names = [
        export_sequence(root, t, frames=frames, height=height, seed=s, camera=camera, progress=progress)
        for t, s in tqdm(runs, desc="sequences", unit="seq", disable=not progress)
    ]
    # Written last: a listed sequence is a complete one.
    atomic_write(root / "ImageSets" / "2017" / "val.txt", "".join(f"{n}\n" for n in names))
    return root
