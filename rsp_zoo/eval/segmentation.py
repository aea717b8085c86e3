"""Segmentation benchmarks: DAVIS 2017 (J&F) and VIP (mIoU).

Frame 0's id map (objects, or VIP's human parts) is one-hot encoded on the patch grid and
propagated; each frame's soft labels decode to an id map of the original frame size, written
as an indexed PNG in the DAVIS results layout (``<out>/<seq>/<frame>.png``, frame 0 being the
ground truth), with an overlay strip per video. Scoring reads such a folder from any method.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.errors import DatasetError
from rsp_zoo.eval import labelprop
from rsp_zoo.eval.datasets import VideoSequence, davis_palette, read_label_map, write_indexed_png
from rsp_zoo.eval.metrics import (
    DAVIS_MEASURES,
    DAVIS_VOID,
    ObjectScores,
    boundary_map,
    confusion_matrix,
    davis_sequence_scores,
    mean_iou,
    summarize_davis,
)
from rsp_zoo.eval.pipeline import Propagator
from rsp_zoo.eval.results import Scores, sequence_table

VIP_NUM_CLASSES = 20  # 19 human parts + background
DAVIS_OBJECT_COLUMNS = ["Sequence", "J-Mean", "F-Mean", "J-Recall", "J-Decay", "F-Recall", "F-Decay"]


def mask_paths(seq: VideoSequence, folder: Path) -> list[Path]:
    """Where a video's predicted id maps go: ``<folder>/<seq>/<frame stem>.png``."""
    return [folder / seq.name / (Path(p).stem + ".png") for p in seq.frames]


def _grid_labels(ids: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Nearest-downsample an id map to the patch grid (Pillow, as the authors' script)."""
    return np.asarray(Image.fromarray(ids).resize((grid[1], grid[0]), Image.NEAREST))


def predict_masks(seq: VideoSequence, out: Path, propagator: Propagator, options: Mapping[str, Any]) -> None:
    """Propagate frame 0's ids through a video; write every frame's id map and the overlay strip."""
    frames = seq.read_frames()
    first = read_label_map(seq.annotations[0])
    first = np.where(first == DAVIS_VOID, 0, first).astype(np.uint8)
    if first.shape != frames[0].shape[:2]:
        raise DatasetError(f"annotation {seq.annotations[0]} is {first.shape}, its frame {frames[0].shape[:2]}")
    feats = propagator.encode(frames)
    grid = tuple(feats.shape[1:3])
    soft = propagator.propagate(feats, labelprop.one_hot_labels(_grid_labels(first, grid), int(first.max()) + 1))
    patch = propagator.patch_size
    predicted = [first, *(labelprop.labels_to_mask(s, patch, first.shape) for s in soft)]
    for path, ids in zip(mask_paths(seq, out), predicted, strict=True):
        write_indexed_png(path, ids)
    truth = [read_label_map(p) for p in seq.annotations]
    overlay_strip(frames, [predicted, truth], out / "overlays" / f"{seq.name}.png")


def overlay_strip(
    frames: Sequence[np.ndarray], rows: list[list[np.ndarray]], path: Path, count: int = 6, height: int = 120
) -> None:
    """A PNG strip: ``count`` evenly spaced frames, one row per id-map list (prediction, ground truth)."""
    palette = np.array(davis_palette(), dtype=np.float32).reshape(256, 3)
    picks = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))
    tiles = []
    for ids_list in rows:
        row = []
        for t in picks:
            frame = frames[t].astype(np.float32)
            ids = ids_list[t]
            blended = np.where(ids[..., None] > 0, 0.45 * frame + 0.55 * palette[ids], frame)
            blended[boundary_map(ids)] = 255  # white outlines keep masks visible over same-coloured objects
            width = max(1, round(frame.shape[1] * height / frame.shape[0]))
            row.append(np.asarray(Image.fromarray(blended.astype(np.uint8)).resize((width, height), Image.BILINEAR)))
        tiles.append(np.concatenate(row, axis=1))
    strip = Image.fromarray(np.concatenate(tiles, axis=0))
    atomic_write(path, lambda handle: strip.save(handle, format="PNG"))


def _read_masks(seq: VideoSequence, folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """(T, H, W) ground-truth and predicted ids of a video; a prediction of another size is refused."""
    gt = np.stack([read_label_map(p) for p in seq.annotations])
    pred = []
    for path in mask_paths(seq, folder):
        ids = read_label_map(path)
        if ids.shape != gt.shape[1:]:
            raise DatasetError(
                f"result {path} is {ids.shape[1]}x{ids.shape[0]} but its annotation {gt.shape[2]}x{gt.shape[1]}"
            )
        pred.append(ids)
    return gt, np.stack(pred)


def _davis_per_sequence(objects: list[ObjectScores]) -> dict[str, dict[str, Any]]:
    """Per sequence: J&F-, J- and F-Mean over its objects, and its number of objects."""
    j_means: dict[str, list[float]] = defaultdict(list)
    f_means: dict[str, list[float]] = defaultdict(list)
    for obj in objects:
        j_means[obj.sequence].append(obj.j_stats[0])
        f_means[obj.sequence].append(obj.f_stats[0])
    return {
        name: {
            "J&F-Mean": float((np.mean(j) + np.mean(f_means[name])) / 2),
            "J-Mean": float(np.mean(j)),
            "F-Mean": float(np.mean(f_means[name])),
            "objects": len(j),
        }
        for name, j in j_means.items()
    }


def davis_scores(sequences: Iterable[VideoSequence], folder: Path, options: Mapping[str, Any]) -> Scores:
    """DAVIS 2017 semi-supervised scores of a results folder, with the official evaluator's two CSV tables."""
    objects: list[ObjectScores] = []
    for seq in sequences:
        objects.extend(davis_sequence_scores(seq.name, *_read_masks(seq, folder)))
    summary = summarize_davis(objects)
    split = options["split"]
    tables = {
        f"global_results-{split}.csv": (list(DAVIS_MEASURES), [[summary[m] for m in DAVIS_MEASURES]]),
        f"per-sequence_results-{split}.csv": (
            DAVIS_OBJECT_COLUMNS,
            [[o.name, o.j_stats[0], o.f_stats[0], *o.j_stats[1:], *o.f_stats[1:]] for o in objects],
        ),
    }
    return Scores(summary, _davis_per_sequence(objects), tables)


def vip_scores(sequences: Iterable[VideoSequence], folder: Path, options: Mapping[str, Any]) -> Scores:
    """VIP mIoU from one confusion matrix over every frame but the first (which is given)."""
    num_classes = options["num_classes"]
    total = np.zeros((num_classes, num_classes), dtype=np.int64)
    per_sequence = {}
    for seq in sequences:
        gt, pred = _read_masks(seq, folder)
        conf = np.zeros_like(total)
        for gt_ids, pred_ids in zip(gt[1:], pred[1:], strict=True):
            conf += confusion_matrix(gt_ids, pred_ids, num_classes)
        total += conf
        per_sequence[seq.name] = {"mIoU": mean_iou(conf)[0]}
    miou, per_class = mean_iou(total)
    summary = {"mIoU": miou, "IoU": [None if np.isnan(v) else float(v) for v in per_class]}
    return Scores(summary, per_sequence, {"per-sequence.csv": sequence_table(per_sequence)})
