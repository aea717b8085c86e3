"""Pose tracking: JHMDB's 15 joints propagated as heatmaps and scored by PCK (the CRW / UVC protocol).

Each joint of frame 0 becomes a Gaussian (``sigma`` in patch units) on the patch grid, plus a
background channel; after propagation each joint decodes to the weighted mean of its
``decode_topk`` strongest pixels of the bilinearly upsampled heatmap. Predictions go to
``<out>/<action>/<video>/keypoints.npy``: (T, 15, 2) (x, y) in original pixels, frame 0 the truth.
PCK pools every frame but the first; a joint is correct within ``alpha * 0.6 * diagonal`` of
the box of the true joints.
"""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch.nn.functional as F

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.errors import DatasetError
from rsp_zoo.eval import labelprop
from rsp_zoo.eval.datasets import VideoSequence
from rsp_zoo.eval.metrics import pck
from rsp_zoo.eval.pipeline import Propagator
from rsp_zoo.eval.results import Scores, sequence_table


def joints_path(seq: VideoSequence, folder: Path) -> list[Path]:
    """Where a video's predicted joints go: ``<folder>/<action>/<video>/keypoints.npy``."""
    return [folder / seq.name / "keypoints.npy"]


def _to_resized(points: np.ndarray, src: tuple[int, int], dst: tuple[int, int]) -> np.ndarray:
    """Pixel (x, y) (pixel centres at integers) from an (H, W) image to a resized (H', W') one."""
    scale = np.array([dst[1] / src[1], dst[0] / src[0]])
    return np.where(points >= 0, (points + 0.5) * scale - 0.5, -1.0)


def predict_joints(seq: VideoSequence, out: Path, propagator: Propagator, options: Mapping[str, Any]) -> None:
    """Propagate frame 0's joints through a video and write the (T, J, 2) predictions."""
    frames = seq.read_frames()
    original = frames[0].shape[:2]
    feats = propagator.encode(frames)
    patch = propagator.patch_size
    grid = tuple(feats.shape[1:3])
    resized = (grid[0] * patch, grid[1] * patch)
    first = seq.keypoints[0]
    on_grid = np.where(first >= 0, (_to_resized(first, original, resized) + 0.5) / patch - 0.5, -1.0)
    soft = propagator.propagate(feats, labelprop.gaussian_heatmaps(on_grid, grid, options["sigma"]))
    preds = [first]
    for s in soft:
        heat = F.interpolate(s.permute(2, 0, 1)[None, 1:].float(), scale_factor=patch, mode="bilinear")[0]
        xy = labelprop.decode_keypoints(heat, options["decode_topk"]).cpu().numpy().astype(np.float64)
        preds.append(_to_resized(xy, resized, original))
    (path,) = joints_path(seq, out)
    atomic_write(path, functools.partial(np.save, arr=np.stack(preds)))


def pck_scores(sequences: Iterable[VideoSequence], folder: Path, options: Mapping[str, Any]) -> Scores:
    """PCK at each threshold over every frame but the first, pooled and per video."""
    thresholds = options["thresholds"]
    preds, truths, per_sequence = [], [], {}
    for seq in sequences:
        (path,) = joints_path(seq, folder)
        try:
            pred = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as err:
            raise DatasetError(f"cannot read predicted joints {path}: {err}; rerun with --overwrite") from err
        if pred.shape != seq.keypoints.shape:
            raise DatasetError(
                f"{path} holds {pred.shape} joints, the video {seq.keypoints.shape}; rerun with --overwrite"
            )
        preds.append(pred[1:])
        truths.append(seq.keypoints[1:])
        per_sequence[seq.name] = pck(pred[1:], seq.keypoints[1:], thresholds)
    summary = pck(np.concatenate(preds), np.concatenate(truths), thresholds)
    return Scores(summary, per_sequence, {"per-sequence.csv": sequence_table(per_sequence)})
