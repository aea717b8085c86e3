"""Helpers for the rsp_zoo core tests: a tiny ViT entry, a private manifest, weights files."""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save

from rsp_zoo.hub import _registry as registry

# A 2-block ViT-Ti on 32x32 inputs: the real key layout of vit_tiny, small enough for CI.
TINY_KWARGS = {"img_size": 32, "depth": 2}


def tiny_entry(**overrides: Any) -> dict[str, Any]:
    """A valid manifest entry for the tiny ViT, with no weights source (override as needed)."""
    entry = {
        "description": "tiny test model",
        "aliases": [],
        "architecture": "vit_tiny_patch16_224",
        "model_kwargs": dict(TINY_KWARGS),
        "input_size": [3, 32, 32],
        "patch_size": 16,
        **copy.deepcopy(registry.DEFAULT_PREPROCESSING),
        "source": {"hf_hub": None, "package_file": None, "release_url": None, "release_note": None},
        "sha256": None,
        "size_bytes": None,
        "license": "MIT",
        "paper": None,
        "recipe": "random weights",
        "golden": None,
    }
    entry.update(overrides)
    return entry


def write_manifest(path: Path, monkeypatch, **entries: dict[str, Any]) -> Path:
    """Write a manifest of the given entries to ``path`` and point $RSP_ZOO_MANIFEST at it."""
    path.write_text(json.dumps({"schema_version": 1, "models": entries}, indent=1))
    monkeypatch.setenv(registry.MANIFEST_ENV, str(path))
    return path


def tiny_state_dict(seed: int = 0) -> dict[str, torch.Tensor]:
    """Random (seeded) encoder weights of the tiny ViT, timm-keyed."""
    import timm

    torch.manual_seed(seed)
    model = timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0, **TINY_KWARGS)
    return {k: v.detach().clone() for k, v in model.state_dict().items()}


def safetensors_bytes(state_dict: dict[str, torch.Tensor]) -> tuple[bytes, str]:
    """Serialized weights and their sha256."""
    blob = save(dict(sorted(state_dict.items())), metadata={"format": "pt"})
    return blob, hashlib.sha256(blob).hexdigest()


def hosted_entry(repo_id: str, blob: bytes, sha: str, revision: str = "a" * 40) -> dict[str, Any]:
    """The tiny entry hosted on the (test) Hub."""
    source = {
        "hf_hub": {"repo_id": repo_id, "filename": "model.safetensors", "revision": revision},
        "package_file": None,
        "release_url": None,
        "release_note": None,
    }
    return tiny_entry(source=source, sha256=sha, size_bytes=len(blob))
