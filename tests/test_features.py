"""features.py: [CLS], patch grid and intermediate layers at any patch-multiple size."""

from __future__ import annotations

import pytest
import torch
from _core_helpers import tiny_entry, write_manifest

import rsp_zoo


@pytest.fixture
def model(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    torch.manual_seed(0)
    return rsp_zoo.load("tiny", pretrained=False)


@pytest.mark.parametrize("size", [(32, 32), (48, 64), (16, 80)])
def test_cls_and_patch_grid_at_any_patch_multiple(model, size):
    images = torch.randn(2, 3, *size)
    with torch.inference_mode():
        feats = rsp_zoo.extract_features(model, images)
        tokens = model.forward_features(images)
        pooled = model(images)
    h, w = size[0] // 16, size[1] // 16
    assert feats.cls.shape == (2, 192) and feats.patch_grid.shape == (2, h, w, 192)
    assert torch.equal(feats.cls, tokens[:, 0]) and torch.allclose(pooled, feats.cls)
    # Row-major grid: token 1 + r * w + c is the patch at row r, column c.
    assert torch.equal(feats.patch_grid[:, -1, 0], tokens[:, 1 + (h - 1) * w])
    assert feats.intermediates == {}


def test_intermediate_layers_in_any_order(model):
    images = torch.randn(1, 3, 32, 48)
    with torch.inference_mode():
        feats = rsp_zoo.extract_features(model, images, layers=[-1, 0])
        raw = rsp_zoo.extract_features(model, images, layers=[0], norm_intermediates=False)
        manual = model.norm(model.blocks[0](model._pos_embed(model.patch_embed(images))))
    assert sorted(feats.intermediates) == [0, 1]
    assert feats.intermediates[0].shape == (1, 2, 3, 192)
    assert torch.allclose(feats.intermediates[1], feats.patch_grid, atol=1e-6)  # last block + final norm
    assert torch.allclose(feats.intermediates[0].reshape(1, 6, 192), manual[:, 1:], atol=1e-5)
    assert not torch.allclose(raw.intermediates[0], feats.intermediates[0])
    assert torch.equal(feats.cls, rsp_zoo.extract_features(model, images).cls)


@pytest.mark.parametrize(
    ("images", "message"),
    [
        (torch.randn(3, 32, 32), "\\(B, 3, H, W\\)"),
        (torch.randn(1, 4, 32, 32), "3 \\(RGB\\) channels"),
        (torch.zeros(1, 3, 32, 32, dtype=torch.uint8), "dtype torch.uint8"),
        (torch.randn(1, 3, 8, 32), "smaller than one 16x16 patch"),
        (torch.randn(1, 3, 40, 32), "not a multiple of the patch size 16"),
        (torch.full((1, 3, 32, 32), float("nan")), "NaN"),
        ([[0.0]], "expected a tensor"),
    ],
)
def test_bad_batches_are_value_errors(model, images, message):
    with pytest.raises(ValueError, match=message):
        rsp_zoo.extract_features(model, images)


def test_layer_out_of_range(model):
    with pytest.raises(ValueError, match="blocks 0..1"):
        rsp_zoo.extract_features(model, torch.randn(1, 3, 32, 32), layers=[2])
