"""Encoder features for downstream code: [CLS], a patch-token grid, chosen layers."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from timm.models.vision_transformer import VisionTransformer

# The names of what an encoder gives, the same wherever a caller picks one (``embed --output``, the
# Gymnasium wrappers' ``output=``); each caller offers the ones that fit it.
OUTPUTS = {
    "cls": "the [CLS] embedding after the final norm, (D,)",
    "patch": "the patch tokens in raster order, (h*w, D)",
    "grid": "the patch tokens on their grid, (h, w, D)",
    "tokens": "the final sequence, [CLS] first, then the patch tokens, (1 + h*w, D)",
}


@dataclass
class Features:
    """Encoder outputs.

    cls: (B, D) [CLS] embedding after the final LayerNorm, the representation robot policies use.
    patch_grid: (B, h, w, D) patch tokens after the final LayerNorm on the patch grid, for dense
        tasks (label propagation).
    intermediates: {block index (0-based): (B, h, w, D)} patch tokens of the requested blocks,
        passed through the final norm when ``norm_intermediates=True``.
    """

    cls: torch.Tensor
    patch_grid: torch.Tensor
    intermediates: dict[int, torch.Tensor] = field(default_factory=dict)


def _check_images(model: VisionTransformer, images: torch.Tensor) -> tuple[int, int]:
    patch_h, patch_w = model.patch_embed.patch_size
    if not isinstance(images, torch.Tensor):
        raise ValueError(f"expected a tensor batch (use rsp_zoo.preprocess(model)), got {type(images).__name__}")
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected a (B, 3, H, W) batch with 3 (RGB) channels, got shape {tuple(images.shape)}")
    if images.shape[0] == 0:
        raise ValueError(f"got an empty batch (shape {tuple(images.shape)}): pass at least one image")
    if not images.is_floating_point():
        raise ValueError(f"expected a normalised float batch, got dtype {images.dtype} (use rsp_zoo.preprocess(model))")
    height, width = images.shape[-2:]
    if height < patch_h or width < patch_w:
        raise ValueError(f"image size {height}x{width} is smaller than one {patch_h}x{patch_w} patch")
    if height % patch_h or width % patch_w:
        raise ValueError(
            f"image size {height}x{width} is not a multiple of the patch size {patch_h}: "
            f"resize or crop to {height // patch_h * patch_h}x{width // patch_w * patch_w}"
        )
    expected = tuple(model.patch_embed.img_size)
    if not getattr(model, "dynamic_img_size", False) and (height, width) != expected:
        raise ValueError(
            f"this model was built for {expected[0]}x{expected[1]} inputs only: load it with "
            f"rsp_zoo.load(...) (dynamic image size) to use {height}x{width}"
        )
    if not torch.isfinite(images).all():
        raise ValueError("the images contain NaN or infinite values")
    return height // patch_h, width // patch_w


def _layer_indices(model: VisionTransformer, layers: Sequence[int]) -> list[int]:
    depth = len(model.blocks)
    bad = [i for i in layers if not isinstance(i, int) or not -depth <= i < depth]
    if bad:
        raise ValueError(f"layers {bad} out of range: the model has blocks 0..{depth - 1} (or -{depth}..-1)")
    return sorted({i % depth for i in layers})


def extract_features(
    model: VisionTransformer,
    images: torch.Tensor,
    *,
    layers: Sequence[int] | None = None,
    norm_intermediates: bool = True,
) -> Features:
    """Run the encoder on a normalised (B, 3, H, W) batch (from :func:`rsp_zoo.preprocess`).

    Any H and W that are multiples of the patch size work: the position table is interpolated
    (bicubic) for sizes other than the training size. The batch is moved to the model's device
    and dtype. Gradients follow the caller's mode: wrap in ``torch.inference_mode()`` for frozen
    features.

    Args:
        model: a timm ViT from :func:`rsp_zoo.load`.
        images: the normalised batch.
        layers: block indices (0-based; negative counts from the end) whose patch tokens to return
            as well; built on timm's ``forward_intermediates``.
        norm_intermediates: apply the final LayerNorm to the intermediate tokens.

    Returns:
        :class:`Features` with ``cls`` (B, D), ``patch_grid`` (B, h, w, D) and ``intermediates``.

    Raises:
        ValueError: wrong shape, channel count, dtype, size (smaller than or not a multiple of the
            patch), NaN/inf, or a layer index out of range.
    """
    grid = _check_images(model, images)
    param = next(model.parameters())
    images = images.to(device=param.device, dtype=param.dtype)
    intermediates: dict[int, torch.Tensor] = {}
    if layers:
        indices = _layer_indices(model, layers)
        # forward_intermediates returns the blocks in depth order, whatever the order asked.
        final, inter = model.forward_intermediates(images, indices=indices, norm=norm_intermediates, output_fmt="NCHW")
        intermediates = {i: t.permute(0, 2, 3, 1) for i, t in zip(indices, inter, strict=True)}
    else:
        final = model.forward_features(images)
    prefix = model.num_prefix_tokens
    return Features(
        cls=final[:, 0],
        patch_grid=final[:, prefix:].reshape(final.shape[0], *grid, final.shape[-1]),
        intermediates=intermediates,
    )
