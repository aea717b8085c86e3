"""Benchmark metrics, as the benchmarks define them: DAVIS 2017 J and F, VIP mIoU, JHMDB PCK.

DAVIS follows the official davis2017-evaluation (semi-supervised task): J is the region IoU (1
when both masks are empty); F is the boundary F-measure on DAVIS boundary maps with a tolerance
of ceil(0.008 * image diagonal) pixels, matched by disk dilation; per object, statistics over all
frames except the first and the last; J&F-Mean is the mean of J-Mean and F-Mean over all objects.
Void pixels (255) count as background.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F

# The official evaluator's names, in its order.
DAVIS_MEASURES = ("J&F-Mean", "J-Mean", "J-Recall", "J-Decay", "F-Mean", "F-Recall", "F-Decay")
DAVIS_VOID = 255


def region_similarity(gt: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """DAVIS J: IoU of two binary masks per frame; 1 where both are empty.

    Args:
        gt: (..., H, W) boolean ground truth.
        pred: (..., H, W) boolean prediction, same shape.

    Returns:
        (...) float64 IoU per frame.
    """
    gt, pred = _same_shape_bool(gt, pred)
    inter = np.logical_and(gt, pred).sum(axis=(-2, -1))
    union = np.logical_or(gt, pred).sum(axis=(-2, -1))
    return np.where(union == 0, 1.0, inter / np.maximum(union, 1))


def boundary_map(mask: np.ndarray) -> np.ndarray:
    """DAVIS boundary map of a mask: pixels that differ from their east, south or south-east neighbour.

    For a binary mask this is the official ``seg2bmap``; an id map gives the borders between ids.

    Neighbours outside the image do not count (the image border is not a boundary), as in the
    official ``seg2bmap``: the last row compares east only, the last column south only.

    Args:
        mask: (..., H, W) binary mask (or integer id map).
    """
    seg = np.asarray(mask)
    # Edge-replicate padding makes out-of-image neighbours equal to the pixel itself.
    pad = [(0, 0)] * (seg.ndim - 2) + [(0, 1), (0, 1)]
    padded = np.pad(seg, pad, mode="edge")
    east = padded[..., :-1, 1:]
    south = padded[..., 1:, :-1]
    south_east = padded[..., 1:, 1:]
    return (seg != east) | (seg != south) | (seg != south_east)


def boundary_tolerance(shape: tuple[int, int], bound_th: float = 0.008) -> int:
    """Boundary match tolerance in pixels: ``bound_th`` itself when >= 1, else ceil(bound_th * diagonal)."""
    if bound_th >= 1:
        return int(bound_th)
    return int(math.ceil(bound_th * math.hypot(*shape)))


def dilate_disk(maps: np.ndarray, radius: int) -> np.ndarray:
    """Binary dilation of (..., H, W) maps by a disk of ``radius`` (skimage ``disk``: x^2 + y^2 <= r^2).

    Done as a union of horizontal max-pools shifted vertically, one per disk row: exact, and fast on CPU.
    """
    arr = np.asarray(maps).astype(bool)
    if radius <= 0:
        return arr.copy()
    lead, (height, width) = arr.shape[:-2], arr.shape[-2:]
    x = torch.from_numpy(arr.reshape(-1, 1, height, width).astype(np.float32))
    out = torch.zeros_like(x)
    padded_rows = F.pad(x, (0, 0, radius, radius))
    by_half_width: dict[int, torch.Tensor] = {}
    for dy in range(-radius, radius + 1):
        half = math.isqrt(radius * radius - dy * dy)
        if half not in by_half_width:
            by_half_width[half] = F.max_pool2d(padded_rows, (1, 2 * half + 1), stride=1, padding=(0, half))
        out = torch.maximum(out, by_half_width[half][:, :, radius + dy : radius + dy + height])
    return out.reshape(*lead, height, width).numpy() > 0


def boundary_f_measure(gt: np.ndarray, pred: np.ndarray, bound_th: float = 0.008) -> np.ndarray:
    """DAVIS F: boundary F-measure per frame.

    Precision is the share of predicted boundary pixels within the tolerance of a true boundary
    pixel, recall the reverse. No predicted boundary: precision 1, recall 0; no true boundary: the
    reverse; neither: both 1. F = 2PR / (P + R), 0 when P + R = 0.

    Args:
        gt: (..., H, W) boolean ground truth.
        pred: (..., H, W) boolean prediction.
        bound_th: tolerance as a fraction of the image diagonal (or pixels when >= 1).

    Returns:
        (...) float64 F per frame.
    """
    gt, pred = _same_shape_bool(gt, pred)
    radius = boundary_tolerance(gt.shape[-2:], bound_th)
    gt_b, pred_b = boundary_map(gt), boundary_map(pred)
    dil = dilate_disk(np.stack([gt_b, pred_b]), radius)
    gt_dil, pred_dil = dil[0], dil[1]
    n_pred = pred_b.sum(axis=(-2, -1)).astype(np.float64)
    n_gt = gt_b.sum(axis=(-2, -1)).astype(np.float64)
    precision = np.where(n_pred == 0, 1.0, (pred_b & gt_dil).sum(axis=(-2, -1)) / np.maximum(n_pred, 1))
    recall = np.where(n_gt == 0, 1.0, (gt_b & pred_dil).sum(axis=(-2, -1)) / np.maximum(n_gt, 1))
    # One side without boundary while the other has one: the empty side scores 0 (official rule).
    precision = np.where((n_pred > 0) & (n_gt == 0), 0.0, precision)
    recall = np.where((n_pred == 0) & (n_gt > 0), 0.0, recall)
    total = precision + recall
    return np.where(total == 0, 0.0, 2 * precision * recall / np.where(total == 0, 1, total))


def db_statistics(per_frame: np.ndarray) -> tuple[float, float, float]:
    """Mean, recall (share of frames above 0.5) and decay of one object's per-frame scores.

    Decay is the mean of the first quarter of frames minus the mean of the last quarter, with the
    official evaluator's bin edges (``round(linspace(1, n, 5)) - 1``, inclusive ends).
    """
    values = np.asarray(per_frame, dtype=np.float64)
    if values.size == 0:
        return float("nan"), float("nan"), float("nan")
    mean = float(np.nanmean(values))
    recall = float(np.nanmean(values > 0.5))
    ids = (np.round(np.linspace(1, len(values), 5) + 1e-10) - 1).astype(int)
    bins = [values[ids[i] : ids[i + 1] + 1] for i in range(4)]
    decay = float(np.nanmean(bins[0]) - np.nanmean(bins[3]))
    return mean, recall, decay


@dataclass
class ObjectScores:
    """One object's per-frame J and F (first and last frame excluded) and their statistics."""

    sequence: str
    object_id: int
    j: np.ndarray
    f: np.ndarray
    j_stats: tuple[float, float, float] = field(init=False)
    f_stats: tuple[float, float, float] = field(init=False)

    def __post_init__(self) -> None:
        self.j_stats = db_statistics(self.j)
        self.f_stats = db_statistics(self.f)

    @property
    def name(self) -> str:
        """The official per-object name, ``<sequence>_<id>``."""
        return f"{self.sequence}_{self.object_id}"


def davis_sequence_scores(
    sequence: str, gt: np.ndarray, pred: np.ndarray, bound_th: float = 0.008
) -> list[ObjectScores]:
    """J and F of every object of one sequence (DAVIS 2017 semi-supervised).

    Args:
        sequence: the sequence name (for the per-object names).
        gt: (T, H, W) integer ground-truth ids (0 background, 255 void).
        pred: (T, H, W) integer predicted ids.
        bound_th: boundary tolerance (see :func:`boundary_f_measure`).

    Objects are 1 .. max id of the ground truth's first frame, as the official evaluator counts
    them; a prediction holding an id above that raises ValueError.
    """
    gt = np.asarray(gt)
    pred = np.asarray(pred)
    if gt.shape != pred.shape:
        raise ValueError(f"{sequence}: prediction shape {pred.shape} differs from the ground truth's {gt.shape}")
    if gt.ndim != 3:
        raise ValueError(f"{sequence}: expected (T, H, W) id maps, got shape {gt.shape}")
    gt = np.where(gt == DAVIS_VOID, 0, gt)
    num_objects = int(gt[0].max())
    pred_max = int(pred.max()) if pred.size else 0
    if pred_max > num_objects:
        raise ValueError(
            f"{sequence}: the prediction holds object id {pred_max} but the first ground-truth frame has "
            f"{num_objects} object(s); ids must be 1..{num_objects}"
        )
    # The official protocol scores frames 1 .. T-2.
    gt, pred = gt[1:-1], pred[1:-1]
    scores = []
    for obj in range(1, num_objects + 1):
        gt_obj, pred_obj = gt == obj, pred == obj
        scores.append(
            ObjectScores(
                sequence, obj, region_similarity(gt_obj, pred_obj), boundary_f_measure(gt_obj, pred_obj, bound_th)
            )
        )
    return scores


def summarize_davis(objects: Sequence[ObjectScores]) -> dict[str, float]:
    """Global DAVIS measures over all objects of all sequences, with the official names (``DAVIS_MEASURES``)."""
    if not objects:
        raise ValueError("no objects to summarise: score at least one sequence")
    j = np.array([o.j_stats for o in objects])
    f = np.array([o.f_stats for o in objects])
    j_mean, f_mean = np.nanmean(j, axis=0), np.nanmean(f, axis=0)
    values = [(j_mean[0] + f_mean[0]) / 2, *j_mean, *f_mean]
    return {name: float(v) for name, v in zip(DAVIS_MEASURES, values, strict=True)}


def confusion_matrix(gt: np.ndarray, pred: np.ndarray, num_classes: int) -> np.ndarray:
    """(num_classes, num_classes) int64 counts, rows ground truth, columns prediction.

    Ground-truth pixels outside ``0 .. num_classes - 1`` (e.g. 255 ignore) are left out; predicted
    ids outside the range raise ValueError.
    """
    gt = np.asarray(gt).astype(np.int64).ravel()
    pred = np.asarray(pred).astype(np.int64).ravel()
    if gt.shape != pred.shape:
        raise ValueError(f"prediction has {pred.size} pixels but the ground truth {gt.size}")
    keep = (gt >= 0) & (gt < num_classes)
    if pred.size and (pred.min() < 0 or pred.max() >= num_classes):
        raise ValueError(f"predicted ids must be in 0..{num_classes - 1}, got {pred.min()}..{pred.max()}")
    return np.bincount(gt[keep] * num_classes + pred[keep], minlength=num_classes**2).reshape(num_classes, num_classes)


def mean_iou(confusion: np.ndarray) -> tuple[float, np.ndarray]:
    """Mean IoU over classes present in ground truth or prediction, and the per-class IoU (NaN for absent ones)."""
    conf = np.asarray(confusion, dtype=np.float64)
    inter = np.diag(conf)
    union = conf.sum(axis=0) + conf.sum(axis=1) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, inter / union, np.nan)
    return float(np.nanmean(iou)) if np.isfinite(iou).any() else float("nan"), iou


def pck(
    pred: np.ndarray,
    gt: np.ndarray,
    thresholds: Sequence[float] = (0.1, 0.2),
    *,
    visible: np.ndarray | None = None,
    box_scale: float = 0.6,
) -> dict[str, float]:
    """Percentage of correct keypoints (CRW/UVC protocol for JHMDB).

    A joint is correct when its distance to the truth is at most ``alpha * box_scale * diag``,
    where diag is the diagonal of the bounding box of that frame's visible ground-truth joints.

    Args:
        pred: (N, J, 2) predicted (x, y) per frame and joint.
        gt: (N, J, 2) ground truth.
        thresholds: the alphas (keys of the result: ``PCK@<alpha>``).
        visible: optional (N, J) boolean; by default joints with non-negative coordinates.
        box_scale: 0.6 in the standard protocol.

    Returns:
        ``{"PCK@0.1": ..., "PCK@0.2": ...}``, fractions in [0, 1] over all visible joints.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if pred.shape != gt.shape or gt.ndim != 3 or gt.shape[-1] != 2:
        raise ValueError(f"pred and gt must both be (N, J, 2), got {pred.shape} and {gt.shape}")
    vis = (gt >= 0).all(axis=-1) if visible is None else np.asarray(visible, dtype=bool)
    big = np.where(vis[..., None], gt, np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames without a visible joint give NaN, unused
        extent = np.nanmax(big, axis=1) - np.nanmin(big, axis=1)  # (N, 2)
    diag = np.hypot(extent[:, 0], extent[:, 1])
    dist = np.hypot(*(pred - gt).transpose(2, 0, 1))
    count = int(vis.sum())
    if count == 0:
        raise ValueError("no visible ground-truth joint to score")
    result = {}
    for alpha in thresholds:
        ok = (dist <= alpha * box_scale * diag[:, None]) & vis
        result[f"PCK@{alpha:g}"] = float(ok.sum() / count)
    return result


def _same_shape_bool(gt: np.ndarray, pred: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gt, pred = np.asarray(gt).astype(bool), np.asarray(pred).astype(bool)
    if gt.shape != pred.shape:
        raise ValueError(f"prediction shape {pred.shape} differs from the ground truth's {gt.shape}")
    return gt, pred
