"""``load()``: a registry entry (or a local file, or a Hub repo) becomes a timm VisionTransformer.

``create_encoder`` is the one builder (``training/`` uses it too). The weights come from ``weights.py``
(verified) or from a file the caller names, and are loaded here, strictly, from that file: timm
is asked for the architecture only (``pretrained=False``), and a file may set architecture kwargs
only (``architectures.ARCHITECTURE_KWARGS``), so it cannot point timm at other weights. The entry's
preprocessing travels with the model as ``model.pretrained_cfg`` (timm's way), so
``timm.data.resolve_model_data_config(model)`` + ``timm.data.create_transform(**cfg)`` and
:func:`rsp_zoo.preprocess` agree. The cfg describes our weights only: ``file`` is the verified
path (or none), never timm's own URL or Hub id for that architecture.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import timm
import torch
from timm.models.vision_transformer import VisionTransformer

from rsp_zoo.errors import CheckpointError
from rsp_zoo.hub import _convert as convert
from rsp_zoo.hub import _hf as hf_hub
from rsp_zoo.hub import _sources as weights
from rsp_zoo.hub._pos_embed import sincos_2d
from rsp_zoo.hub._registry import DEFAULT_PREPROCESSING, ManifestError, model_info, validate_preprocessing

_CHECKPOINT_SUFFIXES = (".pth", ".pt", ".bin", ".ckpt")


def pretrained_cfg_from_entry(entry: dict[str, Any], *, file: str | Path | None = None) -> dict[str, Any]:
    """A complete timm ``pretrained_cfg`` for an entry: its preprocessing, licence, and weights location.

    Args:
        entry: a manifest entry (``model_info(name)``) or a pseudo-entry built for a local file.
        file: the verified weights file the model was loaded from (None: random or in-memory weights).
    """
    source = entry.get("source") or {}
    hf = source.get("hf_hub")
    origin = source.get("release_url") or (f"https://huggingface.co/{hf['repo_id']}" if hf else None)
    paper = entry.get("paper") or {}
    return {
        "architecture": entry["architecture"],
        "tag": entry.get("name"),
        "file": str(file) if file is not None else None,
        "source": "file" if file is not None else None,
        "input_size": tuple(entry["input_size"]),
        "mean": tuple(entry["mean"]),
        "std": tuple(entry["std"]),
        "interpolation": entry["interpolation"],
        "crop_pct": float(entry["crop_pct"]),
        "crop_mode": entry["crop_mode"],
        "num_classes": 0,
        # Named so that load(..., num_classes=N) drops nothing else and gives a fresh head to fine-tune.
        "classifier": "head",
        "first_conv": "patch_embed.proj",
        "license": entry.get("license"),
        "description": entry.get("description"),
        "origin_url": origin,
        "paper_name": paper.get("title"),
    }


def fixed_sincos_pos_embed_(model: VisionTransformer) -> None:
    """Overwrite ``model.pos_embed`` with the MAE-layout fixed 2-D sin-cos table (paper Sec. 4; ``docs/method.md``)."""
    grid_h, grid_w = model.patch_embed.grid_size
    table = sincos_2d(model.embed_dim, grid_h, grid_w, cls_token=model.num_prefix_tokens > 0)
    with torch.no_grad():
        model.pos_embed.copy_(table.to(model.pos_embed.dtype))


def _build(entry: dict[str, Any], timm_kwargs: dict[str, Any], *, file: str | Path | None = None) -> VisionTransformer:
    """The entry's timm ViT with random weights; the entry's ``model_kwargs`` must be architecture kwargs."""
    source = f"the entry of {entry.get('name')}"
    arch_kwargs = convert.check_model_kwargs(entry["model_kwargs"], source)
    kwargs = {"num_classes": 0, "dynamic_img_size": True, **arch_kwargs, **timm_kwargs}
    cfg = pretrained_cfg_from_entry(entry, file=file)
    try:
        model = timm.create_model(entry["architecture"], pretrained=False, pretrained_cfg=cfg, **kwargs)
    # A kwarg this architecture does not take, shapes that disagree, or a value timm asserts against.
    except (TypeError, ValueError, AssertionError, RuntimeError) as err:
        raise ValueError(f"cannot build {entry['architecture']} with {kwargs}: {' '.join(str(err).split())}") from None
    if not isinstance(model, VisionTransformer):
        raise ValueError(f"architecture {entry['architecture']!r} is not a timm VisionTransformer")
    # The position embedding is fixed, never trained (paper Sec. 4).
    model.pos_embed.requires_grad_(False)
    return model


def create_encoder(entry: dict[str, Any], **timm_kwargs: Any) -> VisionTransformer:
    """Build an entry's timm ViT with random weights and the fixed MAE-layout sin-cos position table.

    This is the one encoder builder: ``load`` fills it with verified weights, and ``training/``
    builds the encoder it pre-trains with it (``pos_embed`` has ``requires_grad=False``).

    Args:
        entry: a manifest entry, or any dict with ``architecture``, ``model_kwargs`` (architecture
            kwargs only, see ``architectures.ARCHITECTURE_KWARGS``) and the preprocessing fields.
        **timm_kwargs: further ``timm.create_model`` kwargs from the caller (e.g. ``drop_path_rate``).
    """
    model = _build(entry, timm_kwargs)
    fixed_sincos_pos_embed_(model)
    return model


def load_weights_(model: VisionTransformer, tensors: Mapping[str, torch.Tensor], source: str) -> None:
    """Load encoder weights strictly into ``model``; only a fresh classifier head may be missing.

    The position table is resampled when the model was built for another input size. The loaded
    values are checked to be finite once, here, after the cast to the model's dtype (a float64 value
    can overflow float32).
    """
    from timm.models.vision_transformer import checkpoint_filter_fn

    state = checkpoint_filter_fn(dict(tensors), model)
    fresh_head = {f"head.{k}" for k, _ in model.head.named_parameters()} if model.num_classes else set()
    try:
        result = model.load_state_dict(state, strict=not fresh_head)
    except RuntimeError as err:  # missing/unexpected keys or wrong shapes
        raise CheckpointError(f"{source} does not fit {model.default_cfg.get('architecture')}: {err}") from None
    missing = set(result.missing_keys) - fresh_head if fresh_head else set()
    if missing or (fresh_head and result.unexpected_keys):
        raise CheckpointError(
            f"{source} does not fit the model: missing keys {sorted(missing)[:6]}, "
            f"unexpected keys {sorted(result.unexpected_keys)[:6]}"
        )
    # After the cast to the model's dtype: float64 values beyond float32's range become Inf only here.
    convert.check_finite(model.state_dict(), f"{source} (as {model.pos_embed.dtype})")


def _with_weights(
    entry: dict[str, Any],
    tensors: Mapping[str, torch.Tensor],
    source: str,
    timm_kwargs: dict[str, Any],
    file: Path | None = None,
) -> VisionTransformer:
    model = _build(entry, timm_kwargs, file=file)
    load_weights_(model, tensors, source)
    return model


def entry_for_weights(
    shapes: Mapping[str, Any],
    *,
    name: str,
    architecture: Any = None,
    recorded: Mapping[str, Any] | None = None,
    source: str | None = None,
) -> dict[str, Any]:
    """A pseudo manifest entry for weights that have none (a local file), read from tensor shapes.

    Args:
        shapes: tensors, or their shapes, keyed by timm names.
        name: what to call the model (its ``pretrained_cfg`` tag).
        architecture: the timm architecture when the file names it.
        recorded: kwargs the file records; the tensors must agree (``convert.weights_architecture``).
        source: the file, for messages (default: ``name``).
    """
    arch, kwargs = convert.weights_architecture(shapes, architecture, recorded, source=source or name)
    img_size = kwargs.get("img_size", int(arch.rsplit("_", 1)[1]))
    patch = int(convert.shape_of(shapes["patch_embed.proj.weight"])[-1])
    return {
        "name": name,
        "architecture": arch,
        "model_kwargs": kwargs,
        "input_size": [3, img_size, img_size],
        "patch_size": patch,
        **DEFAULT_PREPROCESSING,
        "source": {},
        "license": None,
    }


def _metadata_kwargs(meta: Mapping[str, str], path: Path) -> dict[str, Any]:
    """The kwargs a safetensors header records (``model_kwargs``, written by training/export.py), unchecked."""
    if "model_kwargs" not in meta:
        return {}
    try:
        kwargs = json.loads(meta["model_kwargs"])
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: its 'model_kwargs' metadata is not JSON ({err})") from None
    if not isinstance(kwargs, dict):
        raise CheckpointError(f"{path}: its 'model_kwargs' metadata must be a JSON object, got {kwargs!r}")
    return kwargs


def _release_entry(path: Path, checkpoint: dict[str, Any], state_dict: dict[str, torch.Tensor]) -> dict[str, Any]:
    """The pseudo entry of a ``.pth``: ``args.model`` fixes the architecture, its depth included."""
    model_config = checkpoint.get("model_config")
    if not isinstance(model_config, Mapping):
        model_config = None
    arch = convert.architecture_from_args(checkpoint.get("args")) or convert.architecture_from_args(model_config)
    # The head count shows in no tensor shape, and a non-standard width defeats the shape reading:
    # a checkpoint of training/pretrain.py records both in its model_config.
    recorded = {k: model_config[k] for k in convert.RECORDED_KWARGS if k in model_config} if model_config else None
    entry = entry_for_weights(state_dict, name=path.stem, architecture=arch, recorded=recorded, source=str(path))
    if arch is not None and model_config is None:
        # A file cut short must not load as a smaller model than the one it says it is.
        entry["model_kwargs"].pop("depth", None)
    return entry


def _load_local(path: Path, pretrained: bool, timm_kwargs: dict[str, Any]) -> VisionTransformer:
    path = convert.require_file(path)
    if path.suffix == ".safetensors":
        shapes, meta = convert.safetensors_shapes(path)
        # training/export.py records the kwargs that shapes cannot tell (e.g. the number of heads).
        recorded = _metadata_kwargs(meta, path)
        entry = entry_for_weights(
            shapes, name=path.stem, architecture=meta.get("architecture"), recorded=recorded, source=str(path)
        )
        if not pretrained:
            return create_encoder(entry, **timm_kwargs)
        return _with_weights(entry, convert.read_safetensors(path), str(path), timm_kwargs, file=path)
    if path.suffix in _CHECKPOINT_SUFFIXES:
        checkpoint = convert.read_release(path)
        state_dict = convert.encoder_state_dict(checkpoint["model"])
        entry = _release_entry(path, checkpoint, state_dict)
        if not pretrained:
            return create_encoder(entry, **timm_kwargs)
        return _with_weights(entry, state_dict, str(path), timm_kwargs)
    raise ValueError(
        f"cannot load {path}: expected a .safetensors file or an authors' release checkpoint "
        f"({', '.join(_CHECKPOINT_SUFFIXES)})"
    )


def _load_hf_repo(spec: str, pretrained: bool, timm_kwargs: dict[str, Any]) -> VisionTransformer:
    path, config = hf_hub.resolve_hf_repo(spec)
    hub_cfg = config.get("pretrained_cfg", {})
    model_args = config.get("model_args", {})
    if not isinstance(model_args, dict) or not isinstance(hub_cfg, dict):
        raise CheckpointError(f"{spec}: config.json's model_args and pretrained_cfg must be JSON objects")
    architecture = config.get("architecture") or hub_cfg.get("architecture")
    if not architecture:
        raise ValueError(f"{spec}: config.json names no architecture")
    shapes, _ = convert.safetensors_shapes(path)
    source = f"{spec}'s config.json"
    entry = entry_for_weights(shapes, name=spec, architecture=architecture, recorded=model_args, source=source)
    entry.update({k: hub_cfg.get(k, v) for k, v in DEFAULT_PREPROCESSING.items()})
    entry.update(input_size=hub_cfg.get("input_size", entry["input_size"]), license=hub_cfg.get("license"))
    try:
        validate_preprocessing(spec, entry)
    except ManifestError as err:
        raise CheckpointError(f"{source}'s pretrained_cfg: {err}") from None
    if not pretrained:
        return create_encoder(entry, **timm_kwargs)
    return _with_weights(entry, convert.read_safetensors(path), f"{spec} weights", timm_kwargs, file=path)


def _is_path(name_or_path: str | os.PathLike[str]) -> bool:
    if isinstance(name_or_path, os.PathLike):
        return True
    return name_or_path.endswith((".safetensors", *_CHECKPOINT_SUFFIXES)) or os.sep in name_or_path


def load(
    name_or_path: str | os.PathLike[str],
    *,
    pretrained: bool = True,
    device: str | torch.device | None = None,
    **timm_kwargs: Any,
) -> VisionTransformer:
    """Load an RSP encoder as a timm ``VisionTransformer`` in eval mode.

    Args:
        name_or_path: a registry name or alias (``rsp_zoo.list_models()``); a local ``.safetensors``
            file; an authors' release checkpoint (``.pth``, read safely; the architecture comes from
            its ``args.model`` or its tensor shapes); or ``hf-hub:ORG/REPO[@REVISION]`` (a timm-layout
            Hub repo, or the hosted copy of a registry model).
        pretrained: load the weights (verified against the manifest's sha256 for registry models);
            False gives the architecture with random weights and the fixed sin-cos position embedding.
        device: where to put the model (default: CPU).
        **timm_kwargs: passed to ``timm.create_model`` (e.g. ``img_size=448``: the position table is
            resampled bicubically). The weights always come from the verified file, never from timm.

    Returns:
        The encoder in eval mode; ``model(x)`` gives the [CLS] embedding after the final norm, and
        ``model.pretrained_cfg`` its preprocessing (see :func:`rsp_zoo.preprocess`).

    Raises:
        ValueError: unknown model name (with close matches) or unsupported file.
        FileNotFoundError: a named file does not exist.
        WeightsUnavailableError, ChecksumError, CheckpointError: see ``rsp_zoo.weights`` and ``rsp_zoo.convert``
            (a weights file that sets non-architecture kwargs, holds NaN/Inf, or does not fit, is refused).
    """
    if isinstance(name_or_path, str) and name_or_path.startswith(hf_hub.HF_PREFIX):
        registered = hf_hub.registry_name_for_hf(name_or_path)
        if registered is None:
            model = _load_hf_repo(name_or_path, pretrained, timm_kwargs)
            return model.to(device or "cpu").eval()
        name_or_path = registered
    if _is_path(name_or_path):
        model = _load_local(Path(name_or_path).expanduser(), pretrained, timm_kwargs)
    else:
        entry = model_info(str(name_or_path))
        if pretrained:
            path = weights.resolve_weights(entry)
            model = _with_weights(entry, convert.read_safetensors(path), str(path), timm_kwargs, file=path)
        else:
            model = create_encoder(entry, **timm_kwargs)
    return model.to(device or "cpu").eval()
