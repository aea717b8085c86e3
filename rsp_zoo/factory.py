"""``load()``: a registry entry (or a local file) becomes a timm VisionTransformer.

The entry's preprocessing travels with the model as ``model.pretrained_cfg`` (timm's way), so
``timm.data.resolve_model_data_config(model)`` and :func:`rsp_zoo.preprocess` agree.
Weight files are resolved by ``hub.py`` alone.
"""

from __future__ import annotations

from typing import Any

import timm
import torch
from timm.models.vision_transformer import VisionTransformer

from .pos_embed import sincos_2d
from .registry import model_info


def pretrained_cfg_from_entry(entry: dict[str, Any]) -> dict[str, Any]:
    """The timm ``pretrained_cfg`` fields that carry an entry's preprocessing."""
    return {
        "architecture": entry["architecture"],
        "tag": entry.get("name"),
        "input_size": tuple(entry["input_size"]),
        "mean": tuple(entry["mean"]),
        "std": tuple(entry["std"]),
        "interpolation": entry["interpolation"],
        "crop_pct": float(entry["crop_pct"]),
        "crop_mode": entry["crop_mode"],
        "num_classes": 0,
        "license": entry["license"],
    }


def fixed_sincos_pos_embed_(model: VisionTransformer) -> None:
    """Overwrite ``model.pos_embed`` with the MAE-layout fixed sin-cos table (SPEC: Encoder)."""
    grid_h, grid_w = model.patch_embed.grid_size
    table = sincos_2d(model.embed_dim, grid_h, grid_w, cls_token=model.num_prefix_tokens > 0)
    with torch.no_grad():
        model.pos_embed.copy_(table.to(model.pos_embed.dtype))


def create_encoder(entry: dict[str, Any], **timm_kwargs: Any) -> VisionTransformer:
    """Build the entry's timm ViT with random weights and the fixed sin-cos position table."""
    kwargs = {"num_classes": 0, "dynamic_img_size": True, **entry["model_kwargs"], **timm_kwargs}
    model = timm.create_model(
        entry["architecture"], pretrained=False, pretrained_cfg_overlay=pretrained_cfg_from_entry(entry), **kwargs
    )
    if not isinstance(model, VisionTransformer):
        raise ValueError(f"architecture {entry['architecture']!r} is not a timm VisionTransformer")
    fixed_sincos_pos_embed_(model)
    return model


def load(
    name_or_path: str,
    *,
    pretrained: bool = True,
    device: str | torch.device | None = None,
    **timm_kwargs: Any,
) -> VisionTransformer:
    """Load an RSP encoder as a timm ``VisionTransformer`` in eval mode.

    Args:
        name_or_path: a registry name or alias (``rsp_zoo.list_models()``).
        pretrained: load the verified weights; False gives the architecture with random weights
            and the fixed sin-cos position embedding.
        device: where to put the model (default: CPU).
        **timm_kwargs: passed to ``timm.create_model`` (e.g. ``img_size``).
    """
    entry = model_info(name_or_path)
    model = create_encoder(entry, **timm_kwargs)
    if pretrained:
        raise NotImplementedError("pretrained weights: see hub.py (in progress)")
    return model.to(device or "cpu").eval()
