"""A MetaWorld task seen through the encoder: rsp_zoo.gym.EmbedObservation, a random rollout, a small BC policy.

The camera frames of a MetaWorld v3 task (gymnasium's ``AddRenderObservation`` puts them under
``"pixels"`` beside the 39-d ``"state"``) become the frozen [CLS] features of the last three
frames; the state passes through. A random policy rolls the wrapped task out, then a behaviour-
cloning policy learns MetaWorld's scripted expert from the wrapped observations and is rolled out.

    python examples/robot_gym.py --episodes 4 --steps 60
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; before mujoco is first imported

import gymnasium as gym
import metaworld  # noqa: F401 - registers the Meta-World/ environments
import numpy as np
import torch
from metaworld.policies import ENV_POLICY_MAP

import rsp_zoo
from rsp_zoo.envs.gym import EmbedObservation


def make_env(task: str, size: int, steps: int, engine: str) -> gym.Env:
    env = gym.make(
        "Meta-World/MT1", env_name=f"{task}-v3", render_mode="rgb_array", camera_name="corner2", width=size, height=size
    )
    env = gym.wrappers.TimeLimit(gym.wrappers.AddRenderObservation(env, render_only=False), max_episode_steps=steps)
    return EmbedObservation(env, rsp_zoo.DEFAULT_MODEL, key="pixels", history=3, engine=engine)


def policy_input(obs: dict) -> np.ndarray:
    """The BC policy's input: the 3 frames' [CLS] (3 x 192) and the hand's xyz and gripper (4)."""
    return np.concatenate([obs["pixels"].ravel(), obs["state"][:4]]).astype(np.float32)


def rollout(env: gym.Env, act, seed: int) -> tuple[list[np.ndarray], list[np.ndarray], bool]:
    """One episode; ``act(obs) -> action``. Returns the policy inputs, the actions and whether it succeeded."""
    obs, _ = env.reset(seed=seed)
    inputs, actions, done, success = [], [], False, False
    while not done:
        action = act(obs)
        inputs.append(policy_input(obs))
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        done, success = terminated or truncated, success or bool(info["success"])
    return inputs, actions, success


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="drawer-open", help="a MetaWorld v3 task, without -v3")
    parser.add_argument("--episodes", type=int, default=4, help="expert demonstrations for BC")
    parser.add_argument("--steps", type=int, default=60, help="steps per episode")
    parser.add_argument("--size", type=int, default=112, help="camera frame size")
    parser.add_argument("--engine", default="auto", help="auto (the fastest verified path), fp32, bf16 or int8")
    args = parser.parse_args()
    torch.manual_seed(0)
    env = make_env(args.task, args.size, args.steps, args.engine)
    print(f"observation space: pixels {env.observation_space['pixels']}, state {env.observation_space['state'].shape}")

    env.action_space.seed(0)
    _, actions, success = rollout(env, lambda obs: env.action_space.sample(), seed=0)
    print(f"random policy: {len(actions)} steps, success {success} (engine {env.embedder.encoder.label})")

    expert = ENV_POLICY_MAP[f"{args.task}-v3"]()
    demos = [rollout(env, lambda obs: expert.get_action(obs["state"]), seed=1 + i) for i in range(args.episodes)]
    x = torch.from_numpy(np.stack([i for demo in demos for i in demo[0]]))
    y = torch.from_numpy(np.stack([a for demo in demos for a in demo[1]]).astype(np.float32))
    print(f"{args.episodes} expert demos: {len(x)} steps, policy input {tuple(x.shape[1:])}")

    # Behaviour cloning on the frozen features: an MLP regressing the expert's actions.
    policy = torch.nn.Sequential(
        torch.nn.BatchNorm1d(x.shape[1]), torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 4)
    )
    optimiser = torch.optim.Adam(policy.parameters(), lr=1e-3)
    epochs = 200
    for _ in range(epochs):
        loss = torch.nn.functional.mse_loss(policy(x), y)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    print(f"BC training: MSE {loss.item():.4f} after {epochs} epochs")

    policy.eval()
    with torch.no_grad():
        act = lambda obs: policy(torch.from_numpy(policy_input(obs))[None])[0].numpy().clip(-1, 1)  # noqa: E731
        _, actions, success = rollout(env, act, seed=100)
    print(f"BC policy: {len(actions)} steps on a new layout, success {success}")
    env.close()


if __name__ == "__main__":
    main()
