"""Pure conversion of checkpoints into timm encoder state dicts, read without running code.

The authors' release ``.pth`` files (paper Sec. 4, "Implementation details") are pickles of a
dict: the full pre-training state under ``model`` (encoder, decoder, posterior, prior) plus
``optimizer``, ``epoch``, ``scaler`` and ``args`` (an ``argparse.Namespace``). They are read with
``torch.load(weights_only=True)``, which rebuilds only tensors and plain containers (and, allowed
here, ``argparse.Namespace``). Safetensors files have their header checked here before the
library parses them, so every broken file gives one clear sentence. The encoder keys already
follow timm's names; the pre-training-only keys are dropped by an explicit list.

Nothing here builds a model or writes a file: ``factory`` builds, ``weights`` stores.
"""

from __future__ import annotations

import argparse
import errno
import json
import math
import os
import pickle
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import timm
import torch

from rsp_zoo.errors import CheckpointError
from rsp_zoo.hub._architectures import VIT_SIZES, model_kwargs_problem

# Pre-training-only parts of the RSP model (paper Sec. 3): the decoder, its [MASK] token, posterior
# and prior (``mae_decoder_``: the separate MAE decoder of that ablation, in training/pretrain.py checkpoints).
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
# Kwargs a weights file may record (safetensors metadata, a Hub config.json, a trainer's model_config):
# those its tensors show, which must agree with them, and the head count, which no shape shows.
SHAPE_KWARGS = ("img_size", "patch_size", "in_chans", "embed_dim", "depth", "mlp_ratio", "qkv_bias")
RECORDED_KWARGS = (*SHAPE_KWARGS, "num_heads")
# Kwargs a record may repeat only with the value the zoo builds its encoders with (the first; any listed).
_AS_BUILT: dict[str, tuple[Any, ...]] = {"global_pool": ("token",), "dynamic_img_size": (True, False)}
_PLAIN_VIT_RE = re.compile(rf"vit_({'|'.join(VIT_SIZES)})_patch(\d+)_(\d+)")
# ViT sizes by width: (name, heads, depth) as in timm's vit_*_patch16_224.
_VIT_SIZES = {width: (size, heads, depth) for size, (width, heads, depth) in VIT_SIZES.items()}
_ARGS_MODEL_RE = re.compile(r"vit_(tiny|small|base|large|huge)_patch(\d+)")
# safetensors dtype codes -> bytes per element.
_DTYPE_BYTES = {
    "BOOL": 1, "U8": 1, "I8": 1, "F8_E5M2": 1, "F8_E4M3": 1, "I16": 2, "U16": 2, "F16": 2, "BF16": 2,
    "I32": 4, "U32": 4, "F32": 4, "I64": 8, "U64": 8, "F64": 8,
}  # fmt: skip
_MAX_HEADER_BYTES = 100 << 20  # the safetensors library's own limit


def require_file(path: str | Path, what: str = "weights file") -> Path:
    """``path`` if it is a readable regular file; else the OSError that says what it is instead."""
    path = Path(path)
    try:
        os.stat(path)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise OSError(errno.ELOOP, f"{what} {path} is a symlink loop: point it at a real file") from None
        if os.path.islink(path):
            raise FileNotFoundError(f"{what} {path} is a broken symlink (to {os.readlink(path)})") from None
        raise FileNotFoundError(f"{what} {path} does not exist") from None
    if path.is_dir():
        raise IsADirectoryError(f"{what} {path} is a directory: name the file inside it")
    if not path.is_file():
        raise CheckpointError(f"{what} {path} is not a regular file")
    return path


def check_model_kwargs(kwargs: Mapping[str, Any], source: str) -> dict[str, Any]:
    """``kwargs`` if each is an architecture kwarg with a valid value (``architectures.ARCHITECTURE_KWARGS``); else
    CheckpointError."""
    problem = model_kwargs_problem(kwargs)
    if problem:
        raise CheckpointError(f"{source} {problem}; remove or fix them in its model_kwargs")
    return dict(kwargs)


def check_finite(tensors: Mapping[str, torch.Tensor], source: str) -> None:
    """Raise CheckpointError naming the first floating-point tensor holding NaN or Inf."""
    for key, value in tensors.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            kind = "NaN" if bool(torch.isnan(value).any()) else "Inf"
            raise CheckpointError(f"{source}: tensor {key!r} is not finite (holds {kind}); these weights are broken")


def _file_kind(head: bytes) -> str | None:
    if head.startswith(b"PK\x03\x04"):
        return "a zip archive (a torch.save checkpoint?)"
    if head[:1] == b"\x80" and head[1:2] in {bytes([n]) for n in range(2, 6)}:
        return "a Python pickle (a torch checkpoint?)"
    return None


def safetensors_header(path: str | Path) -> dict[str, Any]:
    """The JSON header of a safetensors file, its tensor offsets checked against the file size.

    Raises:
        CheckpointError: one sentence saying what is wrong (empty, truncated, not JSON, bad offsets, ...).
    """
    path = require_file(path)
    size = path.stat().st_size
    bad = f"{path} is not a valid safetensors file"
    with open(path, "rb") as handle:
        head = handle.read(8)
        kind = _file_kind(head)
        if kind:
            raise CheckpointError(f"{bad}: it is {kind}; import a .pth with `rsp-zoo import NAME FILE.pth`")
        if len(head) < 8:
            raise CheckpointError(f"{bad}: it has {size} bytes, too few for a header (empty or cut off)")
        length = int.from_bytes(head, "little")
        if length > min(size - 8, _MAX_HEADER_BYTES):
            raise CheckpointError(f"{bad}: its header claims {length} bytes but the file has {size} (truncated?)")
        try:
            header = json.loads(handle.read(length))
        except (UnicodeDecodeError, json.JSONDecodeError) as err:
            raise CheckpointError(f"{bad}: its header is not JSON ({err})") from None
    if not isinstance(header, dict):
        raise CheckpointError(f"{bad}: its header is a JSON {type(header).__name__}, not an object")
    meta = header.get("__metadata__", {})
    if not (isinstance(meta, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in meta.items())):
        raise CheckpointError(f"{bad}: its __metadata__ must map strings to strings, got {str(meta)[:80]}")
    data_bytes, end = size - 8 - length, 0
    for key, info in header.items():
        if key == "__metadata__":
            continue
        shape = info.get("shape") if isinstance(info, dict) else None
        ok = isinstance(info, dict) and info.get("dtype") in _DTYPE_BYTES and isinstance(shape, list)
        ok = ok and all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in shape)
        offsets = info.get("data_offsets") if ok else None
        if not ok or not (isinstance(offsets, list) and len(offsets) == 2 and all(isinstance(v, int) for v in offsets)):
            raise CheckpointError(f"{bad}: tensor {key!r} has a malformed entry {str(info)[:80]}")
        want = math.prod(info["shape"]) * _DTYPE_BYTES[info["dtype"]]
        if offsets[1] - offsets[0] != want or offsets[0] < 0 or offsets[1] > data_bytes:
            raise CheckpointError(
                f"{bad}: tensor {key!r} claims bytes {offsets} of {data_bytes} data bytes (truncated or corrupt)"
            )
        end = max(end, offsets[1])
    if end != data_bytes:
        raise CheckpointError(f"{bad}: its tensors cover {end} of its {data_bytes} data bytes (truncated or padded)")
    return header


def safetensors_shapes(path: str | Path) -> tuple[dict[str, list[int]], dict[str, str]]:
    """(tensor shapes, metadata) of a checked safetensors file, without reading the tensors."""
    header = safetensors_header(path)
    meta = header.pop("__metadata__", None) or {}
    return {k: v["shape"] for k, v in header.items()}, meta


def read_safetensors(path: str | Path) -> dict[str, torch.Tensor]:
    """A checked safetensors file's tensors (CPU). Finiteness is checked where they are used (``check_finite``)."""
    from safetensors.torch import load_file

    safetensors_header(path)
    try:
        tensors = load_file(str(path), device="cpu")
    except Exception as err:  # safetensors has its own error types; the header check caught the usual ones
        raise CheckpointError(f"{path} is not a valid safetensors file ({' '.join(str(err).split())})") from None
    return tensors


def read_release(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint without running code; returns a dict with at least ``model`` (a state dict).

    A flat state dict (tensors at the top level) is accepted as ``{"model": it}``.

    Raises:
        CheckpointError: the file is not a torch checkpoint, needs code to unpickle (the globals
            it asks for are named), or has no state dict.
    """
    path = require_file(path, "checkpoint")
    try:
        with torch.serialization.safe_globals([argparse.Namespace]):
            checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        unsafe = _unsafe_globals(path)
        if not unsafe:
            raise CheckpointError(
                f"{path} is not a readable torch checkpoint ({_torch_reason(err)}); "
                "is it the authors' .pth file, complete (not a partial download)?"
            ) from None
        raise CheckpointError(
            f"refused to load {path}: it needs {', '.join(unsafe)} to unpickle, which could run code. "
            "Only checkpoints holding tensors, plain containers and argparse.Namespace are read."
        ) from None
    except Exception as err:  # torch's unpickler fails on garbage bytes with many types (IndexError, KeyError, ...)
        raise CheckpointError(f"{path} is not a readable torch checkpoint ({_torch_reason(err)})") from None
    if isinstance(checkpoint, Mapping) and isinstance(checkpoint.get("model"), Mapping):
        return dict(checkpoint)
    if isinstance(checkpoint, Mapping) and checkpoint and all(isinstance(v, torch.Tensor) for v in checkpoint.values()):
        return {"model": dict(checkpoint)}
    keys = sorted(map(str, checkpoint))[:10] if isinstance(checkpoint, Mapping) else type(checkpoint).__name__
    raise CheckpointError(f"{path} holds no state dict under 'model' (found {keys})")


def _torch_reason(err: Exception) -> str:
    # torch wraps the cause in advice to retry with weights_only=False, which would run the file's
    # code: keep the cause alone.
    text = str(err)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    text = " ".join(text.split("Check the documentation", 1)[0].split())
    if not text or "weights_only" in text:
        return f"{type(err).__name__}; the file would need code to unpickle, which is refused"
    return text[:300]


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
    not_names = [k for k in keys if not isinstance(k, str)]
    if not_names:
        raise CheckpointError(f"state dict keys {not_names[:5]} are not strings: it is not a model's state dict")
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
    # The authors' args say model=...; training/pretrain.py's args and model_config say arch=...
    get = args.get if isinstance(args, Mapping) else lambda key: getattr(args, key, None)
    model = get("model") or get("arch")
    match = _ARGS_MODEL_RE.search(model) if isinstance(model, str) else None
    if match is None:
        return None
    arch = f"vit_{match.group(1)}_patch{match.group(2)}_224"
    return arch if timm.is_model(arch) else None


def shape_of(value: Any) -> tuple[int, ...]:
    """A tensor's shape, or a shape given as a sequence, as a tuple."""
    return tuple(value) if isinstance(value, (tuple, list)) else tuple(value.shape)


def _shape_table(shapes: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """Tensor shapes keyed by name, checked: string keys, shapes of non-negative ints."""
    table = {}
    for key, value in shapes.items():
        shape = value if isinstance(value, (tuple, list)) else getattr(value, "shape", None)
        if not isinstance(key, str):
            raise CheckpointError(f"the weights have a key {key!r} that is not a string: they are not a state dict")
        if shape is None or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in shape):
            raise CheckpointError(f"tensor {key!r} has a malformed shape {value!r}")
        table[key] = tuple(shape)
    return table


def _need_shape(shapes: dict[str, tuple[int, ...]], key: str, ndim: int, what: str) -> tuple[int, ...]:
    if len(shapes[key]) != ndim or 0 in shapes[key]:
        raise CheckpointError(f"tensor {key!r} has shape {list(shapes[key])}, but a ViT's is {what}")
    return shapes[key]


def _shown_kwargs(shapes: dict[str, tuple[int, ...]]) -> dict[str, Any]:
    """The architecture kwargs an encoder's tensors show (``SHAPE_KWARGS``), as full values."""
    missing = [k for k in REQUIRED_ENCODER_KEYS if k not in shapes]
    if missing:
        raise CheckpointError(f"the weights lack the encoder keys {missing}")
    dim = _need_shape(shapes, "cls_token", 3, "[1, 1, width]")[-1]
    proj = _need_shape(shapes, "patch_embed.proj.weight", 4, "[width, channels, patch, patch]")
    tokens = _need_shape(shapes, "pos_embed", 3, "[1, 1 + grid * grid, width]")[1]
    hidden = _need_shape(shapes, "blocks.0.mlp.fc1.weight", 2, "[hidden, width]")[0]
    grid = math.isqrt(max(tokens - 1, 0))
    if grid == 0 or grid * grid != tokens - 1 or proj[-1] != proj[-2]:
        raise CheckpointError(f"pos_embed {list(shapes['pos_embed'])} is not [CLS] + a square grid of square patches")
    blocks = [int(m[1]) for k in shapes if (m := re.match(r"blocks\.(\d+)\.", k))]
    return {
        "img_size": grid * proj[-1],
        "patch_size": proj[-1],
        "in_chans": proj[1],
        "embed_dim": dim,
        "depth": 1 + max(blocks),
        "mlp_ratio": hidden / dim,
        "qkv_bias": "blocks.0.attn.qkv.bias" in shapes,
    }


def _architecture_defaults(architecture: Any, source: str) -> dict[str, Any]:
    """The kwargs a plain timm ViT name stands for; CheckpointError for any other name."""
    match = _PLAIN_VIT_RE.fullmatch(architecture) if isinstance(architecture, str) else None
    if match is None or not timm.is_model(architecture):
        raise CheckpointError(
            f"{source} records the architecture {architecture!r}: a weights file may name a plain timm ViT only "
            f"(vit_SIZE_patchP_IMG with SIZE one of {', '.join(VIT_SIZES)}, e.g. vit_small_patch16_224); fix or "
            "remove its 'architecture'"
        )
    width, heads, depth = VIT_SIZES[match[1]]
    patch, img = int(match[2]), int(match[3])
    return {"img_size": img, "patch_size": patch, "in_chans": 3, "embed_dim": width, "depth": depth,
            "mlp_ratio": 4.0, "qkv_bias": True, "num_heads": heads}  # fmt: skip


def _same(key: str, recorded: Any, shown: Any) -> bool:
    if key == "img_size" and isinstance(recorded, (list, tuple)):
        return list(recorded) == [shown, shown]
    if key == "mlp_ratio":
        return abs(float(recorded) - shown) < 1e-6
    return recorded == shown


def weights_architecture(
    shapes: Mapping[str, Any],
    architecture: Any = None,
    recorded: Mapping[str, Any] | None = None,
    *,
    source: str = "the weights",
) -> tuple[str, dict[str, Any]]:
    """The timm architecture and kwargs an encoder's weights are built with, read from their tensor shapes.

    A file may record its architecture (a plain timm ViT, ``vit_SIZE_patchP_IMG``: all compute the same
    way, only their sizes differ) and kwargs (``RECORDED_KWARGS``). What the tensors show must agree
    with the record; only the head count, which no shape shows, is taken from it.

    Args:
        shapes: encoder tensors keyed by timm names, or their shapes (sequences of ints).
        architecture: the recorded architecture (``args.model``, file metadata), or None: chosen by width.
        recorded: the recorded kwargs (safetensors ``model_kwargs``, a Hub ``model_args``, a ``model_config``).
        source: the file, for messages.

    Returns:
        (architecture, kwargs where they differ from its defaults).

    Raises:
        CheckpointError: malformed shapes, an architecture that is not a plain ViT, or a record the
            tensors contradict (named).
    """
    table = _shape_table(shapes)
    shown = _shown_kwargs(table)
    if architecture is None:
        size = _VIT_SIZES.get(shown["embed_dim"])
        if size is None:
            raise CheckpointError(
                f"{source}: no standard ViT has width {shown['embed_dim']} (known widths {sorted(_VIT_SIZES)}), "
                "and the file records no architecture"
            )
        architecture = f"vit_{size[0]}_patch{shown['patch_size']}_224"
        if not timm.is_model(architecture):
            architecture = f"vit_{size[0]}_patch16_224"
    defaults = _architecture_defaults(architecture, source)
    recorded = dict(recorded or {})
    for key, allowed in _AS_BUILT.items():  # timm's save_config_for_hf repeats them: fine when they agree
        value = recorded.pop(key, allowed[0])
        if value not in allowed:
            raise CheckpointError(
                f"{source} records {key}={value!r}, but its encoder computes with {key}={allowed[0]!r}: the record "
                "contradicts the weights; fix or remove it"
            )
    refused = sorted(str(k) for k in set(recorded) - set(RECORDED_KWARGS))
    if refused:
        raise CheckpointError(
            f"{source} records the model kwargs {refused}, which a weights file may not set: its tensors cannot "
            f"confirm them (allowed: {', '.join(RECORDED_KWARGS)}); remove them from the file's model_kwargs"
        )
    problem = model_kwargs_problem(recorded)
    if problem:
        raise CheckpointError(f"{source} {problem}")
    for key, value in recorded.items():
        if key in shown and not _same(key, value, shown[key]):
            raise CheckpointError(
                f"{source} records {key}={value!r}, but its tensors show {key}={shown[key]!r}: the record "
                "contradicts the weights; fix or remove it"
            )
    kwargs = {k: v for k, v in shown.items() if not _same(k, defaults[k], v)}
    heads = recorded.get("num_heads", defaults["num_heads"])
    if shown["embed_dim"] % heads:
        raise CheckpointError(
            f"{source}: {heads} heads do not divide its width {shown['embed_dim']}; record its num_heads"
        )
    if heads != defaults["num_heads"]:
        kwargs["num_heads"] = heads
    return architecture, kwargs


def infer_architecture(state_dict: Mapping[str, Any], architecture: str | None = None) -> tuple[str, dict[str, Any]]:
    """timm architecture and kwargs that fit a ViT encoder's tensors (:func:`weights_architecture` with no record).

    Args:
        state_dict: encoder tensors keyed by timm names, or their shapes (sequences of ints).
        architecture: the architecture if known (``args.model``, file metadata); else chosen by width.
    """
    return weights_architecture(state_dict, architecture)


def check_fits(
    encoder: Mapping[str, torch.Tensor], architecture: str, model_kwargs: Mapping[str, Any], source: str
) -> None:
    """Raise CheckpointError unless ``encoder`` loads strictly (same keys and shapes) into the architecture.

    The model is built on the meta device: no memory, and the check needs only keys and shapes.
    """
    kwargs = check_model_kwargs(model_kwargs, source)
    with torch.device("meta"):
        model = timm.create_model(architecture, pretrained=False, num_classes=0, **kwargs)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    missing = sorted(set(expected) - set(encoder))
    unexpected = sorted(set(encoder) - set(expected))
    wrong = [k for k in expected.keys() & encoder.keys() if tuple(encoder[k].shape) != expected[k]]
    if missing or unexpected or wrong:
        shown = ", ".join(f"{k} {tuple(encoder[k].shape)} != {expected[k]}" for k in sorted(wrong)[:3])
        raise CheckpointError(
            f"{source} does not fit {architecture} {dict(kwargs)}: missing keys {missing[:6]}, "
            f"unexpected keys {unexpected[:6]}, wrong shapes [{shown}]"
        )
