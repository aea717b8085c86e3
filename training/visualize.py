"""A PNG grid that shows RSP's stochastic decoder at work.

Each row is one pair: current frame, true future, the prediction from the posterior sample,
then predictions from several prior samples. With norm_pix_loss the model predicts normalised
patches; they are shown with the true future's per-patch mean and spread put back (as MAE's
visualisations do), so the images show what the model predicts about structure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from PIL import Image

from .model import RSP
from .objectives import patchify, unpatchify
from .zoo import IMAGENET_MEAN, IMAGENET_STD, denormalize_to_uint8


def _to_uint8(imgs: torch.Tensor) -> np.ndarray:
    """(B, 3, H, W) ImageNet-normalised -> (B, H, W, 3) uint8."""
    return denormalize_to_uint8(imgs.detach().float().cpu(), IMAGENET_MEAN, IMAGENET_STD).numpy()


def _pred_to_image(pred: torch.Tensor, future: torch.Tensor, model: RSP) -> torch.Tensor:
    """Patch predictions (B, N, P) -> images in the normalised pixel space of ``future``."""
    cfg = model.cfg
    pred = pred.detach().float().cpu()
    if cfg.norm_pix_loss:
        target = patchify(future.detach().float().cpu(), cfg.patch_size)
        mean = target.mean(dim=-1, keepdim=True)
        var = target.var(dim=-1, keepdim=True)
        pred = pred * (var + 1.0e-6) ** 0.5 + mean
    return unpatchify(pred, cfg.patch_size, cfg.grid_size, cfg.grid_size)


@torch.no_grad()
def prediction_grid(
    model: RSP, x_t: torch.Tensor, x_tk: torch.Tensor, num_prior_samples: int = 3, max_rows: int = 4
) -> np.ndarray:
    """The grid as an (rows * S, (3 + num_prior_samples) * S, 3) uint8 array."""
    was_training = model.training
    model.eval()
    try:
        x_t, x_tk = x_t[:max_rows], x_tk[:max_rows]
        pred_post, preds_prior = model.predict(x_t, x_tk, num_prior_samples)
    finally:
        model.train(was_training)
    columns = [x_t.cpu(), x_tk.cpu()] + [_pred_to_image(p, x_tk, model) for p in [pred_post, *preds_prior]]
    tiles = [_to_uint8(c) for c in columns]  # each (rows, S, S, 3)
    rows = [np.concatenate([t[r] for t in tiles], axis=1) for r in range(x_t.shape[0])]
    return np.concatenate(rows, axis=0)


def save_prediction_grid(
    path: str | Path, model: RSP, x_t: torch.Tensor, x_tk: torch.Tensor, num_prior_samples: int = 3
) -> Path:
    """Write :func:`prediction_grid` as a PNG; returns the path.

    Columns: current frame, true future, posterior prediction, ``num_prior_samples`` prior predictions.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(prediction_grid(model, x_t, x_tk, num_prior_samples)).save(path)
    return path
