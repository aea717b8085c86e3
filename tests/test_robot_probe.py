"""The MetaWorld probe: fused inputs by hand, a tiny end-to-end run that is deterministic and resumes."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from _robot import require_robot
from safetensors import safe_open
from safetensors.torch import load_file, save_file

import rsp_zoo
from rsp_zoo.envs import _deps
from rsp_zoo.eval.robot.policy import BCPolicy, fuse_history, fuse_window, policy_input

require_robot()

from rsp_zoo.envs.metaworld import RobotEnv  # noqa: E402
from rsp_zoo.eval.robot.demos import DemoSettings, load_or_record_demos  # noqa: E402
from rsp_zoo.eval.robot.probe import embed_demos, load_cls_features, run_metaworld  # noqa: E402
from rsp_zoo.eval.robot.protocol import PROTOCOLS  # noqa: E402
from rsp_zoo.eval.robot.report import format_summary  # noqa: E402

TINY = replace(
    PROTOCOLS["quick"], name="tiny", size=64, demos=2, horizon=40, episodes=2, epochs=4, eval_epochs=(2, 4), seeds=2
)


def test_fuse_history_by_hand():
    e = torch.tensor([[1.0, 10.0], [2.0, 30.0], [4.0, 60.0], [8.0, 100.0]])
    fused = fuse_history(e)
    # t=0 and t=1 see frame 0 repeated before the episode: [e(t-1)-e(t-2), e(t)-e(t-1), e(t)]
    expected = torch.tensor(
        [
            [0.0, 0.0, 0.0, 0.0, 1.0, 10.0],
            [0.0, 0.0, 1.0, 20.0, 2.0, 30.0],
            [1.0, 20.0, 2.0, 30.0, 4.0, 60.0],
            [2.0, 30.0, 4.0, 40.0, 8.0, 100.0],
        ]
    )
    torch.testing.assert_close(fused, expected)
    # The rollout's sliding window gives the same rows step by step.
    padded = torch.cat([e[:1], e[:1], e])
    for t in range(len(e)):
        torch.testing.assert_close(fuse_window(padded[t : t + 3][None])[0], expected[t])


def test_policy_input_and_shape():
    fused, proprio = torch.zeros(5, 6), torch.arange(20, dtype=torch.float64).view(5, 4)
    x = policy_input(fused, proprio)
    assert x.shape == (5, 10) and x.dtype == torch.float32
    torch.testing.assert_close(x[:, 6:], proprio.float())
    assert BCPolicy(2)(x).shape == (5, 4)


def test_missing_extra_names_the_install(monkeypatch):
    real = _deps.importlib.import_module

    def fail(name):
        if name == "metaworld":
            raise ImportError(f"No module named {name!r}")
        return real(name)

    monkeypatch.setattr(_deps.importlib, "import_module", fail)
    with pytest.raises(ImportError, match=r"pip install 'rsp-zoo\[robot\]'"):
        _deps.require("metaworld")


def test_proprio_is_hand_xyz_and_gripper_by_hand():
    with RobotEnv("drawer-open", size=32) as env:
        env.reset(3)
        for _ in range(5):
            env.step(np.array([0.5, -0.3, 0.2, 1.0]))
        data = env.env.data
        gripper = np.clip(np.linalg.norm(data.body("rightclaw").xpos - data.body("leftclaw").xpos) / 0.1, 0, 1)
        np.testing.assert_allclose(env.proprio[:3], data.body("hand").xpos, atol=1e-6)
        np.testing.assert_allclose(env.proprio[3], gripper, atol=1e-6)
        assert env.render().shape == (32, 32, 3)


def test_demo_inputs_match_a_hand_computation(tmp_path):
    demos = load_or_record_demos(DemoSettings("drawer-open", 0, 64, 12, 1), tmp_path, progress=False)
    runner = load_cls_features("vit_t16_metaworld", baseline=False)["pretrained"]
    data = embed_demos(runner, demos)
    demo = demos[0]
    e = runner(demo.frames)
    t = 5  # x(t) = [e(t-1) - e(t-2), e(t) - e(t-1), e(t), hand xyz, gripper]
    by_hand = torch.cat([e[t - 1] - e[t - 2], e[t] - e[t - 1], e[t], torch.from_numpy(demo.proprio[t])])
    torch.testing.assert_close(data["x"][t], by_hand, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(data["y"], torch.from_numpy(demo.actions))
    assert demo.frames.shape == (12, 64, 64, 3) and demo.frames.dtype == np.uint8


@pytest.mark.slow
def test_tiny_probe_is_deterministic_and_resumes(tmp_path):
    cache = tmp_path / "demos"
    kwargs = dict(tasks=["drawer-open"], protocol=TINY, demo_cache=cache, progress=False, controls=False)
    first = run_metaworld("vit_t16_metaworld", tmp_path / "a", workers=1, **kwargs)
    second = run_metaworld("vit_t16_metaworld", tmp_path / "b", baseline=False, workers=2, **kwargs)
    # Same seeds, same numbers: in this process or in two worker processes (one job per seed).
    assert (first["workers"], second["workers"]) == (1, 2)
    assert first["encoders"]["pretrained"] == second["encoders"]["pretrained"]
    assert first["progress"]["encoders"]["pretrained"] == second["progress"]["encoders"]["pretrained"]
    assert set(first["encoders"]) == {"pretrained", "random-init"}
    task = first["per_task"]["drawer-open"]
    for tag in first["encoders"]:
        stats = task["encoders"][tag]
        assert stats["seeds"] == 2 and stats["episodes"] == 2 * TINY.episodes
        assert stats["ci95"][0] <= stats["mean"] <= stats["ci95"][1]
    run = json.loads((tmp_path / "a" / "runs" / "pretrained" / "drawer-open" / "seed0.json").read_text())
    # The "best" rule (TINY is quick's): every checkpoint on the test layouts, the best reported.
    assert set(run["test_success_by_epoch"]) == {"2", "4"} and run["episodes_run"] == 2 * TINY.episodes
    assert run["test_success"] == run["test_success_by_epoch"][str(run["selected_epoch"])]
    for name in ("summary.json", "summary.md", "results.csv", "paired.png", "rollouts/pretrained_drawer-open.gif"):
        assert (tmp_path / "a" / name).is_file(), name
    assert "random-init" in format_summary(first)
    # A rerun finds every result and trains nothing: the result files are untouched.
    stamps = {p: p.stat().st_mtime_ns for p in (tmp_path / "a" / "runs").rglob("*.json")}
    run_metaworld("vit_t16_metaworld", tmp_path / "a", **kwargs)
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps
    with pytest.raises(ValueError, match="other settings"):
        run_metaworld("vit_t16_metaworld", tmp_path / "a", **{**kwargs, "protocol": replace(TINY, epochs=5)})
    # The twin alone first (while the model trains), then the model: the folder ends as one full run.
    alone = run_metaworld("vit_t16_metaworld", tmp_path / "c", pretrained=False, **kwargs)
    assert set(alone["encoders"]) == {"random-init"}
    assert alone["encoders"]["random-init"] == first["encoders"]["random-init"]
    twin = tmp_path / "c" / "runs" / "random-init" / "drawer-open" / "seed0.json"
    stamp = twin.stat().st_mtime_ns
    assert run_metaworld("vit_t16_metaworld", tmp_path / "c", **kwargs)["encoders"] == first["encoders"]
    assert twin.stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match="nothing to measure"):
        run_metaworld("vit_t16_metaworld", tmp_path / "d", baseline=False, pretrained=False, **kwargs)


@pytest.mark.slow
def test_a_folder_is_not_resumed_with_other_weights_under_the_same_name(tmp_path):
    # A retrained model keeps its name and path: its old results must not be mixed into the new run.
    weights = tmp_path / "model.safetensors"
    shutil.copyfile(Path(rsp_zoo.__file__).parent / "weights" / "vit_t16_metaworld.safetensors", weights)
    one_task = dict(
        tasks=["drawer-open"], protocol=replace(TINY, seeds=1), demo_cache=tmp_path / "demos", controls=False
    )
    run_metaworld(str(weights), tmp_path / "run", progress=False, **one_task)
    with safe_open(weights, "pt") as handle:
        metadata = handle.metadata()
    tensors = load_file(weights)
    tensors["norm.weight"] = tensors["norm.weight"] * 1.5  # "retrained"
    save_file(tensors, weights, metadata=metadata)
    # The random twin depends on the architecture alone: its results still count.
    twin = run_metaworld(str(weights), tmp_path / "run", pretrained=False, progress=False, **one_task)
    assert set(twin["encoders"]) == {"random-init"}
    with pytest.raises(ValueError, match="other weights"):
        run_metaworld(str(weights), tmp_path / "run", progress=False, **one_task)


def test_the_probe_embeds_frames_through_the_gym_wrappers_embedder():
    from rsp_zoo.envs.gym import FrameEmbedder

    runner = load_cls_features("vit_t16_metaworld", baseline=False, engine=("torch", "fp32"))["pretrained"]
    assert isinstance(runner.embedder, FrameEmbedder) and runner.embedder.output == "cls"
    frames = np.random.default_rng(0).integers(0, 256, (3, 128, 128, 3), dtype=np.uint8)
    with torch.inference_mode():
        expected = rsp_zoo.extract_features(runner.model, rsp_zoo.preprocess(runner.model)(frames)).cls
    torch.testing.assert_close(runner(frames), expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(runner.embed_all(frames), runner(frames))
