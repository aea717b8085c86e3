"""Render MetaWorld robot-manipulation video for pre-training, the probe's five tasks held out.

    python -m training.robot_video.metaworld OUT_DIR [--episodes 8] [--size 128] [--workers 2] \
        [--views 0] [--appearance]

Writes ``OUT_DIR/train/<task>/<task>-e<episode>-<camera>.mp4`` for every MetaWorld v3 task except
CortexBench's five (``rsp_zoo.envs.metaworld.TASKS``, which the MetaWorld probe and the
metaworld-davis sequences evaluate), ``OUT_DIR/held_out/...`` for those five, and
``OUT_DIR/unseen_layouts/...``: the training tasks again from layouts no training episode used. Only
the model card's frame-prediction measurement reads the last two. Each episode is the task's scripted expert from a
fresh random layout with Gaussian action noise of a per-episode scale (so episodes differ and the arm
also wanders), every ``--stride``-th step, filmed from two cameras: the probe's ``top_cap2`` and one
of MetaWorld's corner views. ``--views N`` films each episode also from N random camera poses, each
fixed for its video (``<task>-e<episode>-view<i>.mp4``), and ``--appearance`` randomises its lights and
table and floor colours, all cameras alike (``training/robot_video/randomise.py``: neither touches the physics,
and the poses come from a seed stream the evaluation's random cameras never use). The videos are
ordinary H.264 files: ``training/pretrain.py --data_path`` reads them as they are. Finished files are
kept, so a cut run resumes; ``--appearance`` changes the standard cameras' videos too, under the same
names: give each setting its own OUT_DIR.
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..preresize import encode_video

# rsp_zoo sets MUJOCO_GL=egl before mujoco loads; metaworld and mujoco load only when a task is rendered.
from ..zoo import CAMERA, TASKS, RobotEnv, all_tasks, scripted_policy
from .randomise import Appearance, aim_views, view_camera

CORNER_CAMERAS = ("corner", "corner2", "corner3")
LAYOUT_SEED_BASE = 2 * 10**6  # disjoint from the probe's demo (0 + ...) and evaluation (10**6 + ...) layouts
UNSEEN_OFFSET = 10_000  # layout seeds of the unseen-layout episodes: beyond every training episode's
FPS = 15


@dataclass(frozen=True)
class Job:
    """One task's episodes, rendered by one worker process."""

    task: str
    part: str  # "train", "held_out" (the probe's tasks) or "unseen_layouts" (training tasks, new layouts)
    episodes: int
    size: int
    frames: int
    stride: int
    max_noise: float
    out_dir: Path
    views: int = 0  # random camera poses per episode, besides top_cap2 and the corner camera
    appearance: bool = False  # random lights and table and floor colours per episode


def layout_seed(part: str, episode: int) -> int:
    """The layout seed of an episode of ``part``; training episodes use [LAYOUT_SEED_BASE, + UNSEEN_OFFSET)."""
    return LAYOUT_SEED_BASE + episode + (UNSEEN_OFFSET if part == "unseen_layouts" else 0)


def episode_paths(job: Job, episode: int) -> dict[str, Path]:
    """The videos of one episode: top_cap2, the episode's corner camera, then its random views."""
    corner = CORNER_CAMERAS[episode % len(CORNER_CAMERAS)]
    folder = job.out_dir / job.part / job.task
    cameras = (CAMERA, corner, *(view_camera(v) for v in range(job.views)))
    return {cam: folder / f"{job.task}-e{episode:03d}-{cam}.mp4" for cam in cameras}


def render_episode(
    env: RobotEnv, job: Job, episode: int, appearance: Appearance | None = None
) -> dict[str, list[np.ndarray]]:
    """Run the noisy expert from the episode's layout; the frames of each camera.

    ``env`` needs the cameras ``view0..`` of ``job.views``; ``appearance`` (built once per env, so
    episodes start from the original scene) is re-drawn for the episode.
    """
    seed = layout_seed(job.part, episode)
    # Episodes need distinct noise streams, tasks need not; the shipped model's data used this key.
    rng = np.random.default_rng([seed, len(job.task)])
    noise = float(rng.uniform(0.0, job.max_noise))
    expert = scripted_policy(job.task)
    obs = env.reset(seed)
    aim_views(env, seed, job.views)
    if appearance is not None:
        appearance.randomise(seed)
    cameras = list(episode_paths(job, episode))
    frames: dict[str, list[np.ndarray]] = {cam: [] for cam in cameras}
    for step in range(job.frames * job.stride):
        if step % job.stride == 0:
            for cam in cameras:
                env.camera = cam
                frame = env.render()
                # MetaWorld's corner cameras look at the table upside down: flip them upright.
                frames[cam].append(np.ascontiguousarray(frame[::-1]) if cam in CORNER_CAMERAS else frame)
        if env.env.curr_path_length >= env.max_steps:
            break
        action = expert.get_action(obs) + rng.normal(0.0, noise, size=4)
        obs, _ = env.step(action)
    return frames


def run_job(job: Job) -> int:
    """Render the missing episodes of one task; returns how many videos were written."""
    written = 0
    with RobotEnv(job.task, size=job.size, extra_cameras=[view_camera(v) for v in range(job.views)]) as env:
        appearance = Appearance(env) if job.appearance else None
        for episode in range(job.episodes):
            paths = episode_paths(job, episode)
            if all(p.is_file() for p in paths.values()):
                continue
            for cam, frames in render_episode(env, job, episode, appearance).items():
                # As the recipe's recorded run rendered them (B-frames, deblocking: no fast-decode tuning).
                encode_video(paths[cam], frames, FPS, job.size, job.size, crf=20, gop=8, fast_decode=False)
                written += 1
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out_dir", type=Path)
    p.add_argument("--episodes", type=int, default=8, help="episodes per training task (2 + --views videos each)")
    p.add_argument("--held_out_episodes", type=int, default=2, help="episodes per held-out (probe) task")
    p.add_argument(
        "--unseen_layouts", type=int, default=1, help="episodes per training task from layouts never trained on"
    )
    p.add_argument("--size", type=int, default=128, help="square frame side in pixels")
    p.add_argument("--frames", type=int, default=125, help="frames per video")
    p.add_argument("--stride", type=int, default=2, help="simulation steps per frame")
    p.add_argument("--max_noise", type=float, default=0.3, help="largest per-episode action-noise std")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="rendering processes")
    p.add_argument("--views", type=int, default=0, help="random camera poses per episode, each its own video")
    p.add_argument("--appearance", action="store_true", help="random lights and table and floor colours per episode")
    args = p.parse_args(argv)
    if args.views < 0:
        p.error(f"--views {args.views} is negative: give 0 (top_cap2 and a corner camera only) or more")
    if args.frames * args.stride > 500:
        p.error(f"--frames x --stride = {args.frames * args.stride} exceeds MetaWorld's 500-step episodes")
    os.environ.setdefault("LP_NUM_THREADS", "1")  # one llvmpipe thread per process renders fastest on few cores
    shared = dict(
        size=args.size,
        frames=args.frames,
        stride=args.stride,
        max_noise=args.max_noise,
        out_dir=args.out_dir,
        views=args.views,
        appearance=args.appearance,
    )
    jobs = [Job(t, "train", args.episodes, **shared) for t in all_tasks() if t not in TASKS]
    jobs += [Job(t, "held_out", args.held_out_episodes, **shared) for t in TASKS]
    jobs += [Job(j.task, "unseen_layouts", args.unseen_layouts, **shared) for j in jobs if j.part == "train"]
    written = 0
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        for count in tqdm(pool.map(run_job, jobs), total=len(jobs), desc="tasks", unit="task"):
            written += count
    print(
        f"{written} videos written under {args.out_dir} (train/ and unseen_layouts/: "
        f"{sum(j.part == 'train' for j in jobs)} tasks; "
        f"held_out/: {', '.join(TASKS)})"
    )
    return written


if __name__ == "__main__":
    main()
