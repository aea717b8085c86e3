"""A weights file (or a Hub config.json) may name architecture kwargs only, never where weights come from."""

from __future__ import annotations

import json

import pytest
import torch
from _core_helpers import TINY_KWARGS, tiny_state_dict
from _core_hfserver import FakeHub, Hosted
from safetensors.torch import save, save_file

import rsp_zoo
from rsp_zoo.errors import CheckpointError


def _file_with_kwargs(path, kwargs, seed=0):
    meta = {"format": "pt", "architecture": "vit_tiny_patch16_224", "model_kwargs": json.dumps(kwargs)}
    save_file(tiny_state_dict(seed=seed), str(path), metadata=meta)
    return path


@pytest.mark.parametrize(
    "extra",
    [
        {"pretrained_cfg_overlay": {"url": "URL"}},
        {"pretrained_cfg_overlay": {"file": "OTHER"}},
        {"checkpoint_path": "OTHER"},
        {"pretrained_cfg": {"file": "OTHER"}},
        {"no_such_kwarg": 1},
    ],
)
def test_weights_source_kwargs_in_a_file_are_refused(extra, tmp_path, recorder, monkeypatch):
    other = _file_with_kwargs(tmp_path / "other.safetensors", TINY_KWARGS, seed=7)
    text = json.dumps(extra).replace("URL", f"{recorder.endpoint}/other.pth").replace("OTHER", str(other))
    path = _file_with_kwargs(tmp_path / "model.safetensors", {**TINY_KWARGS, **json.loads(text)})
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    with pytest.raises(CheckpointError, match=next(iter(extra))) as err:
        rsp_zoo.load(path)
    assert "\n" not in str(err.value) and "allowed" in str(err.value)
    assert recorder.requests == []


def test_allowed_kwargs_load_the_verified_file_itself(tmp_path):
    path = _file_with_kwargs(tmp_path / "model.safetensors", {**TINY_KWARGS, "num_heads": 3, "qkv_bias": True})
    model = rsp_zoo.load(path)
    expected = tiny_state_dict(seed=0)
    assert all(torch.equal(model.state_dict()[k], v) for k, v in expected.items())
    assert model.pretrained_cfg["file"] == str(path) and model.pretrained_cfg["mean"]


def test_a_hub_config_json_may_not_redirect_the_weights(tmp_path, monkeypatch):
    hub = FakeHub().start()
    monkeypatch.setenv("HF_ENDPOINT", hub.endpoint)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    try:
        other = _file_with_kwargs(tmp_path / "other.safetensors", TINY_KWARGS, seed=7)
        config = {
            "architecture": "vit_tiny_patch16_224",
            "model_args": {**TINY_KWARGS, "pretrained_cfg_overlay": {"file": str(other)}},
        }
        hub.files[("someone/vit", "model.safetensors")] = Hosted(save(tiny_state_dict(seed=1)))
        hub.files[("someone/vit", "config.json")] = Hosted(json.dumps(config).encode())
        with pytest.raises(CheckpointError, match="pretrained_cfg_overlay"):
            rsp_zoo.load("hf-hub:someone/vit")
    finally:
        hub.stop()
