"""hubconf.py: torch.hub.load(REPO_DIR, NAME, source="local") works for every registry model."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch
from _core_helpers import tiny_entry, tiny_state_dict, write_manifest
from timm.models.vision_transformer import VisionTransformer

import rsp_zoo
from rsp_zoo.hub import _sources as weights

REPO_DIR = str(Path(__file__).resolve().parents[1])


def _hubconf():
    # torch.hub.list/help only take GitHub repos; import the file as torch.hub.load(source="local") does.
    spec = importlib.util.spec_from_file_location("hubconf", Path(REPO_DIR) / "hubconf.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_entry_points_are_the_registry_models():
    module = _hubconf()
    # What torch.hub.list reports: the public callables of hubconf.py.
    entry_points = {name for name in dir(module) if callable(getattr(module, name)) and not name.startswith("_")}
    assert entry_points == set(rsp_zoo.list_models())


def test_load_a_release_architecture_without_weights():
    model = torch.hub.load(REPO_DIR, "vit_s16_k400", source="local", pretrained=False)
    assert isinstance(model, VisionTransformer) and model.embed_dim == 384
    assert model.pretrained_cfg["tag"] == "vit_s16_k400"


def test_load_verified_weights_through_torch_hub(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    state_dict = tiny_state_dict(seed=7)
    weights.store_weights("tiny", state_dict)
    model = torch.hub.load(REPO_DIR, "tiny", source="local")
    assert torch.equal(model.state_dict()["blocks.1.mlp.fc2.weight"], state_dict["blocks.1.mlp.fc2.weight"])
    assert "rsp_zoo.load" in _hubconf().tiny.__doc__
