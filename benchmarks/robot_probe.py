"""MetaWorld probe rollouts: the batched loop (episodes side by side) against one episode at a time.

Both loops run the same episodes (same layouts, the same frozen encoder and an untrained policy:
speed does not depend on the weights) through :func:`rsp_zoo.eval.robot.rollout.run_test_episodes`: batched, every
step renders all episodes and calls the encoder once on the batch; one at a time, each episode runs
alone with batches of one. Frames/s counts rendered and encoded frames (rendering, encoder, policy
and physics together), as the probe's evaluation spends them.

Run (about 2 minutes on 2 CPU cores)::

    .venv/bin/python benchmarks/robot_probe.py                          # default model, 10 episodes
    .venv/bin/python benchmarks/robot_probe.py --episodes 25 --size 256 --steps 40 --json out/bench/robot.json
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("LP_NUM_THREADS", "1")  # Mesa's renderer threads: one, as the rollouts share the cores

import torch  # noqa: E402

import rsp_zoo  # noqa: E402
from rsp_zoo.envs.metaworld import RobotEnv  # noqa: E402
from rsp_zoo.eval.robot.demos import eval_layout_seed  # noqa: E402
from rsp_zoo.eval.robot.policy import BCPolicy  # noqa: E402
from rsp_zoo.eval.robot.probe import load_cls_features, run_test_episodes  # noqa: E402
from rsp_zoo.eval.robot.report import cpu_name  # noqa: E402


def measure(model: str, task: str, episodes: int, size: int, steps: int) -> list[dict[str, object]]:
    runner = load_cls_features(model, baseline=False)["pretrained"]
    torch.manual_seed(0)
    policy = BCPolicy(runner.model.num_features).eval()
    envs = [RobotEnv(task, size=size) for _ in range(episodes)]
    layouts = [eval_layout_seed(0, e) for e in range(episodes)]
    run_test_episodes(runner, policy, envs[:1], layouts[:1], 3)  # warm-up: renderer contexts, first encoder call
    rows = []
    try:
        for batched in (False, True):
            start = time.perf_counter()
            run_test_episodes(runner, policy, envs, layouts, steps, batched=batched)
            wall = time.perf_counter() - start
            loop = f"batched ({episodes} side by side)" if batched else "one episode at a time"
            rows.append(
                {"loop": loop, "frames": episodes * steps, "wall_s": wall, "frames_per_s": episodes * steps / wall}
            )
    finally:
        for env in envs:
            env.close()
    rows[1]["ratio"] = rows[1]["frames_per_s"] / rows[0]["frames_per_s"]
    rows[0]["ratio"] = 1.0
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default=rsp_zoo.DEFAULT_MODEL)
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--size", type=int, default=128, help="rendered frame side (quick protocol: 128)")
    parser.add_argument("--steps", type=int, default=100, help="steps per episode")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = measure(args.model, args.task, args.episodes, args.size, args.steps)
    print(f"{args.model}, {args.task}, {args.size}px frames, {args.steps} steps x {args.episodes} episodes")
    print(f"CPU: {cpu_name()}, torch threads {args.threads}, LP_NUM_THREADS={os.environ['LP_NUM_THREADS']}")
    print(f"{'loop':<28}{'frames':>8}{'wall s':>9}{'frames/s':>10}{'ratio':>8}")
    for r in rows:
        print(f"{r['loop']:<28}{r['frames']:>8}{r['wall_s']:>9.1f}{r['frames_per_s']:>10.1f}{r['ratio']:>7.2f}x")
    if args.json:
        meta = {"model": args.model, "task": args.task, "size": args.size, "cpu": cpu_name(), "threads": args.threads}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({**meta, "results": rows}, indent=2))


if __name__ == "__main__":
    main()
