"""The registry, the weights and the factory: a model name becomes a verified timm ViT.

Internals (``_``-prefixed): ``_registry`` (the manifest: package and user models),
``_architectures`` and ``_pos_embed`` (ViT sizes, architecture kwargs, the sin-cos table),
``_sources`` (the one ordered table of weight sources and ``resolve_weights``), ``_cache`` (the
zoo's cache folder and import records), ``_hf`` (the Hugging Face Hub), ``_release_download``
(the authors' release links), ``_convert`` (release checkpoints to timm keys), ``_factory``
(``load``, ``create_encoder``), ``_verify`` and ``_publish``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rsp_zoo import lazy_exports

if TYPE_CHECKING:
    from rsp_zoo.hub._architectures import VIT_SIZES
    from rsp_zoo.hub._cache import safetensors_bytes
    from rsp_zoo.hub._convert import encoder_state_dict, read_release
    from rsp_zoo.hub._factory import create_encoder, load
    from rsp_zoo.hub._pos_embed import sincos_2d
    from rsp_zoo.hub._publish import publish, push
    from rsp_zoo.hub._registry import (
        DEFAULT_PREPROCESSING,
        IMAGENET_MEAN,
        IMAGENET_STD,
        add_user_model,
        cache_dir,
        list_models,
        model_info,
        resolve_name,
        validate_entry,
        validate_manifest,
    )
    from rsp_zoo.hub._sources import download, import_release, resolve_weights
    from rsp_zoo.hub._verify import VerifyReport, golden_stats, verify

_EXPORTS = {
    "load": "_factory",
    "create_encoder": "_factory",
    "list_models": "_registry",
    "model_info": "_registry",
    "resolve_name": "_registry",
    "add_user_model": "_registry",
    "cache_dir": "_registry",
    "validate_entry": "_registry",
    "validate_manifest": "_registry",
    "DEFAULT_PREPROCESSING": "_registry",
    "IMAGENET_MEAN": "_registry",
    "IMAGENET_STD": "_registry",
    "VIT_SIZES": "_architectures",
    "sincos_2d": "_pos_embed",
    "encoder_state_dict": "_convert",
    "read_release": "_convert",
    "safetensors_bytes": "_cache",
    "download": "_sources",
    "import_release": "_sources",
    "resolve_weights": "_sources",
    "verify": "_verify",
    "VerifyReport": "_verify",
    "golden_stats": "_verify",
    "publish": "_publish",
    "push": "_publish",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = [
    "DEFAULT_PREPROCESSING",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "VIT_SIZES",
    "VerifyReport",
    "add_user_model",
    "cache_dir",
    "create_encoder",
    "download",
    "encoder_state_dict",
    "golden_stats",
    "import_release",
    "list_models",
    "load",
    "model_info",
    "publish",
    "push",
    "read_release",
    "resolve_name",
    "resolve_weights",
    "safetensors_bytes",
    "sincos_2d",
    "validate_entry",
    "validate_manifest",
    "verify",
]
