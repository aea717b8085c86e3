"""Random camera views and appearance in the MetaWorld training renders (robot_video: --views, --appearance)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import rsp_zoo.eval.robot  # noqa: F401  (first: it picks MuJoCo's headless EGL before mujoco loads)

pytest.importorskip("metaworld", reason="the robot extra is not installed: pip install 'rsp-zoo[robot]'")

from rsp_zoo.envs.metaworld import CAMERA, CAMERA_TARGET, RobotEnv, all_tasks, random_camera_offset
from rsp_zoo.eval.robot import demos, state_probe
from training.robot_video import metaworld
from training.robot_video.randomise import Appearance, aim_views, view_camera, view_pose

TASK = "reach"


def _job(tmp_path: Path, **overrides) -> metaworld.Job:
    settings = dict(task=TASK, part="train", episodes=1, size=32, frames=4, stride=3, max_noise=0.3)
    return metaworld.Job(out_dir=tmp_path, **{**settings, **overrides})


def _env(views: int) -> RobotEnv:
    return RobotEnv(TASK, size=32, extra_cameras=[view_camera(v) for v in range(views)])


def _recorded(env: RobotEnv, job: metaworld.Job, appearance: Appearance | None = None):
    """The episode's frames per camera and every observation its steps returned."""
    observations = []
    step = env.step

    def recording(action):
        obs, success = step(action)
        observations.append(obs.copy())
        return obs, success

    env.step = recording
    try:
        return metaworld.render_episode(env, job, 0, appearance), np.stack(observations)
    finally:
        del env.step


def test_the_defaults_keep_the_shipped_models_file_names_and_layouts(tmp_path):
    job = _job(tmp_path, episodes=3)
    assert job.views == 0 and not job.appearance
    names = [sorted(p.name for p in metaworld.episode_paths(job, e).values()) for e in range(3)]
    assert names == [
        ["reach-e000-corner.mp4", "reach-e000-top_cap2.mp4"],
        ["reach-e001-corner2.mp4", "reach-e001-top_cap2.mp4"],
        ["reach-e002-corner3.mp4", "reach-e002-top_cap2.mp4"],
    ]
    assert [metaworld.layout_seed(p, 1) for p in ("train", "held_out", "unseen_layouts")] == [
        2_000_001,
        2_000_001,
        2_010_001,
    ]


def test_views_are_extra_videos_that_leave_the_standard_cameras_unchanged(tmp_path):
    plain, viewed = _job(tmp_path), _job(tmp_path, views=2)
    assert [p.name for p in metaworld.episode_paths(viewed, 0).values()][2:] == [
        "reach-e000-view0.mp4",
        "reach-e000-view1.mp4",
    ]
    with _env(0) as env:
        before, obs_before = _recorded(env, plain)
    with _env(2) as env:
        after, obs_after = _recorded(env, viewed)
        again, _ = _recorded(env, viewed)
    np.testing.assert_array_equal(obs_before, obs_after)  # added cameras: the same physics
    for cam in before:  # ... and the same top_cap2 and corner frames
        np.testing.assert_array_equal(np.stack(before[cam]), np.stack(after[cam]))
    for cam in after:  # deterministic from the episode's seed
        np.testing.assert_array_equal(np.stack(after[cam]), np.stack(again[cam]))
    last = {cam: frames[-1].astype(int) for cam, frames in after.items()}
    for a, b in (("view0", "view1"), ("view0", CAMERA), ("view1", CAMERA), ("view0", "corner")):
        assert np.abs(last[a] - last[b]).mean() > 5, (a, b)


def test_a_view_is_aimed_as_asked_and_holds_for_the_episode():
    with _env(1) as env:
        env.reset(metaworld.layout_seed("train", 0))
        aim_views(env, metaworld.layout_seed("train", 0), 1)
        data, cam = env.env.data, env.env.model.camera(view_camera(0)).id
        table = data.body(CAMERA_TARGET).xpos.copy()
        position, target = view_pose(metaworld.layout_seed("train", 0), TASK, 0)
        np.testing.assert_allclose(data.cam_xpos[cam], table + position, atol=1e-9)
        looking = -data.cam_xmat[cam].reshape(3, 3)[:, 2]  # a MuJoCo camera looks along its -z
        np.testing.assert_allclose(looking, (target - position) / np.linalg.norm(target - position), atol=1e-6)
        assert data.cam_xmat[cam].reshape(3, 3)[2, 1] > 0  # its up axis points up: frames are upright
        pose = data.cam_xpos[cam].copy(), data.cam_xmat[cam].copy()
        for _ in range(5):
            env.step(np.ones(4))
        np.testing.assert_array_equal(data.cam_xpos[cam], pose[0])
        np.testing.assert_array_equal(data.cam_xmat[cam], pose[1])
        with pytest.raises(ValueError, match="world-fixed camera"):
            env.aim_camera(CAMERA, position, target)  # top_cap2 tracks the table: not one to aim


def test_training_views_are_never_poses_the_evaluation_draws():
    # Every layout seed the evaluation's random camera can meet (demos, test and validation layouts of 3 seeds,
    # the state read-out, metaworld-davis' first seeds), and the training layouts themselves (validation's overlap).
    train_seeds = [metaworld.layout_seed(part, e) for part in ("train", "unseen_layouts") for e in range(40)]
    eval_seeds = [
        f(s, e) for f in (demos.demo_layout_seed, demos.eval_layout_seed, demos.val_layout_seed)
        for s in range(3) for e in range(25)
    ]  # fmt: skip
    eval_seeds += [state_probe.LAYOUT_SEED_BASE + e for e in range(20)] + list(range(10)) + train_seeds
    evaluation = {tuple(np.round(random_camera_offset(s), 9)) for s in eval_seeds}
    training = {
        tuple(np.round(view_pose(s, task, v)[0], 9)) for s in train_seeds for task in all_tasks() for v in range(4)
    }
    assert len(training) == len(train_seeds) * len(all_tasks()) * 4  # a fresh pose per task, episode and view
    assert not training & evaluation


def test_appearance_changes_the_look_not_the_physics(tmp_path):
    job = _job(tmp_path, appearance=True)
    with _env(0) as env:
        plain, obs_plain = _recorded(env, job)
        model = env.env.model
        original = model.light_dir.copy(), model.mat_rgba.copy(), model.vis.headlight.diffuse.copy()
        appearance = Appearance(env)
        looked, obs_looked = _recorded(env, job, appearance)
        drawn = model.light_dir.copy(), model.mat_rgba.copy(), model.vis.headlight.diffuse.copy()
        appearance.randomise(metaworld.layout_seed("train", 5))  # another episode, then this one again
        again, _ = _recorded(env, job, appearance)
        for a, b in zip(drawn, (model.light_dir, model.mat_rgba, model.vis.headlight.diffuse), strict=True):
            np.testing.assert_array_equal(a, b)  # episodes do not compound
        appearance.restore()
        for a, b in zip(original, (model.light_dir, model.mat_rgba, model.vis.headlight.diffuse), strict=True):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(obs_plain, obs_looked)
    assert not np.array_equal(original[0], drawn[0]) and not np.array_equal(original[1], drawn[1])
    for cam in plain:
        np.testing.assert_array_equal(np.stack(looked[cam]), np.stack(again[cam]))
        assert np.abs(np.stack(plain[cam]).astype(int) - np.stack(looked[cam])).mean() > 0.5, cam  # a mild draw
