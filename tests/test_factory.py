"""factory.py: load() gives a timm ViT whose pretrained_cfg describes the zoo's weights."""

from __future__ import annotations

import pytest
import timm
import torch
from _core_helpers import TINY_KWARGS, safetensors_bytes, tiny_entry, tiny_state_dict, write_manifest
from timm.models.vision_transformer import VisionTransformer

import rsp_zoo
from rsp_zoo.errors import CheckpointError
from rsp_zoo.hub import _sources as weights
from rsp_zoo.hub._pos_embed import sincos_2d


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(aliases=["vit_tiny_patch16_224.rsp_test"]))


def test_random_init_uses_the_fixed_mae_layout_sincos_table(tiny):
    model = rsp_zoo.load("vit_tiny_patch16_224.rsp_test", pretrained=False)
    assert isinstance(model, VisionTransformer) and not model.training
    assert torch.equal(model.pos_embed, sincos_2d(192, 2, 2))
    assert not model.pos_embed.requires_grad  # SPEC: fixed, never trained
    assert model.pretrained_cfg["tag"] == "tiny" and model.pretrained_cfg.get("file") is None
    assert model.num_classes == 0 and model.dynamic_img_size


def test_pretrained_cfg_is_ours_and_names_the_verified_file(tiny):
    state_dict = tiny_state_dict(seed=5)
    path, _, _ = weights.store_weights("tiny", state_dict)
    model = rsp_zoo.load("tiny")
    cfg = model.pretrained_cfg
    assert cfg["file"] == str(path) and cfg["architecture"] == "vit_tiny_patch16_224"
    assert not cfg.get("url") and not cfg.get("hf_hub_id") and "state_dict" not in cfg
    for key, value in state_dict.items():
        assert torch.equal(model.state_dict()[key], value), key


def test_a_classifier_head_can_be_added_for_fine_tuning(tiny):
    state_dict = tiny_state_dict(seed=5)
    weights.store_weights("tiny", state_dict)
    model = rsp_zoo.load("tiny", num_classes=5)
    assert model.head.out_features == 5
    assert torch.equal(model.state_dict()["blocks.0.attn.qkv.weight"], state_dict["blocks.0.attn.qkv.weight"])


def test_other_input_sizes_resample_the_position_table(tiny):
    weights.store_weights("tiny", tiny_state_dict(seed=5))
    model = rsp_zoo.load("tiny", img_size=64)
    assert model.pos_embed.shape == (1, 1 + 16, 192)
    assert rsp_zoo.extract_features(model, torch.randn(1, 3, 64, 64)).patch_grid.shape == (1, 4, 4, 192)


def test_local_safetensors_file_reads_its_architecture_from_the_tensors(tmp_path):
    state_dict = tiny_state_dict(seed=6)
    path = tmp_path / "mine.safetensors"
    path.write_bytes(safetensors_bytes(state_dict)[0])
    model = rsp_zoo.load(str(path))
    assert len(model.blocks) == 2 and model.patch_embed.img_size == (32, 32)
    assert model.pretrained_cfg["file"] == str(path) and model.pretrained_cfg["tag"] == "mine"
    direct = timm.create_model("vit_tiny_patch16_224", num_classes=0, **TINY_KWARGS)
    direct.load_state_dict(state_dict)
    x = torch.randn(1, 3, 32, 32)
    with torch.inference_mode():
        assert torch.equal(model(x), direct.eval()(x))


def test_bad_names_and_files_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="Did you mean 'vit_s16_k400'"):
        rsp_zoo.load("vit_s16_k40")
    with pytest.raises(FileNotFoundError):
        rsp_zoo.load(str(tmp_path / "missing.safetensors"))
    (tmp_path / "weights.npz").write_bytes(b"x")
    with pytest.raises(ValueError, match="expected a .safetensors file"):
        rsp_zoo.load(tmp_path / "weights.npz")
    (tmp_path / "broken.safetensors").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not a valid safetensors"):
        rsp_zoo.load(tmp_path / "broken.safetensors")
    state_dict = tiny_state_dict()
    del state_dict["norm.bias"]
    (tmp_path / "partial.safetensors").write_bytes(safetensors_bytes(state_dict)[0])
    with pytest.raises(CheckpointError, match="norm.bias"):
        rsp_zoo.load(tmp_path / "partial.safetensors")


def test_a_trainer_checkpoint_keeps_its_head_count(tmp_path):
    # The number of heads shows in no tensor shape: a training/pretrain.py checkpoint records it in model_config.
    torch.manual_seed(0)
    direct = timm.create_model("vit_tiny_patch16_224", num_classes=0, num_heads=6, **TINY_KWARGS).eval()
    path = tmp_path / "checkpoint-00000010.pth"
    config = {"embed_dim": 192, "depth": 2, "num_heads": 6}
    torch.save({"model": direct.state_dict(), "model_config": config, "args": {"model": "rsp_vit_tiny_patch16"}}, path)
    model = rsp_zoo.load(path)
    assert model.blocks[0].attn.num_heads == 6
    x = torch.randn(1, 3, 32, 32)
    with torch.inference_mode():
        assert torch.equal(model(x), direct(x))
