"""The probe's rollouts: a policy on a feature source, episodes side by side, each stopped at its first success.

Each step renders the running episodes (when the source needs frames), embeds them in one encoder call and
acts; an episode scores success (:data:`~.protocol.SUCCESS_RULE`) and progress (:data:`~.protocol.PROGRESS_RULE`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from rsp_zoo.envs.metaworld import MAX_REWARD, RobotEnv
from rsp_zoo.eval.robot.policy import fuse_window, policy_input
from rsp_zoo.eval.robot.sources import FeatureSource


@dataclass
class Episodes:
    """What a set of rollouts scored, one entry per episode in layout order."""

    success: np.ndarray  # (N,) bool: the success flag was set at some step (the episode stopped there)
    progress: np.ndarray  # (N,) float in [0, 1]: 1 on success, else the best reward / MAX_REWARD (PROGRESS_RULE)
    steps: np.ndarray  # (N,) int: steps simulated
    frames: np.ndarray | None = None  # the first episode's frames (T, H, W, 3) when recorded


@torch.inference_mode()
def rollout(
    source: FeatureSource,
    policy: nn.Module,
    envs: Sequence[RobotEnv],
    layout_seeds: Sequence[int],
    horizon: int,
    *,
    record: bool = False,
    early_stop: bool = True,
) -> Episodes:
    """Every layout's episode, run side by side on the envs (slots): a slot whose episode ends takes the next layout.

    Each step renders the running episodes (when the source needs frames), embeds them in one encoder call and
    acts. An episode ends at its first successful step (``early_stop``) or at ``horizon``. The policy always
    sees a batch of one row per slot (idle slots keep their last inputs), so an episode's actions do not depend
    on how many others are still running: its outcome is the same with and without ``early_stop``.
    """
    policy.eval()
    slots = list(envs[: len(layout_seeds)])
    count = len(layout_seeds)
    success, best = np.zeros(count, dtype=bool), np.zeros(count)
    steps = np.zeros(count, dtype=int)
    running = np.full(len(slots), -1)  # the episode each slot runs (-1: idle)
    fresh = np.zeros(len(slots), dtype=bool)  # the slot's next frame is its episode's first
    pending = iter(range(count))

    def start(slot: int) -> None:
        episode = next(pending, -1)
        running[slot] = episode
        if episode >= 0:
            slots[slot].reset(layout_seeds[episode])
            fresh[slot] = True

    for slot in range(len(slots)):
        start(slot)
    window: torch.Tensor | None = None  # (slots, 3, D): features at t-2, t-1, t
    recorded = []
    while (running >= 0).any():
        active = np.flatnonzero(running >= 0)
        frames = np.stack([slots[i].render() for i in active]) if source.needs_frames else None
        if record and frames is not None and running[active[0]] == 0:
            recorded.append(frames[0])
        emb = source.features(frames, np.stack([slots[i].obs for i in active]))
        if window is None:
            window = torch.zeros(len(slots), 3, emb.shape[1])
        first = torch.from_numpy(fresh[active])[:, None, None]
        window[active] = torch.where(
            first, emb[:, None].expand(-1, 3, -1), torch.cat([window[active, 1:], emb[:, None]], 1)
        )
        fresh[active] = False
        proprio = torch.from_numpy(np.stack([env.proprio for env in slots]))
        actions = policy(policy_input(fuse_window(window), proprio)).numpy()
        for i in active:
            episode = running[i]
            _, succeeded = slots[i].step(actions[i])
            steps[episode] += 1
            best[episode] = max(best[episode], slots[i].reward)
            success[episode] |= succeeded
            if (succeeded and early_stop) or steps[episode] == horizon:
                start(i)
    progress = np.where(success, 1.0, np.clip(best / MAX_REWARD, 0.0, 1.0))
    return Episodes(success, progress, steps, np.stack(recorded) if recorded else None)


def run_test_episodes(
    source: FeatureSource,
    policy: nn.Module,
    envs: Sequence[RobotEnv],
    layout_seeds: Sequence[int],
    horizon: int,
    *,
    batched: bool = True,
    record: bool = False,
    early_stop: bool = True,
) -> Episodes:
    """:func:`rollout` on all envs side by side, or (``batched=False``) on the first env alone, one at a time."""
    slots = envs if batched else envs[:1]
    return rollout(source, policy, slots, layout_seeds, horizon, record=record, early_stop=early_stop)
