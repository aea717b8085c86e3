"""CPU seconds of a MetaWorld probe episode, protocol version 1 against version 2, in one process.

One BC policy is trained as the probe trains it (the default model's [CLS] of scripted demos, fewer of them
to keep this short), then rolled out on the same test layouts, 8 side by side, through
:func:`rsp_zoo.eval.robot.probe.rollout` twice:

- **v1**: frames rendered at the resize size (128 px for the default model), resized and centre-cropped by
  the model's preprocessing, every episode run to the horizon;
- **v2** (the default protocol now): frames rendered at the encoder's input size with the field narrowed to
  that crop, only normalised, every episode stopped at its first success.

Each row gives CPU seconds per episode and CPU milliseconds per simulated step (rendering, the encoder,
the policy and physics together), then a profile of one v2 image step by part. The per-episode saving of
early stopping depends on how often and how soon the policy succeeds: the probe's ``summary.json`` records
both for a real run (``cost.mean_steps_per_episode``, ``cost.cpu_s_per_episode_with_encoder``).

Run (about 2 minutes on 2 CPU cores)::

    .venv/bin/python benchmarks/robot_episode_cost.py --json out/bench/robot_episode_cost.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer threads: one, as the probe's workers use

import numpy as np  # noqa: E402
import torch  # noqa: E402

import rsp_zoo  # noqa: E402
from rsp_zoo.data import atomic_write, check_new_output  # noqa: E402
from rsp_zoo.envs.metaworld import RobotEnv  # noqa: E402
from rsp_zoo.eval.robot.demos import DemoSettings, eval_layout_seed  # noqa: E402
from rsp_zoo.eval.robot.policy import fuse_window, policy_input  # noqa: E402
from rsp_zoo.eval.robot.probe import demo_features, rollout, train_policy  # noqa: E402
from rsp_zoo.eval.robot.protocol import PROTOCOLS, ROLLOUT_SLOTS  # noqa: E402
from rsp_zoo.eval.robot.report import cpu_name  # noqa: E402
from rsp_zoo.eval.robot.sources import frame_settings, load_cls_features  # noqa: E402


def episode_cost(runner, policy, task: str, size: int, crop: float, episodes: int, horizon: int, stop: bool) -> dict:
    envs = [RobotEnv(task, size=size, crop=crop) for _ in range(ROLLOUT_SLOTS)]
    layouts = [eval_layout_seed(0, e) for e in range(episodes)]
    try:
        rollout(runner, policy, envs, layouts[:1], 2)  # warm-up: renderer contexts, the first encoder call
        started = time.process_time()
        result = rollout(runner, policy, envs, layouts, horizon, early_stop=stop)
        cpu = time.process_time() - started
    finally:
        for env in envs:
            env.close()
    steps = int(result.steps.sum())
    return {
        "cpu_s_per_episode": cpu / episodes,
        "cpu_ms_per_step": 1000 * cpu / steps,
        "mean_steps": steps / episodes,
        "success": float(result.success.mean()),
    }


def step_profile(runner, policy, task: str, size: int, crop: float, steps: int) -> dict[str, float]:
    """CPU milliseconds per frame of each part of a batched image step (8 episodes side by side)."""
    envs = [RobotEnv(task, size=size, crop=crop) for _ in range(ROLLOUT_SLOTS)]
    parts = dict.fromkeys(("render", "preprocess", "encode", "policy", "physics"), 0.0)
    try:
        for i, env in enumerate(envs):
            env.reset(eval_layout_seed(0, i))
            env.render()
        window = None
        for _ in range(steps):
            t0 = time.process_time()
            frames = np.stack([env.render() for env in envs])
            t1 = time.process_time()
            with torch.inference_mode():
                x = runner.embedder.transform(torch.from_numpy(frames))
                t2 = time.process_time()
                cls, _ = runner.embedder.engine(x)
                t3 = time.process_time()
                window = cls[:, None].repeat(1, 3, 1) if window is None else torch.cat([window[:, 1:], cls[:, None]], 1)
                proprio = torch.from_numpy(np.stack([env.proprio for env in envs]))
                actions = policy(policy_input(fuse_window(window), proprio)).numpy()
            t4 = time.process_time()
            for env, action in zip(envs, actions, strict=True):
                if env.env.curr_path_length < env.max_steps:
                    env.step(action)
            t5 = time.process_time()
            for key, spent in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4), strict=True):
                parts[key] += spent
    finally:
        for env in envs:
            env.close()
    return {k: 1000 * v / (steps * len(envs)) for k, v in parts.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=rsp_zoo.DEFAULT_MODEL)
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--demos", type=int, default=8, help="demos the policy is trained on (the protocol: 25)")
    parser.add_argument("--episodes", type=int, default=16, help="test episodes per version")
    parser.add_argument("--out", default="out/bench/robot_episode_cost", help="demo cache")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --json file")
    args = parser.parse_args()
    if args.json:
        check_new_output(args.json, overwrite=args.overwrite)
    torch.set_num_threads(1)  # as the probe's workers
    protocol = PROTOCOLS["default"]
    v2 = load_cls_features(args.model, baseline=False, resize=False)["pretrained"]
    v1 = load_cls_features(args.model, baseline=False)["pretrained"]
    input_size, crop = frame_settings("input", None, v2.model)
    resize_size, _ = frame_settings("resize", None, v1.model)
    demos = DemoSettings(args.task, 0, input_size, protocol.horizon, args.demos, crop=crop)
    data = demo_features(v2, demos, Path(args.out))
    policy, _ = train_policy(data, protocol, 0, lambda *_: None)
    policy.eval()
    rows = [
        {"version": "v1: 128 px, resize + crop, whole horizon"}
        | episode_cost(v1, policy, args.task, resize_size, 1.0, args.episodes, protocol.horizon, stop=False),
        {"version": "v2: 112 px at input, stop at success"}
        | episode_cost(v2, policy, args.task, input_size, crop, args.episodes, protocol.horizon, stop=True),
    ]
    for row in rows:
        row["x_v1"] = rows[0]["cpu_s_per_episode"] / row["cpu_s_per_episode"]
    profile = {
        "v1": step_profile(v1, policy, args.task, resize_size, 1.0, 30),
        "v2": step_profile(v2, policy, args.task, input_size, crop, 30),
    }
    print(f"{args.model}, {args.task}, policy trained on {args.demos} demos, {args.episodes} test episodes")
    print(f"CPU: {cpu_name()}, torch threads 1, LP_NUM_THREADS={os.environ['LP_NUM_THREADS']}")
    print(f"{'version':<44}{'CPU-s/episode':>14}{'CPU-ms/step':>12}{'steps':>7}{'success':>8}{'x v1':>7}")
    for r in rows:
        print(
            f"{r['version']:<44}{r['cpu_s_per_episode']:>14.2f}{r['cpu_ms_per_step']:>12.1f}"
            f"{r['mean_steps']:>7.0f}{r['success']:>8.2f}{r['x_v1']:>6.2f}x"
        )
    for name, parts in profile.items():
        print(f"{name} image step, CPU-ms per frame: " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()))
    if args.json:
        meta = {"model": args.model, "task": args.task, "demos": args.demos, "cpu": cpu_name()}
        atomic_write(args.json, json.dumps({**meta, "results": rows, "profile_ms_per_frame": profile}, indent=2))


if __name__ == "__main__":
    main()
