"""The behaviour-cloning policy CortexBench trains on a frozen encoder (paper Sec. 5, robot learning).

Input at step t: the [CLS] embeddings of the last three frames fused as
``[e(t-1) - e(t-2), e(t) - e(t-1), e(t)]`` (the first frame repeated before the episode starts), then
the 4-d proprioception. BatchNorm on that input, three 256-unit ReLU layers, 4 actions.
"""

from __future__ import annotations

import torch
from torch import nn

from rsp_zoo.envs.metaworld import ACTION_DIM, PROPRIO_DIM

HISTORY = 3
HIDDEN = (256, 256, 256)


def fuse_history(embeddings: torch.Tensor) -> torch.Tensor:
    """(T, D) embeddings of one episode -> (T, 3D) fused inputs, frames before t=0 being frame 0."""
    prev1 = torch.cat([embeddings[:1], embeddings[:-1]])  # e(t-1)
    prev2 = torch.cat([embeddings[:1], prev1[:-1]])  # e(t-2)
    return torch.cat([prev1 - prev2, embeddings - prev1, embeddings], dim=-1)


def fuse_window(window: torch.Tensor) -> torch.Tensor:
    """(B, 3, D) embeddings at t-2, t-1, t -> (B, 3D) fused inputs: one rollout step of :func:`fuse_history`."""
    return torch.cat([window[:, 1] - window[:, 0], window[:, 2] - window[:, 1], window[:, 2]], dim=-1)


def policy_input(fused: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    """Fused (N, 3D) embeddings and (N, 4) proprioception -> the policy's (N, 3D + 4) input."""
    return torch.cat([fused, proprio.to(fused.dtype)], dim=-1)


class BCPolicy(nn.Module):
    """BatchNorm -> 3 x 256 ReLU -> 4 actions, on the fused history and proprioception."""

    def __init__(self, embed_dim: int, hidden: tuple[int, ...] = HIDDEN) -> None:
        super().__init__()
        in_dim = HISTORY * embed_dim + PROPRIO_DIM
        layers: list[nn.Module] = [nn.BatchNorm1d(in_dim)]
        for width in hidden:
            layers += [nn.Linear(in_dim, width), nn.ReLU()]
            in_dim = width
        layers.append(nn.Linear(in_dim, ACTION_DIM))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)
