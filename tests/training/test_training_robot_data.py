"""The default model's training data: MetaWorld rollouts rendered as ordinary videos, probe tasks held out."""

from __future__ import annotations

import numpy as np
import pytest

import rsp_zoo.eval.robot  # noqa: F401  (first: it picks MuJoCo's headless EGL before mujoco loads)

pytest.importorskip("metaworld", reason="the robot extra is not installed: pip install 'rsp-zoo[robot]'")

from rsp_zoo.data._video import probe, read_frames
from rsp_zoo.envs.metaworld import TASKS
from training.data import build_index
from training.robot_video import metaworld


def _job(tmp_path, **overrides):
    settings = dict(task="reach", part="train", episodes=2, size=32, frames=6, stride=2, max_noise=0.3)
    settings.update(overrides)
    return metaworld.Job(out_dir=tmp_path, **settings)


def test_episodes_become_videos_the_trainer_indexes(tmp_path):
    job = _job(tmp_path)
    assert metaworld.run_job(job) == 4  # 2 episodes x (top_cap2 + a corner camera)
    index = build_index(tmp_path / "train")
    assert len(index["videos"]) == 4
    assert all(v["num_frames"] == 6 and (v["width"], v["height"]) == (32, 32) for v in index["videos"])
    # Episodes differ (layout and noise), so do the two cameras of one episode.
    e0, e1 = (metaworld.episode_paths(job, e) for e in (0, 1))
    top0, top1 = read_frames(e0["top_cap2"], [5]), read_frames(e1["top_cap2"], [5])
    corner0 = read_frames(next(p for c, p in e0.items() if c != "top_cap2"), [5])
    assert np.abs(top0.astype(int) - top1).mean() > 1
    assert np.abs(top0.astype(int) - corner0).mean() > 5
    # The arm moves within an episode.
    first_last = read_frames(e0["top_cap2"], [0, 5]).astype(int)
    assert np.abs(first_last[0] - first_last[1]).mean() > 0.5


def test_finished_videos_are_kept_and_a_cut_episode_is_redone(tmp_path):
    job = _job(tmp_path, episodes=1)
    metaworld.run_job(job)
    paths = metaworld.episode_paths(job, 0)
    kept = next(iter(paths.values()))
    mtime = kept.stat().st_mtime_ns
    assert metaworld.run_job(job) == 0 and kept.stat().st_mtime_ns == mtime
    for path in paths.values():  # a run cut between the episode's two files
        path.unlink()
        break
    assert metaworld.run_job(job) == 2
    assert all(probe(p).num_frames == 6 for p in paths.values())
    assert not list(tmp_path.rglob("*.tmp.mp4"))


def test_the_probe_tasks_are_held_out_of_training(tmp_path, monkeypatch):
    jobs = []
    monkeypatch.setattr(metaworld, "ProcessPoolExecutor", _Inline)
    monkeypatch.setattr(metaworld, "run_job", lambda job: jobs.append(job) or 0)
    metaworld.main([str(tmp_path), "--episodes", "1", "--workers", "1"])
    train = {j.task for j in jobs if j.part == "train"}
    held_out = {j.task for j in jobs if j.part == "held_out"}
    unseen = {j.task for j in jobs if j.part == "unseen_layouts"}
    assert held_out == set(TASKS) and not train & set(TASKS) and len(train) == 45
    assert unseen == train  # the training tasks again, from other layouts (next test)
    assert all(j.views == 0 and not j.appearance for j in jobs)  # the shipped model's data by default


def test_the_views_flags_reach_every_job(tmp_path, monkeypatch):
    jobs = []
    monkeypatch.setattr(metaworld, "ProcessPoolExecutor", _Inline)
    monkeypatch.setattr(metaworld, "run_job", lambda job: jobs.append(job) or 0)
    metaworld.main([str(tmp_path), "--episodes", "1", "--workers", "1", "--views", "3", "--appearance"])
    assert {(j.views, j.appearance) for j in jobs} == {(3, True)}
    assert {j.part for j in jobs} == {"train", "held_out", "unseen_layouts"}
    with pytest.raises(SystemExit):
        metaworld.main([str(tmp_path), "--views", "-1"])


def test_unseen_layouts_are_not_training_layouts(tmp_path):
    train, unseen = _job(tmp_path, episodes=1), _job(tmp_path, part="unseen_layouts", episodes=1)
    metaworld.run_job(train)
    metaworld.run_job(unseen)
    seen = read_frames(metaworld.episode_paths(train, 0)["top_cap2"], [0]).astype(int)
    new = read_frames(metaworld.episode_paths(unseen, 0)["top_cap2"], [0]).astype(int)
    assert metaworld.episode_paths(unseen, 0)["top_cap2"].parent.parent.name == "unseen_layouts"
    assert np.abs(seen - new).mean() > 0.5  # another goal position on the table


def test_an_episode_longer_than_metaworld_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        metaworld.main([str(tmp_path), "--frames", "300", "--stride", "2"])


class _Inline:
    """A stand-in pool that maps in this process."""

    def __init__(self, max_workers: int) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def map(self, fn, items):
        return map(fn, items)
