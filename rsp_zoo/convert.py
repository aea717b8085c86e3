"""Safe import of the authors' release checkpoints (SPEC: Optimisation, "Released checkpoints").

Their ``.pth`` files are pickles of a dict: the full pre-training state under ``model`` (encoder,
decoder, posterior, prior) plus ``optimizer``, ``epoch``, ``scaler`` and ``args`` (an
``argparse.Namespace``). They are read with ``torch.load(weights_only=True)``, which only
rebuilds tensors and plain containers (and, allowed here, ``argparse.Namespace``): a pickle that
would run code is refused before anything runs. The encoder keys already follow timm's names;
the pre-training-only keys are dropped by an explicit list, and the rest must fit the timm model
exactly.
"""

from __future__ import annotations

import argparse
import math
import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import timm
import torch

from .errors import CheckpointError
from .registry import model_info

# Pre-training-only parts of the RSP model (SPEC): the decoder, its [MASK] token, posterior and prior
# (``mae_decoder_``: the separate MAE decoder of that ablation, in checkpoints of training/pretrain.py).
PRETRAINING_ONLY_PREFIXES = ("decoder_", "mae_decoder_", "mask_token", "to_posterior.", "to_prior.")
# Keys every encoder has; without them the architecture cannot even be read from the file.
REQUIRED_ENCODER_KEYS = (
    "cls_token",
    "pos_embed",
    "patch_embed.proj.weight",
    "patch_embed.proj.bias",
    "blocks.0.attn.qkv.weight",
    "blocks.0.mlp.fc1.weight",
    "norm.weight",
    "norm.bias",
)
# ViT sizes by width: (name, heads, depth) as in timm's vit_*_patch16_224.
_VIT_SIZES = {192: ("tiny", 3, 12), 384: ("small", 6, 12), 768: ("base", 12, 12), 1024: ("large", 16, 24)}
_ARGS_MODEL_RE = re.compile(r"vit_(tiny|small|base|large|huge)_patch(\d+)")


def read_release(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint without running code; returns a dict with at least ``model`` (a state dict).

    A flat state dict (tensors at the top level) is accepted as ``{"model": it}``.

    Raises:
        CheckpointError: the file is not a torch checkpoint, needs code to unpickle (the globals
            it asks for are named), or has no state dict.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        unsafe = _unsafe_globals(path)
        if not unsafe:
            raise CheckpointError(
                f"{path} is not a readable torch checkpoint ({_unpickler_reason(err)}); "
                "is it the authors' .pth file, complete (not a partial download)?"
            ) from err
        raise CheckpointError(
            f"refused to load {path}: it needs {', '.join(unsafe)} to unpickle, which could run code. "
            "Only checkpoints holding tensors, plain containers and argparse.Namespace are read."
        ) from err
    except (RuntimeError, EOFError, OSError, ValueError) as err:
        raise CheckpointError(f"{path} is not a readable torch checkpoint ({err})") from err
    if isinstance(checkpoint, Mapping) and isinstance(checkpoint.get("model"), Mapping):
        return dict(checkpoint)
    if isinstance(checkpoint, Mapping) and checkpoint and all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        return {"model": dict(checkpoint)}
    keys = sorted(checkpoint)[:10] if isinstance(checkpoint, Mapping) else type(checkpoint).__name__
    raise CheckpointError(f"{path} holds no state dict under 'model' (found {keys})")


def _unpickler_reason(err: Exception) -> str:
    # torch's message wraps the cause in advice to retry with weights_only=False, which would run
    # the file's code: show the cause alone.
    text = str(err)
    if "WeightsUnpickler error:" in text:
        return text.split("WeightsUnpickler error:", 1)[1].split("Check the documentation", 1)[0].strip()
    return text.splitlines()[0] if text else type(err).__name__


def _unsafe_globals(path: Path) -> list[str]:
    """Globals a checkpoint's pickle would import (read without unpickling); [] if it cannot be parsed."""
    try:
        names = torch.serialization.get_unsafe_globals_in_checkpoint(path)
    except Exception:  # not a parseable torch file: reported as unreadable instead
        return []
    return [n for n in names if n != "argparse.Namespace"]


def encoder_state_dict(state_dict: Mapping[str, Any]) -> dict[str, torch.Tensor]:
    """The encoder's timm-keyed tensors of an RSP state dict, pre-training-only keys dropped.

    Raises:
        CheckpointError: a value is not a tensor, or the encoder keys are missing (named).
    """
    keys = list(state_dict)
    if keys and all(k.startswith("module.") for k in keys):  # saved from a DistributedDataParallel wrapper
        state_dict = {k[len("module.") :]: v for k, v in state_dict.items()}
    encoder = {k: v for k, v in state_dict.items() if not k.startswith(PRETRAINING_ONLY_PREFIXES)}
    not_tensors = [k for k, v in encoder.items() if not isinstance(v, torch.Tensor)]
    if not_tensors:
        raise CheckpointError(f"state dict entries {not_tensors[:5]} are not tensors")
    missing = [k for k in REQUIRED_ENCODER_KEYS if k not in encoder]
    if missing:
        raise CheckpointError(f"the checkpoint lacks the encoder keys {missing}: it is not an RSP/timm ViT encoder")
    return encoder


def architecture_from_args(args: Any) -> str | None:
    """timm architecture named by a release's ``args.model``: ``rsp_vit_small_patch16`` -> ``vit_small_patch16_224``."""
    model = getattr(args, "model", None) if not isinstance(args, Mapping) else args.get("model")
    match = _ARGS_MODEL_RE.search(model) if isinstance(model, str) else None
    if match is None:
        return None
    arch = f"vit_{match.group(1)}_patch{match.group(2)}_224"
    return arch if timm.is_model(arch) else None


def infer_architecture(state_dict: Mapping[str, Any], architecture: str | None = None) -> tuple[str, dict[str, Any]]:
    """timm architecture and kwargs that fit a ViT encoder's tensors.

    Args:
        state_dict: encoder tensors keyed by timm names, or their shapes (sequences of ints).
        architecture: the architecture if known (``args.model``, file metadata); else chosen by width.

    Returns:
        (architecture, kwargs such as ``img_size``/``depth`` where they differ from its defaults).
    """
    shapes = {k: tuple(v) if isinstance(v, (tuple, list)) else tuple(v.shape) for k, v in state_dict.items()}
    missing = [k for k in REQUIRED_ENCODER_KEYS if k not in shapes]
    if missing:
        raise CheckpointError(f"the weights lack the encoder keys {missing}")
    dim, patch = shapes["cls_token"][-1], shapes["patch_embed.proj.weight"][-1]
    depth = 1 + max(int(k.split(".")[1]) for k in shapes if k.startswith("blocks."))
    grid = math.isqrt(shapes["pos_embed"][1] - 1)
    if grid * grid != shapes["pos_embed"][1] - 1:
        raise CheckpointError(f"pos_embed {shapes['pos_embed']} is not [CLS] + a square grid")
    size = _VIT_SIZES.get(dim)
    if architecture is None:
        if size is None:
            raise CheckpointError(f"no standard ViT has width {dim}; known widths {sorted(_VIT_SIZES)}")
        architecture = f"vit_{size[0]}_patch{patch}_224"
        if not timm.is_model(architecture):
            architecture = f"vit_{size[0]}_patch16_224"
    kwargs: dict[str, Any] = {}
    if f"patch{patch}_" not in architecture:
        kwargs["patch_size"] = patch
    if grid * patch != 224:
        kwargs["img_size"] = grid * patch
    if size is not None and depth != size[2]:
        kwargs["depth"] = depth
    mlp_ratio = shapes["blocks.0.mlp.fc1.weight"][0] / dim
    if mlp_ratio != 4:
        kwargs["mlp_ratio"] = mlp_ratio
    return architecture, kwargs


def import_release(name: str, pth_file: str | Path) -> Path:
    """Import an authors' release checkpoint of a registry model into the zoo cache.

    The encoder is mapped onto the model's timm architecture with a strict load (a missing or
    unexpected key is an error), then written as safetensors through ``hub.store_weights``.

    Args:
        name: the registry model the file is the release of (e.g. ``vit_s16_k400``).
        pth_file: the downloaded release file.

    Returns:
        The safetensors file written into the cache (its name is its sha256).

    Raises:
        CheckpointError: unsafe or malformed file, or one that does not fit the architecture.
        ChecksumError: the manifest records other weights for this model.
    """
    from . import hub
    from .factory import create_encoder

    entry = model_info(name)
    checkpoint = read_release(pth_file)
    encoder = encoder_state_dict(checkpoint["model"])
    named = architecture_from_args(checkpoint.get("args"))
    if named is not None and named != entry["architecture"]:
        raise CheckpointError(
            f"{pth_file} is a {named} checkpoint (args.model), but {entry['name']} is a {entry['architecture']}"
        )
    model = create_encoder(entry)
    try:
        result = model.load_state_dict(encoder, strict=False)
    except RuntimeError as err:  # shape mismatches
        raise CheckpointError(f"{pth_file} does not fit {entry['architecture']}: {err}") from err
    if result.missing_keys or result.unexpected_keys:
        raise CheckpointError(
            f"{pth_file} does not fit {entry['architecture']}: missing encoder keys {result.missing_keys}, "
            f"unexpected keys {result.unexpected_keys}"
        )
    args = checkpoint.get("args")
    provenance = {
        "imported_from": str(Path(pth_file).resolve()),
        "source_sha256": hub.sha256_file(pth_file),
        "epoch": checkpoint.get("epoch") if isinstance(checkpoint.get("epoch"), (int, float)) else None,
        "args_model": getattr(args, "model", None),
    }
    metadata = {"format": "pt", "architecture": entry["architecture"]}
    path, _, _ = hub.store_weights(entry["name"], model.state_dict(), metadata=metadata, provenance=provenance)
    return path
