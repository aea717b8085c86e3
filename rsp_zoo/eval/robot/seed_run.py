"""One (column, task, seed) of the probe: train the BC policy, roll out its checkpoints, report by the protocol's rule.

For seed ``s`` every column gets the same policy-initialisation seed, minibatch order and validation and test
layouts (:func:`layouts`): common random numbers, so a difference between two columns is measured on
identical episodes. An A/A copy changes only the policy seed (:attr:`Entry.seed_offset`).
"""

from __future__ import annotations

import copy
import hashlib
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm.auto import tqdm

from rsp_zoo.envs.metaworld import RobotEnv
from rsp_zoo.eval.robot import report
from rsp_zoo.eval.robot.demos import eval_layout_seed, val_layout_seed
from rsp_zoo.eval.robot.policy import BCPolicy
from rsp_zoo.eval.robot.protocol import Protocol
from rsp_zoo.eval.robot.rollout import Episodes, run_test_episodes
from rsp_zoo.eval.robot.sources import FeatureSource


@dataclass(frozen=True)
class Entry:
    """One measured column: a feature source and the offset of its policy seeds."""

    source: FeatureSource
    seed_offset: int = 0


def layouts(protocol: Protocol, seed: int) -> dict[str, list[int]]:
    """Seed ``seed``'s validation and test layouts: the same for every source (common random numbers)."""
    return {
        "val": [val_layout_seed(seed, e) for e in range(protocol.val_episodes)],
        "test": [eval_layout_seed(seed, e) for e in range(protocol.episodes)],
    }


def train_policy(
    data: dict[str, torch.Tensor],
    protocol: Protocol,
    seed: int,
    on_eval: Callable[[nn.Module, int], None],
    on_epoch: Callable[[int], None] | None = None,
) -> tuple[BCPolicy, str]:
    """CortexBench's BC training (MSE, Adam, ``protocol.epochs``), calling ``on_eval(policy, epoch)`` at eval epochs.

    Returns:
        (the policy, sha256 of the minibatch order it was trained in: equal across sources of a seed).
    """
    torch.manual_seed(seed)
    x, y = data["x"], data["y"]
    policy = BCPolicy((x.shape[1] - y.shape[1]) // 3)
    optimiser = torch.optim.Adam(policy.parameters(), lr=protocol.lr)
    generator = torch.Generator().manual_seed(seed)
    order_digest = hashlib.sha256()
    for epoch in range(1, protocol.epochs + 1):
        policy.train()
        order = torch.randperm(len(x), generator=generator)
        order_digest.update(order.numpy().tobytes())
        for start in range(0, len(x), protocol.batch_size):
            idx = order[start : start + protocol.batch_size]
            if len(idx) < 2:  # BatchNorm needs two samples to train on
                continue
            loss = nn.functional.mse_loss(policy(x[idx]), y[idx])
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
        if epoch in protocol.eval_epochs:
            on_eval(policy, epoch)
        if on_epoch is not None:
            on_epoch(epoch)
    return policy, order_digest.hexdigest()


@dataclass
class SeedRun:
    """One (source, task, seed): train, evaluate the checkpoints by the protocol's rule, report the chosen one."""

    entry: Entry
    data: dict[str, torch.Tensor]
    envs: list[RobotEnv]
    task: str
    tag: str
    seed: int
    protocol: Protocol

    def _evaluate(self, policy: nn.Module, seeds: list[int], record: bool = False) -> Episodes:
        started, cpu_started = time.perf_counter(), time.process_time()
        episodes = run_test_episodes(self.entry.source, policy, self.envs, seeds, self.protocol.horizon, record=record)
        self.rollout_s += time.perf_counter() - started
        self.rollout_cpu_s += time.process_time() - cpu_started
        self.episodes += len(seeds)
        self.steps += int(episodes.steps.sum())
        if episodes.frames is not None:
            stem = self.out / "rollouts" / f"{self.tag}_{self.task}"
            report.save_rollout(stem, episodes.frames, bool(episodes.success[0]))
        return episodes

    def __call__(self, out: Path, progress: bool) -> dict[str, Any]:
        self.out, self.rollout_s, self.rollout_cpu_s, self.episodes, self.steps = out, 0.0, 0.0, 0, 0
        protocol, plan = self.protocol, layouts(self.protocol, self.seed)
        val: dict[str, list[bool]] = {}
        test: dict[str, Episodes] = {}
        states: dict[str, dict[str, torch.Tensor]] = {}
        best_rule = protocol.selection == "best"
        record_at = self.seed == 0 and best_rule

        def on_eval(policy: nn.Module, epoch: int) -> None:
            if best_rule:
                record = record_at and epoch == protocol.eval_epochs[-1]
                test[str(epoch)] = self._evaluate(policy, plan["test"], record)
                return
            states[str(epoch)] = copy.deepcopy(policy.state_dict())
            if plan["val"]:
                val[str(epoch)] = self._evaluate(policy, plan["val"]).success.tolist()

        started, cpu_started = time.perf_counter(), time.process_time()
        policy_seed = self.seed + self.entry.seed_offset
        desc = f"{self.tag} {self.task} seed {self.seed}"
        with tqdm(total=protocol.epochs, desc=desc, unit="epoch", disable=not progress, leave=False) as bar:
            policy, order_sha = train_policy(self.data, protocol, policy_seed, on_eval, lambda _: bar.update())
        scored = {e: r.success.tolist() for e, r in test.items()} if best_rule else (val or {e: [] for e in states})
        chosen = max(scored, key=lambda e: (np.mean(scored[e]) if scored[e] else 0.0, -int(e)))
        if not best_rule:
            policy.load_state_dict(states[chosen])
            test[chosen] = self._evaluate(policy, plan["test"], record=self.seed == 0)
        report_of = test[chosen]
        return {
            "encoder": self.tag,
            "engine": getattr(getattr(self.entry.source, "engine", None), "label", "none"),
            "task": self.task,
            "seed": self.seed,
            "policy_seed": policy_seed,
            "minibatch_order_sha256": order_sha,
            "layouts": plan,
            "val_success_by_epoch": val,
            "test_success_by_epoch": {e: r.success.tolist() for e, r in test.items()},
            "selected_epoch": int(chosen),
            "test_success": report_of.success.tolist(),
            "test_progress": [round(float(v), 6) for v in report_of.progress],
            "test_steps": report_of.steps.tolist(),
            "success": float(np.mean(report_of.success)),
            "progress": float(np.mean(report_of.progress)),
            "wall_s": round(time.perf_counter() - started, 1),
            "rollout_s": round(self.rollout_s, 2),
            # CPU seconds of this process (all its threads): the cost on a machine shared with other jobs.
            "cpu_s": round(time.process_time() - cpu_started, 1),
            "rollout_cpu_s": round(self.rollout_cpu_s, 2),
            "episodes_run": self.episodes,
            "steps_run": self.steps,
        }
