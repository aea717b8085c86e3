"""The per-video pipeline of label propagation: resize and normalise frames, encode them, propagate labels.

Frames are resized as the authors' DAVIS script (derived from DINO's) does (:class:`FrameSize`),
normalised with that script's statistics, encoded in batches by a feature source (e.g.
:class:`ModelFeatures` over a timm ViT), and frame 0's labels carried through the video by
:func:`rsp_zoo.eval.labelprop.iter_propagate` (:class:`Propagator`, which also times both stages).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from rsp_zoo.data._features import extract_features
from rsp_zoo.data._preprocessing import normalize
from rsp_zoo.errors import WeightsUnavailableError
from rsp_zoo.eval import labelprop
from rsp_zoo.eval.labelprop import PropagationConfig
from rsp_zoo.hub._registry import IMAGENET_MEAN

# The authors' DAVIS script normalises with 0.228, not ImageNet's 0.229, for the red channel.
DAVIS_MEAN = IMAGENET_MEAN
DAVIS_STD = (0.228, 0.224, 0.225)
WIDTH_MODES = ("floor64", "full", "square")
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

    from rsp_zoo.hub._factory import load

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
class Propagator:
    """Encodes videos and propagates their first-frame labels, timing both and counting frames.

    Attributes:
        features: the feature source.
        config: propagation hyperparameters.
        frame_size: how frames are resized before the encoder.
        on_frame: called once per frame done (frame 0 included), e.g. a progress bar's ``update``.
        feature_seconds, propagation_seconds: time spent so far in each stage.
        frames: frames propagated so far (frame 0 of each video is given, not counted).
    """

    features: FeatureSource
    config: PropagationConfig
    frame_size: FrameSize
    on_frame: Callable[[int], object] = lambda count: None
    feature_seconds: float = 0.0
    propagation_seconds: float = 0.0
    frames: int = 0

    @property
    def patch_size(self) -> int:
        return int(self.features.patch_size)

    def encode(self, frames: list[np.ndarray]) -> torch.Tensor:
        """(T, h, w, D) features of a video; frames are normalised a chunk at a time to bound host memory."""
        size = self.frame_size.resolve(*frames[0].shape[:2], self.patch_size)
        start = time.perf_counter()
        feats = torch.cat(
            [self.features(prepare_frames(frames[i : i + _CHUNK], size)) for i in range(0, len(frames), _CHUNK)]
        )
        self.feature_seconds += time.perf_counter() - start
        return feats

    def propagate(self, feats: torch.Tensor, first_labels: torch.Tensor) -> list[torch.Tensor]:
        """(h, w, K) soft labels of frames 1..T-1 from frame 0's ``first_labels`` on the patch grid."""
        start = time.perf_counter()
        self.on_frame(1)  # frame 0: given
        soft = []
        for frame in labelprop.iter_propagate(feats, first_labels.to(feats.device), self.config):
            soft.append(frame)
            self.on_frame(1)
        self.propagation_seconds += time.perf_counter() - start
        self.frames += len(soft)
        return soft
