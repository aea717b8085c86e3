"""The probe's episodes: stopping at the first success changes no outcome, the progress score, frames rendered at the
encoder's input size, and the projection printed before a run."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from _robot import require_robot
from torch import nn

import rsp_zoo
import rsp_zoo.eval.robot  # noqa: F401  (first: it picks MuJoCo's headless EGL before mujoco loads)
from rsp_zoo.eval.robot import plan, stats
from rsp_zoo.eval.robot.protocol import PROTOCOLS, train_steps

require_robot()

from rsp_zoo.envs.metaworld import MAX_REWARD, RobotEnv, scripted_policy  # noqa: E402
from rsp_zoo.eval.robot.demos import eval_layout_seed  # noqa: E402
from rsp_zoo.eval.robot.probe import rollout  # noqa: E402
from rsp_zoo.eval.robot.sources import ProprioOnly, frame_settings, load_cls_features  # noqa: E402

OBS = 39


class _EncoderAndState:
    """The real encoder's [CLS] of the rendered frames beside the simulator's observation (for the expert)."""

    needs_frames = True
    tensors_sha256 = "test"

    def __init__(self) -> None:
        self.encoder = load_cls_features("vit_t16_metaworld", baseline=False)["pretrained"]

    def features(self, frames: np.ndarray | None, obs: np.ndarray) -> torch.Tensor:
        return torch.cat([self.encoder(frames), torch.from_numpy(np.asarray(obs, dtype=np.float32))], 1)


class _NoisyExpert(nn.Module):
    """MetaWorld's scripted expert on the observation in e(t), plus a small random linear map of the whole input:
    it succeeds on some layouts, and its actions go through a matrix product of the batch as a BC policy's do."""

    def __init__(self, task: str, in_dim: int) -> None:
        super().__init__()
        self.expert = scripted_policy(task)
        torch.manual_seed(0)
        self.noise = nn.Linear(in_dim, 4)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        obs = x[:, -4 - OBS : -4].double().numpy()  # e(t)'s observation part; then the proprioception
        expert = torch.tensor(np.stack([self.expert.get_action(o) for o in obs]), dtype=torch.float32)
        return expert + 0.3 * torch.tanh(self.noise(x))


def _envs(count: int, task: str = "drawer-open") -> list[RobotEnv]:
    return [RobotEnv(task, size=64) for _ in range(count)]


@pytest.fixture(autouse=True)
def _one_torch_thread():
    """As the probe runs (run_metaworld): one torch thread beside the renderer."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_stopping_at_the_first_success_leaves_every_episode_unchanged():
    source = _EncoderAndState()
    policy = _NoisyExpert("hammer", 3 * (192 + OBS) + 4)
    layouts = [eval_layout_seed(0, e) for e in range(3)]
    envs = _envs(2, "hammer")  # 3 episodes on 2 slots: a freed slot takes the next layout while the other runs on
    try:
        first = rollout(source, policy, envs, layouts, horizon=120)
        # The horizon of the earliest success: the episodes that need longer fail, the others stop early.
        horizon = int(first.steps.min())
        stopped = rollout(source, policy, envs, layouts, horizon=horizon, early_stop=True)
        full = rollout(source, policy, envs, layouts, horizon=horizon, early_stop=False)
    finally:
        for env in envs:
            env.close()
    assert first.success.all() and first.steps.max() > horizon, "the fixture should succeed at different steps"
    np.testing.assert_array_equal(stopped.success, first.steps == horizon)
    np.testing.assert_array_equal(stopped.success, full.success)
    # A failed episode's progress is its best reward: equal to the last bit, so its trajectory was too.
    np.testing.assert_array_equal(stopped.progress, full.progress)
    assert (full.steps == horizon).all() and (stopped.steps == horizon).all()


def test_progress_is_one_on_success_else_the_best_reward_over_the_maximum():
    # A policy that always pushes the hand the same way: no success, rewards by hand from a twin env.
    class Push(nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.tensor([[0.4, 0.6, -0.2, 1.0]]).expand(len(x), -1)

    envs, twin = _envs(1, "hammer"), RobotEnv("hammer", size=32)
    try:
        episodes = rollout(ProprioOnly(), Push(), envs, [7], horizon=20)
        twin.reset(7)
        rewards = [twin.step(np.array([0.4, 0.6, -0.2, 1.0])) and twin.reward for _ in range(20)]
    finally:
        envs[0].close()
        twin.close()
    assert not episodes.success[0] and episodes.steps[0] == 20
    assert episodes.progress[0] == pytest.approx(max(rewards) / MAX_REWARD, abs=1e-12)
    assert 0.0 < episodes.progress[0] < 1.0


def test_a_frame_rendered_at_the_input_size_is_the_centre_crop_of_the_resize_size():
    model = rsp_zoo.load("vit_t16_metaworld")
    (size, crop), (resize, whole) = frame_settings("input", None, model), frame_settings("resize", None, model)
    assert (size, resize, whole) == (112, 128, 1.0) and crop == pytest.approx(112 / 128)
    with RobotEnv("hammer", size=resize) as big, RobotEnv("hammer", size=size, crop=crop) as small:
        big.reset(3), small.reset(3)
        margin = (resize - size) // 2
        cropped, direct = big.render()[margin : margin + size, margin : margin + size], small.render()
    # The same pixel centres: only a few edge pixels of the rasteriser differ.
    assert direct.shape == cropped.shape and np.mean(np.all(direct == cropped, axis=-1)) > 0.999
    with pytest.raises(ValueError, match="crop must be in"):
        RobotEnv("hammer", size=32, crop=1.5)


def test_frames_at_the_input_size_are_only_normalised():
    runner = load_cls_features("vit_t16_metaworld", baseline=False, resize=False)["pretrained"]
    frames = np.random.default_rng(0).integers(0, 256, (2, 112, 112, 3), dtype=np.uint8)
    x = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255
    mean, std = (
        torch.tensor(v)[:, None, None]
        for v in (runner.model.pretrained_cfg["mean"], runner.model.pretrained_cfg["std"])
    )
    with torch.inference_mode():
        expected = rsp_zoo.extract_features(runner.model, (x - mean) / std).cls
    torch.testing.assert_close(runner(frames), expected, atol=1e-5, rtol=0)


COSTS = plan.Costs(
    image_step=0.01,
    control_step=0.001,
    train_step_image=0.008,
    train_step_control=0.004,
    demo_step=0.007,
    embed_frame=0.005,
    steps_fraction=1.0,
    source="by hand",
)
COLUMNS = dict(tasks=["a", "b", "c", "d", "e"], image_columns=2, control_columns=2)


def test_the_projection_counts_the_protocols_work_by_hand():
    protocol = replace(PROTOCOLS["default"], size=112, seeds=2, episodes=4)
    steps = protocol.epochs * 25  # 25 x 250 demo steps in minibatches of 256: 24 full, one of 106
    assert train_steps(protocol) == steps
    val = protocol.val_episodes * 2  # 2 validation episodes at each of 2 checkpoints
    per_column = {"image": steps * 0.008 + val * 250 * 0.01, "control": steps * 0.004 + val * 250 * 0.001}
    seed_fixed = 5 * 2 * (per_column["image"] + per_column["control"])
    per_episode = 5 * 2 * 250 * (0.01 + 0.001)
    once = 5 * 25 * 250 * (0.007 + 2 * 0.005)
    got = plan.project(protocol, COSTS, workers=2, variance=(500.0, 12_250.0), variance_source="x", **COLUMNS)
    assert got["cpu_s"] == round(2 * (seed_fixed + 4 * per_episode) + once)
    assert got["half_width"] == pytest.approx(stats.Z95 * np.sqrt(500 / 2 + 12_250 / 8) / 5, abs=0.01)
    assert got["cost_optimal_episodes"] == pytest.approx(np.sqrt(12_250 * seed_fixed / (500 * per_episode)), abs=0.1)
    assert got["wall_s"] < got["cpu_s"]  # two workers
    one = plan.project(protocol, COSTS, workers=1, variance=None, variance_source="x", **COLUMNS)
    assert one["half_width"] is None and one["wall_s"] > got["wall_s"]
    fit, projection = plan.seeds_for(
        protocol, COSTS, budget_wall_s=got["wall_s"], workers=2, variance=None, variance_source="x", **COLUMNS
    )
    assert fit.seeds == 2 and projection["wall_s"] == got["wall_s"]
    assert "2 seeds x 4 test episodes" in plan.describe(got, protocol, COLUMNS["tasks"])


def test_precise_resolves_two_and_a_half_points_and_the_default_uses_the_cost_optimal_episodes():
    between, within = plan.REFERENCE_VARIANCE
    precise, default = PROTOCOLS["precise"], PROTOCOLS["default"]
    assert stats.half_width_of_design(between, within, 5, precise.seeds, precise.episodes) <= 2.5
    assert stats.half_width_of_design(between, within, 5, precise.seeds - 1, precise.episodes) > 2.5
    assert (precise.episodes, precise.render, precise.version) == (default.episodes, default.render, default.version)
    assert default.render == "input" and PROTOCOLS["cortexbench"].render == "resize"
