"""The one feature function downstream code needs: [CLS], a patch-token grid, chosen layers."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from timm.models.vision_transformer import VisionTransformer


@dataclass
class Features:
    """Encoder outputs after the final LayerNorm.

    cls: (B, D) [CLS] embedding, the representation robot policies use.
    patch_grid: (B, h, w, D) patch tokens on the patch grid, for dense tasks.
    intermediates: {layer index: (B, h, w, D)} for the requested blocks (normalised by the final
        norm when ``norm=True`` was asked).
    """

    cls: torch.Tensor
    patch_grid: torch.Tensor
    intermediates: dict[int, torch.Tensor] = field(default_factory=dict)


def extract_features(
    model: VisionTransformer,
    images: torch.Tensor,
    *,
    layers: list[int] | None = None,
    norm_intermediates: bool = True,
) -> Features:
    """Run the encoder on a normalised (B, 3, H, W) batch; H and W multiples of the patch size.

    Position embeddings are interpolated (bicubic) for sizes other than the training size.
    """
    patch = model.patch_embed.patch_size[0]
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"expected a (B, 3, H, W) batch, got shape {tuple(images.shape)}")
    if images.shape[-2] % patch or images.shape[-1] % patch:
        raise ValueError(f"image size {tuple(images.shape[-2:])} is not a multiple of the patch size {patch}")
    grid = (images.shape[-2] // patch, images.shape[-1] // patch)
    if layers:
        final, inter = model.forward_intermediates(images, indices=layers, norm=norm_intermediates, output_fmt="NCHW")
        intermediates = {i: t.permute(0, 2, 3, 1) for i, t in zip(layers, inter, strict=True)}
    else:
        final, intermediates = model.forward_features(images), {}
    prefix = model.num_prefix_tokens
    return Features(
        cls=final[:, 0],
        patch_grid=final[:, prefix:].reshape(final.shape[0], *grid, final.shape[-1]),
        intermediates=intermediates,
    )
