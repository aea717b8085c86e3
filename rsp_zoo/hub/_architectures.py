"""timm architecture names and the architecture kwargs a manifest entry or a weights file may set.

Torch-free (``rsp-zoo list`` checks entries with it): ``registry`` validates manifests with it and
``convert`` the records of weights files, so both use one list.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from typing import Any

# A timm architecture name: no "hf-hub:" / "local-dir:" prefix, no ".tag" (those make timm fetch or pick weights).
ARCHITECTURE_RE = re.compile(r"[a-z][a-z0-9_]*")

# timm's plain ViT sizes by name: (width, heads, depth), as in vit_<size>_patch16_224.
VIT_SIZES: dict[str, tuple[int, int, int]] = {
    "tiny": (192, 3, 12),
    "small": (384, 6, 12),
    "base": (768, 12, 12),
    "large": (1024, 16, 24),
}


def is_positive_int(value: Any) -> bool:
    """An int above 0, not a bool."""
    return isinstance(value, int) and not isinstance(value, bool) and value > 0


def is_number(value: Any) -> bool:
    """An int or a float, not a bool and not NaN."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value == value  # not NaN


def _flag(value: Any) -> bool:
    return isinstance(value, bool)


def _image_size(value: Any) -> bool:
    pair = isinstance(value, (list, tuple)) and len(value) == 2 and all(is_positive_int(v) for v in value)
    return is_positive_int(value) or pair


# The timm VisionTransformer kwargs an entry or a weights file may set, each with its check and the words
# for it: they shape the network and nothing else. Anything naming a weights source (pretrained_cfg,
# pretrained_cfg_overlay, checkpoint_path, ...) would let the entry choose other weights, or run a pickle.
ARCHITECTURE_KWARGS: dict[str, tuple[Callable[[Any], bool], str]] = {
    "img_size": (_image_size, "a positive int or [H, W]"),
    "patch_size": (is_positive_int, "a positive int"),
    "in_chans": (is_positive_int, "a positive int"),
    "embed_dim": (is_positive_int, "a positive int"),
    "depth": (is_positive_int, "a positive int"),
    "num_heads": (is_positive_int, "a positive int"),
    "mlp_ratio": (lambda v: is_number(v) and v > 0, "a positive number"),
    "qkv_bias": (_flag, "true or false"),
    "qk_norm": (_flag, "true or false"),
    "init_values": (lambda v: v is None or is_number(v), "a number or null"),
    "class_token": (_flag, "true or false"),
    "reg_tokens": (lambda v: v == 0 or is_positive_int(v), "an int >= 0"),
    "no_embed_class": (_flag, "true or false"),
    "pos_embed": (lambda v: v in ("learn", "none", ""), "'learn', 'none' or ''"),
    "pre_norm": (_flag, "true or false"),
    "final_norm": (_flag, "true or false"),
    "fc_norm": (lambda v: v is None or _flag(v), "true, false or null"),
    "global_pool": (lambda v: v in ("", "avg", "avgmax", "max", "token", "map"), "'token', 'avg', 'max', ..."),
    "dynamic_img_size": (_flag, "true or false"),
    "dynamic_img_pad": (_flag, "true or false"),
}


def model_kwargs_problem(kwargs: Mapping[str, Any]) -> str | None:
    """What is wrong with a set of timm kwargs (not architecture kwargs, or a bad value); None when nothing is."""
    refused = sorted(str(k) for k in set(kwargs) - set(ARCHITECTURE_KWARGS))
    if refused:
        return (
            f"sets the model kwargs {refused}, which are not architecture kwargs "
            f"(allowed: {', '.join(sorted(ARCHITECTURE_KWARGS))})"
        )
    for key, value in kwargs.items():
        check, words = ARCHITECTURE_KWARGS[key]
        if not check(value):
            return f"sets the model kwarg {key!r} to {value!r}; it must be {words}"
    return None
