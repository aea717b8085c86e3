"""Run an encoder over a label-propagation benchmark (DAVIS 2017, VIP, JHMDB) and score it.

One run: per video, frames are resized and normalised (:class:`FrameSize`, SPEC "Evaluation
details"), encoded in batches, frame 0's labels propagated (:mod:`rsp_zoo.eval.labelprop`) and the
predictions written to disk; then everything written is scored (:mod:`rsp_zoo.eval.metrics`).

Output folder (``out``)::

    <seq>/00000.png ...            DAVIS / VIP: indexed PNGs, the DAVIS results layout (frame 0 = ground truth)
    <action>/<video>/keypoints.npy JHMDB: (T, 15, 2) predicted (x, y), frame 0 = ground truth
    overlays/<seq>.png             a strip of frames: prediction over ground truth
    summary.json                   global scores (official names), per-sequence scores, settings, timings
    settings.json                  the run's settings: a rerun with other settings needs ``overwrite``
    per-sequence_results-<split>.csv, global_results-<split>.csv   DAVIS: the official evaluator's tables
    per-sequence.csv               VIP / JHMDB: one row per video

Runs are resumable: a video whose predictions are all on disk is not recomputed unless
``overwrite=True``; PNGs are written atomically, so an interrupted run never leaves a torn file.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from ..errors import DatasetError, WeightsUnavailableError
from ..features import extract_features
from ..fileio import atomic_write
from ..preprocess import normalize
from ..registry import IMAGENET_MEAN
from . import labelprop
from .datasets import (
    VideoSequence,
    davis_palette,
    load_davis,
    load_jhmdb,
    load_vip,
    read_frame,
    read_label_map,
    write_indexed_png,
)
from .labelprop import PropagationConfig
from .metrics import (
    DAVIS_MEASURES,
    DAVIS_VOID,
    ObjectScores,
    boundary_map,
    confusion_matrix,
    davis_sequence_scores,
    mean_iou,
    pck,
    summarize_davis,
)

# SPEC: the authors' DAVIS normalisation (0.228, not ImageNet's 0.229, for the red channel).
DAVIS_MEAN = IMAGENET_MEAN
DAVIS_STD = (0.228, 0.224, 0.225)
WIDTH_MODES = ("floor64", "full", "square")
VIP_NUM_CLASSES = 20  # 19 human parts + background
SUMMARY_FILE = "summary.json"
SETTINGS_FILE = "settings.json"
_CHUNK = 16  # frames normalised at once (a 480x832 float frame is 4.8 MB)


@dataclass(frozen=True)
class FrameSize:
    """How frames are resized before the encoder.

    Attributes:
        short_side: target length of the short side in pixels (480 for DAVIS, 320 for JHMDB).
        mode: ``"floor64"``: the long side scaled with the aspect ratio and rounded *down* to a
            multiple of 64, as the authors' (and DINO's) script does: a 480x854 or 480x880 frame
            becomes 480x832 (a 30x52 grid for patch 16). ``"full"``: rounded down only to a
            multiple of the patch size: 480x880 stays 480x880 (30x55), 480x854 becomes 480x848,
            as SiamMAE / CropMAE evaluate. ``"square"``: short_side x short_side (JHMDB's 320x320).
            The two DAVIS conventions give different numbers; report which one was used.
    """

    short_side: int = 480
    mode: str = "floor64"

    def __post_init__(self) -> None:
        if self.mode not in WIDTH_MODES:
            raise ValueError(f"unknown frame size mode {self.mode!r}; choose one of {WIDTH_MODES}")
        if self.short_side < 1:
            raise ValueError(f"short_side must be positive, got {self.short_side}")

    def resolve(self, height: int, width: int, patch_size: int) -> tuple[int, int]:
        """The (H, W) a (height, width) frame is resized to; both multiples of ``patch_size``."""
        short = self.short_side - self.short_side % patch_size
        if self.mode == "square":
            size = (short, short)
        else:
            long = self.short_side * max(height, width) / min(height, width)
            step = 64 if self.mode == "floor64" else patch_size
            long = int(long // step * step)
            long -= long % patch_size  # a 64 multiple need not be a patch multiple (e.g. patch 14)
            size = (short, long) if height <= width else (long, short)
        if min(size) < patch_size:
            raise ValueError(f"frame {height}x{width} at {self} is smaller than one {patch_size}px patch")
        return size


def prepare_frames(
    frames: Sequence[np.ndarray],
    size: tuple[int, int],
    mean: Sequence[float] = DAVIS_MEAN,
    std: Sequence[float] = DAVIS_STD,
) -> torch.Tensor:
    """(H, W, 3) uint8 RGB frames -> normalised (T, 3, h, w) float32 at ``size``.

    Bilinear resize without antialiasing (align_corners False), the sampling of OpenCV's
    ``INTER_LINEAR`` that the authors' script uses.
    """
    batch = torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).float().div_(255)
    if tuple(batch.shape[-2:]) != tuple(size):
        batch = F.interpolate(batch, size=size, mode="bilinear", align_corners=False, antialias=False)
    return normalize(batch, mean, std)


class ModelFeatures:
    """Patch-grid features of a timm ViT (last layer, after the final norm), computed in batches.

    Calling it maps a normalised (T, 3, H, W) batch to (T, h, w, D) features on ``device``.
    """

    def __init__(self, model: torch.nn.Module, *, batch_size: int = 8, device: str | torch.device | None = None):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.device = torch.device(device) if device is not None else next(model.parameters()).device
        self.model = model.to(self.device).eval()
        self.batch_size = batch_size
        self.patch_size = int(model.patch_embed.patch_size[0])

    @torch.inference_mode()
    def __call__(self, frames: torch.Tensor) -> torch.Tensor:
        chunks = [
            extract_features(self.model, frames[i : i + self.batch_size].to(self.device)).patch_grid
            for i in range(0, len(frames), self.batch_size)
        ]
        return torch.cat(chunks)


# A feature source: normalised (T, 3, H, W) frames -> (T, H/p, W/p, D), with a ``patch_size`` attribute.
FeatureSource = Callable[[torch.Tensor], torch.Tensor]


def load_encoder(
    name_or_path: str, *, pretrained: bool = True, device: str | torch.device | None = None
) -> torch.nn.Module:
    """A zoo model (name, alias, file, hf-hub: spec) or, failing that, any timm ViT by its timm name.

    Args:
        name_or_path: anything :func:`rsp_zoo.load` takes, or a timm model name (``vit_small_patch16_224``).
        pretrained: load weights (timm's own pretrained weights for a timm name).
        device: where to put the model (default: CPU).
    """
    import timm

    from ..factory import load

    try:
        return load(name_or_path, pretrained=pretrained, device=device)
    except ValueError:
        if not timm.is_model(name_or_path):
            raise
    try:
        model = timm.create_model(name_or_path, pretrained=pretrained, num_classes=0, dynamic_img_size=True)
    except Exception as err:  # timm fetches its weights from a hub: offline, missing, or refused
        raise WeightsUnavailableError(
            f"timm could not provide pretrained weights for {name_or_path!r} ({type(err).__name__}: {err}); "
            "use a zoo model (`rsp-zoo list`), a local weights file, or --random-init"
        ) from err
    if not hasattr(model, "patch_embed"):
        raise ValueError(f"timm model {name_or_path!r} is not a ViT with a patch embedding")
    return model.to(device or "cpu").eval()


@dataclass
class RunInfo:
    """What a run computed (``computed``) and reused from disk (``skipped``), with its timings in seconds."""

    computed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    feature_seconds: float = 0.0
    propagation_seconds: float = 0.0
    frames: int = 0

    def track(self, sequences: list[VideoSequence], desc: str, enabled: bool) -> None:
        """Attach a progress bar counting every frame of ``sequences`` (propagated or reused)."""
        from tqdm.auto import tqdm

        self.bar = tqdm(total=sum(len(s) for s in sequences), desc=desc, unit="frame", disable=not enabled)

    def advance(self, frames: int = 1) -> None:
        """Count frames done on the progress bar, if any."""
        bar = getattr(self, "bar", None)
        if bar is not None:
            bar.update(frames)

    def close(self) -> None:
        """Close the progress bar, if any."""
        bar = getattr(self, "bar", None)
        if bar is not None:
            bar.close()

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, with per-frame times over the computed frames."""
        per_frame = max(self.frames, 1)
        return {
            **asdict(self),
            "feature_seconds_per_frame": self.feature_seconds / per_frame,
            "propagation_seconds_per_frame": self.propagation_seconds / per_frame,
        }


def _encode(features: FeatureSource, frames: list[np.ndarray], frame_size: FrameSize, info: RunInfo) -> torch.Tensor:
    """(T, h, w, D) features of a video; frames are normalised a chunk at a time to bound host memory."""
    size = frame_size.resolve(*frames[0].shape[:2], features.patch_size)
    start = time.perf_counter()
    feats = torch.cat([features(prepare_frames(frames[i : i + _CHUNK], size)) for i in range(0, len(frames), _CHUNK)])
    info.feature_seconds += time.perf_counter() - start
    return feats


def _propagate(feats: torch.Tensor, labels0: torch.Tensor, config: PropagationConfig, info: RunInfo) -> list:
    start = time.perf_counter()
    info.advance()  # frame 0: given
    soft = []
    for frame in labelprop.iter_propagate(feats, labels0.to(feats.device), config):
        soft.append(frame)
        info.advance()
    info.propagation_seconds += time.perf_counter() - start
    info.frames += len(soft)
    return soft


def _grid_labels(ids: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Nearest-downsample an id map to the patch grid (Pillow, as the authors' script)."""
    return np.asarray(Image.fromarray(ids).resize((grid[1], grid[0]), Image.NEAREST))


def _segment_video(
    seq: VideoSequence, features: FeatureSource, config: PropagationConfig, frame_size: FrameSize, info: RunInfo
) -> list[np.ndarray]:
    """Predicted id maps (original frame size) of every frame of a video; frame 0 is its annotation."""
    frames = [read_frame(p) for p in seq.frames]
    first = read_label_map(seq.annotations[0])
    first = np.where(first == DAVIS_VOID, 0, first).astype(np.uint8)
    if first.shape != frames[0].shape[:2]:
        raise DatasetError(f"annotation {seq.annotations[0]} is {first.shape}, its frame {frames[0].shape[:2]}")
    feats = _encode(features, frames, frame_size, info)
    grid = tuple(feats.shape[1:3])
    labels0 = labelprop.one_hot_labels(_grid_labels(first, grid), int(first.max()) + 1)
    soft = _propagate(feats, labels0, config, info)
    return [first, *(labelprop.labels_to_mask(s, features.patch_size, first.shape) for s in soft)]


def _overlay_strip(
    frames: list[Path], rows: list[list[np.ndarray]], path: Path, count: int = 6, height: int = 120
) -> None:
    """A PNG strip: ``count`` evenly spaced frames, one row per id-map list (prediction, ground truth)."""
    palette = np.array(davis_palette(), dtype=np.float32).reshape(256, 3)
    picks = np.unique(np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int))
    tiles = []
    for ids_list in rows:
        row = []
        for t in picks:
            frame = read_frame(frames[t]).astype(np.float32)
            ids = ids_list[t]
            blended = np.where(ids[..., None] > 0, 0.45 * frame + 0.55 * palette[ids], frame)
            blended[boundary_map(ids)] = 255  # white outlines keep masks visible over same-coloured objects
            width = max(1, round(frame.shape[1] * height / frame.shape[0]))
            row.append(np.asarray(Image.fromarray(blended.astype(np.uint8)).resize((width, height), Image.BILINEAR)))
        tiles.append(np.concatenate(row, axis=1))
    strip = Image.fromarray(np.concatenate(tiles, axis=0))
    atomic_write(path, lambda handle: strip.save(handle, format="PNG"))


def _prediction_paths(seq: VideoSequence, folder: Path) -> list[Path]:
    return [folder / seq.name / (Path(p).stem + ".png") for p in seq.frames]


def _predict_segmentation(
    sequences: list[VideoSequence],
    out: Path,
    features: FeatureSource,
    config: PropagationConfig,
    frame_size: FrameSize,
    *,
    overwrite: bool,
    progress: bool,
    desc: str,
) -> RunInfo:
    """Write every video's predicted masks (resumable) and its overlay strip."""
    info = RunInfo()
    info.track(sequences, desc, progress)
    for seq in sequences:
        targets = _prediction_paths(seq, out)
        if not overwrite and all(p.is_file() for p in targets):
            info.skipped.append(seq.name)
            info.advance(len(seq))
            continue
        predicted = _segment_video(seq, features, config, frame_size, info)
        targets[0].parent.mkdir(parents=True, exist_ok=True)
        for path, ids in zip(targets, predicted, strict=True):
            write_indexed_png(path, ids)
        truth = [read_label_map(p) for p in seq.annotations]
        _overlay_strip(seq.frames, [predicted, truth], out / "overlays" / f"{seq.name}.png")
        info.computed.append(seq.name)
    info.close()
    return info


# ---------------------------------------------------------------------------------------------- DAVIS


@dataclass
class DavisReport:
    """DAVIS scores: ``summary`` with the official names, ``objects`` the per-object scores."""

    summary: dict[str, float]
    objects: list[ObjectScores]

    def per_sequence(self) -> dict[str, dict[str, float]]:
        """Per sequence: J-Mean and F-Mean over its objects, and its number of objects."""
        j_means: dict[str, list[float]] = defaultdict(list)
        f_means: dict[str, list[float]] = defaultdict(list)
        for obj in self.objects:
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

    def write_tables(self, folder: str | os.PathLike, split: str = "val") -> None:
        """The official evaluator's CSVs: ``global_results-<split>.csv`` and ``per-sequence_results-<split>.csv``."""
        folder = Path(folder)
        _write_csv(folder / f"global_results-{split}.csv", DAVIS_MEASURES, [[self.summary[m] for m in DAVIS_MEASURES]])
        _write_csv(
            folder / f"per-sequence_results-{split}.csv",
            ["Sequence", "J-Mean", "F-Mean", "J-Recall", "J-Decay", "F-Recall", "F-Decay"],
            [[o.name, o.j_stats[0], o.f_stats[0], *o.j_stats[1:], *o.f_stats[1:]] for o in self.objects],
        )


def _write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    """A CSV table (floats with 6 decimals), written atomically."""
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(header)
    writer.writerows([f"{v:.6f}" if isinstance(v, float) else v for v in row] for row in rows)
    atomic_write(path, text.getvalue())


def score_davis(
    data_root: str | os.PathLike,
    results_dir: str | os.PathLike,
    *,
    split: str = "val",
    resolution: str = "480p",
    sequences: list[str] | None = None,
    progress: bool = False,
) -> DavisReport:
    """Score a DAVIS results folder (``<results>/<seq>/<frame>.png``, any method) as the official evaluator does.

    Args:
        data_root: the DAVIS root with the ground truth.
        results_dir: the folder of predicted indexed PNGs, one sub-folder per sequence.
        split: the ``ImageSets/2017`` list.
        resolution: the annotation sub-folder (the predictions must have the annotations' size).
        sequences: a subset of the split (default: all).
        progress: show a progress bar.
    """
    from tqdm.auto import tqdm

    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise DatasetError(f"results folder {results_dir} does not exist")
    objects: list[ObjectScores] = []
    for seq in tqdm(
        load_davis(data_root, split=split, resolution=resolution, sequences=sequences),
        desc="scoring",
        unit="video",
        disable=not progress,
    ):
        paths = _prediction_paths(seq, results_dir)
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise DatasetError(
                f"no result for sequence {seq.name!r}: {missing[0]} is missing ({len(missing)} of {len(paths)} "
                "frames); run the model first or point --results at a complete DAVIS results folder"
            )
        gt = np.stack([read_label_map(p) for p in seq.annotations])
        pred = []
        for path in paths:
            ids = read_label_map(path)
            if ids.shape != gt.shape[1:]:
                raise DatasetError(
                    f"result {path} is {ids.shape[1]}x{ids.shape[0]} but its annotation {gt.shape[2]}x{gt.shape[1]}"
                )
            pred.append(ids)
        objects.extend(davis_sequence_scores(seq.name, gt, np.stack(pred)))
    return DavisReport(summarize_davis(objects), objects)


def _write_summary(out: Path, summary: dict[str, Any]) -> None:
    atomic_write(out / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")


def _start_run(
    out_dir: str | os.PathLike,
    overwrite: bool,
    config: PropagationConfig,
    frame_size: FrameSize,
    features: FeatureSource,
    **extra: Any,
) -> tuple[Path, dict[str, Any]]:
    """Create the results folder and record the run's settings in ``settings.json``.

    Resuming into a folder whose predictions were made with other settings would mix two runs,
    so that is refused unless ``overwrite`` (which recomputes everything).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = {"propagation": asdict(config), "frame_size": asdict(frame_size), "patch_size": features.patch_size}
    settings.update(extra)
    record = out / SETTINGS_FILE
    if record.is_file() and not overwrite:
        previous = json.loads(record.read_text())
        if previous != json.loads(json.dumps(settings)):
            changed = sorted(k for k in settings.keys() | previous.keys() if previous.get(k) != settings.get(k))
            raise ValueError(
                f"{out} holds predictions made with other settings (changed: {', '.join(changed)}); "
                "pass --overwrite (overwrite=True) to recompute them, or choose another output folder"
            )
    atomic_write(record, json.dumps(settings, indent=2) + "\n")
    return out, settings


def evaluate_davis(
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    features: FeatureSource,
    *,
    config: PropagationConfig | None = None,
    frame_size: FrameSize | None = None,
    split: str = "val",
    resolution: str = "480p",
    sequences: list[str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    model_name: str | None = None,
) -> dict[str, Any]:
    """Propagate DAVIS 2017 first-frame masks with ``features``, write the results folder and score it.

    Args:
        data_root: the DAVIS root.
        out_dir: the results folder (created; reruns skip finished sequences).
        features: a feature source, e.g. ``ModelFeatures(rsp_zoo.load("vit_s16_k400"))``.
        config: propagation settings (default: the paper's DAVIS preset).
        frame_size: frame resizing (default: 480 short side, width floored to a multiple of 64).
        split, resolution, sequences: which data (see :func:`rsp_zoo.eval.datasets.load_davis`).
        overwrite: recompute sequences whose predictions are already on disk.
        progress: show a progress bar.
        model_name: recorded in the summary.

    Returns:
        The summary written to ``summary.json``: ``global`` (``J&F-Mean``, ``J-Mean``, ... as the
        official evaluator names them), ``per_sequence``, ``settings`` and ``run`` (timings).
    """
    config = config or labelprop.PRESETS["davis"]
    frame_size = frame_size or FrameSize(480, "floor64")
    seqs = load_davis(data_root, split=split, resolution=resolution, sequences=sequences)
    out, settings = _start_run(out_dir, overwrite, config, frame_size, features, model=model_name)
    info = _predict_segmentation(
        seqs, out, features, config, frame_size, overwrite=overwrite, progress=progress, desc="DAVIS"
    )
    report = score_davis(data_root, out, split=split, resolution=resolution, sequences=[s.name for s in seqs])
    report.write_tables(out, split)
    summary = {
        "benchmark": "davis2017",
        "split": split,
        "model": model_name,
        "global": report.summary,
        "per_sequence": report.per_sequence(),
        "settings": settings,
        "run": info.as_dict(),
    }
    _write_summary(out, summary)
    return summary


# ---------------------------------------------------------------------------------------------- VIP


def evaluate_vip(
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    features: FeatureSource,
    *,
    config: PropagationConfig | None = None,
    frame_size: FrameSize | None = None,
    split: str = "val",
    sequences: list[str] | None = None,
    num_classes: int = VIP_NUM_CLASSES,
    overwrite: bool = False,
    progress: bool = True,
    model_name: str | None = None,
) -> dict[str, Any]:
    """Propagate VIP part labels, write the predictions and score mIoU from one confusion matrix.

    Frame 0 of each video is given and not scored; every later frame counts. The default frame
    size (560 short side, width a multiple of the patch) is this package's choice (the paper does
    not state VIP's); pass ``frame_size`` to change it. Other arguments as :func:`evaluate_davis`.

    Returns:
        The summary: ``global`` holds ``mIoU`` and the per-class ``IoU``.
    """
    config = config or labelprop.PRESETS["vip"]
    frame_size = frame_size or FrameSize(560, "full")
    seqs = load_vip(data_root, split=split, sequences=sequences)
    out, settings = _start_run(
        out_dir, overwrite, config, frame_size, features, model=model_name, num_classes=num_classes
    )
    info = _predict_segmentation(
        seqs, out, features, config, frame_size, overwrite=overwrite, progress=progress, desc="VIP"
    )
    total = np.zeros((num_classes, num_classes), dtype=np.int64)
    rows = []
    for seq in seqs:
        conf = np.zeros_like(total)
        for gt_path, pred_path in list(zip(seq.annotations, _prediction_paths(seq, out), strict=True))[1:]:
            conf += confusion_matrix(read_label_map(gt_path), read_label_map(pred_path), num_classes)
        total += conf
        rows.append({"Sequence": seq.name, "mIoU": mean_iou(conf)[0]})
    miou, per_class = mean_iou(total)
    _write_rows(out / "per-sequence.csv", rows)
    summary = {
        "benchmark": "vip",
        "split": split,
        "model": model_name,
        "global": {"mIoU": miou, "IoU": [None if np.isnan(v) else float(v) for v in per_class]},
        "per_sequence": {r["Sequence"]: {"mIoU": r["mIoU"]} for r in rows},
        "settings": settings,
        "run": info.as_dict(),
    }
    _write_summary(out, summary)
    return summary


def _write_rows(path: Path, rows: list[dict[str, Any]]) -> None:
    _write_csv(path, list(rows[0]) if rows else ["Sequence"], [list(r.values()) for r in rows])


# ---------------------------------------------------------------------------------------------- JHMDB


def _to_resized(points: np.ndarray, src: tuple[int, int], dst: tuple[int, int]) -> np.ndarray:
    """Pixel (x, y) (pixel centres at integers) from an (H, W) image to a resized (H', W') one."""
    scale = np.array([dst[1] / src[1], dst[0] / src[0]])
    return np.where(points >= 0, (points + 0.5) * scale - 0.5, -1.0)


def _track_joints(
    seq: VideoSequence,
    features: FeatureSource,
    config: PropagationConfig,
    frame_size: FrameSize,
    info: RunInfo,
    sigma: float,
    decode_topk: int,
) -> np.ndarray:
    """(T, J, 2) predicted joints in original pixels; frame 0 is the ground truth."""
    frames = [read_frame(p) for p in seq.frames]
    original = frames[0].shape[:2]
    feats = _encode(features, frames, frame_size, info)
    patch = features.patch_size
    grid = tuple(feats.shape[1:3])
    resized = (grid[0] * patch, grid[1] * patch)
    first = seq.keypoints[0]
    on_grid = np.where(first >= 0, (_to_resized(first, original, resized) + 0.5) / patch - 0.5, -1.0)
    labels0 = labelprop.gaussian_heatmaps(on_grid, grid, sigma)
    soft = _propagate(feats, labels0, config, info)
    preds = [first]
    for s in soft:
        heat = F.interpolate(s.permute(2, 0, 1)[None, 1:].float(), scale_factor=patch, mode="bilinear")[0]
        xy = labelprop.decode_keypoints(heat, decode_topk).cpu().numpy().astype(np.float64)
        preds.append(_to_resized(xy, resized, original))
    return np.stack(preds)


def evaluate_jhmdb(
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    features: FeatureSource,
    *,
    config: PropagationConfig | None = None,
    frame_size: FrameSize | None = None,
    split: int = 1,
    sequences: list[str] | None = None,
    sigma: float = 0.5,
    decode_topk: int = 3,
    thresholds: Sequence[float] = (0.1, 0.2),
    overwrite: bool = False,
    progress: bool = True,
    model_name: str | None = None,
) -> dict[str, Any]:
    """Propagate JHMDB's 15 joints as Gaussian heatmaps and score PCK (CRW/UVC protocol).

    Frames are resized to 320x320 by default; each joint is a Gaussian (``sigma`` in patch units)
    on the patch grid plus a background channel; after propagation each joint decodes to the
    weighted mean of its ``decode_topk`` strongest pixels of the bilinearly upsampled heatmap.
    PCK pools all frames but the first, threshold ``alpha * 0.6 * diagonal`` of the true joints'
    box. Predictions go to ``<out>/<action>/<video>/keypoints.npy`` (T, 15, 2).
    """
    config = config or labelprop.PRESETS["jhmdb"]
    frame_size = frame_size or FrameSize(320, "square")
    seqs = load_jhmdb(data_root, split=split, sequences=sequences)
    out, settings = _start_run(
        out_dir, overwrite, config, frame_size, features, model=model_name, sigma=sigma, decode_topk=decode_topk
    )
    info = RunInfo()
    info.track(seqs, "JHMDB", progress)
    preds, truths, rows = [], [], []
    for seq in seqs:
        path = out / seq.name / "keypoints.npy"
        if not overwrite and path.is_file():
            pred = np.load(path, allow_pickle=False)
            info.skipped.append(seq.name)
            info.advance(len(seq))
        else:
            pred = _track_joints(seq, features, config, frame_size, info, sigma, decode_topk)
            atomic_write(path, functools.partial(np.save, arr=pred))
            info.computed.append(seq.name)
        if pred.shape != seq.keypoints.shape:
            raise DatasetError(
                f"{path} holds {pred.shape} joints, the video {seq.keypoints.shape}; rerun with --overwrite"
            )
        preds.append(pred[1:])
        truths.append(seq.keypoints[1:])
        rows.append({"Sequence": seq.name, **pck(pred[1:], seq.keypoints[1:], thresholds)})
    info.close()
    scores = pck(np.concatenate(preds), np.concatenate(truths), thresholds)
    _write_rows(out / "per-sequence.csv", rows)
    summary = {
        "benchmark": "jhmdb",
        "split": split,
        "model": model_name,
        "global": scores,
        "per_sequence": {r["Sequence"]: {k: v for k, v in r.items() if k != "Sequence"} for r in rows},
        "settings": settings,
        "run": info.as_dict(),
    }
    _write_summary(out, summary)
    return summary
