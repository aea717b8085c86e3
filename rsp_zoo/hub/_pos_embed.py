"""Fixed 2-D sin-cos position embedding in the layout the RSP (and MAE) checkpoints use.

timm's ``build_sincos2d_pos_embed`` orders the channels differently, so a table regenerated
with it would not match the released weights; this module is the one place the layout lives.
"""

from __future__ import annotations

import torch


def sincos_1d(dim: int, positions: torch.Tensor) -> torch.Tensor:
    """[sin(p * w_i), cos(p * w_i)] with w_i = 1 / 10000^(i / (dim / 2)); returns (len(p), dim)."""
    if dim % 2:
        raise ValueError(f"sin-cos embedding needs an even dimension, got {dim}")
    omega = torch.arange(dim // 2, dtype=torch.float64) / (dim / 2.0)
    omega = 1.0 / 10000**omega
    angles = positions.reshape(-1).to(torch.float64)[:, None] * omega[None, :]
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=1)


def sincos_2d(dim: int, grid_h: int, grid_w: int, cls_token: bool = True) -> torch.Tensor:
    """MAE-layout 2-D table of shape (1, [1 +] grid_h * grid_w, dim), row-major over patches.

    The first dim/2 channels encode the patch's column index, the last dim/2 its row index;
    the [CLS] position (when present) is all zeros.
    """
    if dim % 4:
        raise ValueError(f"2-D sin-cos embedding needs a dimension divisible by 4, got {dim}")
    rows, cols = torch.meshgrid(
        torch.arange(grid_h, dtype=torch.float64), torch.arange(grid_w, dtype=torch.float64), indexing="ij"
    )
    table = torch.cat([sincos_1d(dim // 2, cols), sincos_1d(dim // 2, rows)], dim=1)
    if cls_token:
        table = torch.cat([torch.zeros(1, dim, dtype=torch.float64), table], dim=0)
    return table.float().unsqueeze(0)
