"""How linearly a model's frozen [CLS] encodes the hand and object positions, beside its random twin.

    python -m training.recipes.cls_state_probe vit_t16_metaworld [--episodes 10] [--steps 150]

For each of the robot probe's 5 tasks: scripted-expert episodes with action noise 0.3 (so the arm
also wanders), from layouts that neither the demos nor the rollouts use, seen through the probe's
128-px ``top_cap2`` camera, every 3rd step. A ridge regression from [CLS] to MetaWorld's hand
position (obs[0:3]) and first object's position (obs[4:7]) is fitted on the first 60% of the
episodes; its strength is chosen on the next 20%, and R^2 (averaged over x, y, z) is reported on the
last 20%. The behaviour-cloning probe gets the hand position as proprioception, but must read the
object from the image.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from rsp_zoo.eval.robot.env import TASKS, RobotEnv, scripted_policy
from rsp_zoo.eval.robot.probe import load_encoders

LAYOUT_SEED_BASE = 3_000_000  # away from the demos' and the rollouts' layouts
RIDGE_STRENGTHS = (0.1, 1.0, 10.0, 100.0, 1000.0)
TARGETS = {"hand": slice(0, 3), "object": slice(4, 7)}


def collect(task: str, episodes: int, steps: int, every: int = 3, noise: float = 0.3) -> dict[str, np.ndarray]:
    """Frames (N, 128, 128, 3), states (N, 39) and episode numbers (N,) of noisy scripted episodes."""
    frames, states, episode = [], [], []
    with RobotEnv(task, size=128) as env:
        for e in range(episodes):
            obs, expert = env.reset(LAYOUT_SEED_BASE + e), scripted_policy(task)
            rng = np.random.default_rng(e)
            for t in range(steps):
                if t % every == 0:
                    frames.append(env.render())
                    states.append(obs.copy())
                    episode.append(e)
                obs, _ = env.step(np.clip(expert.get_action(obs) + rng.normal(0.0, noise, 4), -1.0, 1.0))
    return {"frames": np.stack(frames), "states": np.stack(states), "episode": np.asarray(episode)}


def ridge_r2(x_fit: np.ndarray, y_fit: np.ndarray, x_test: np.ndarray, y_test: np.ndarray, strength: float) -> float:
    """R^2 on the test rows, averaged over the target columns, of a ridge fit on standardised features."""
    mean, std = x_fit.mean(0), x_fit.std(0) + 1e-6
    a, b = (x_fit - mean) / std, (x_test - mean) / std
    offset = y_fit.mean(0)
    weights = np.linalg.solve(a.T @ a + strength * np.eye(a.shape[1]), a.T @ (y_fit - offset))
    residual = ((b @ weights + offset - y_test) ** 2).sum(0)
    return float(np.mean(1.0 - residual / ((y_test - y_test.mean(0)) ** 2).sum(0)))


def state_r2(features: np.ndarray, targets: np.ndarray, episode: np.ndarray) -> float:
    """Test R^2 of the ridge whose strength did best on the validation episodes (split by episode)."""
    cut_fit, cut_val = np.quantile(np.unique(episode), [0.6, 0.8])
    fit, val, test = episode < cut_fit, (episode >= cut_fit) & (episode < cut_val), episode >= cut_val
    best = max(RIDGE_STRENGTHS, key=lambda s: ridge_r2(features[fit], targets[fit], features[val], targets[val], s))
    return ridge_r2(features[fit | val], targets[fit | val], features[test], targets[test], best)


def main(argv: list[str] | None = None) -> dict[str, dict[str, dict[str, float]]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", help="a registry name or weights file, as rsp_zoo.load takes")
    p.add_argument("--tasks", nargs="+", default=list(TASKS))
    p.add_argument("--episodes", type=int, default=10, help="per task, at least 5 (fit / validation / test)")
    p.add_argument("--steps", type=int, default=150, help="environment steps per episode")
    p.add_argument("--json", type=Path, help="also write the table here")
    args = p.parse_args(argv)
    if args.episodes < 5:
        p.error("--episodes must be at least 5: the episodes are split 60 / 20 / 20")
    torch.set_num_threads(1)
    runners = load_encoders(args.model)
    results: dict[str, dict[str, dict[str, float]]] = {}
    print(f"R^2 of [CLS] -> position (ridge), {args.model} vs its random twin")
    print(f"{'task':<22} " + " ".join(f"{f'{what} {tag}':>20}" for what in TARGETS for tag in runners))
    for task in args.tasks:
        data = collect(task, args.episodes, args.steps)
        features = {tag: runner.embed_all(data["frames"]).numpy() for tag, runner in runners.items()}
        results[task] = {
            what: {tag: state_r2(features[tag], data["states"][:, cols], data["episode"]) for tag in runners}
            for what, cols in TARGETS.items()
        }
        row = " ".join(f"{results[task][what][tag]:>20.3f}" for what in TARGETS for tag in runners)
        print(f"{task:<22} {row}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return results


if __name__ == "__main__":
    main()
