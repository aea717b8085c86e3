"""benchmarks/int8_schemes.py's simulated rounding: the levels it keeps and that the model sees it."""

from __future__ import annotations

import sys
from pathlib import Path

import torch
from _tiny_model import tiny_vit32

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import int8_schemes  # noqa: E402 (a benchmark script, found through the path set above)


def test_weights_keep_at_most_the_levels_of_their_bits_per_row():
    weight = torch.randn(6, 40)
    for bits in (7, 8):
        rounded = int8_schemes.quantize_weight(weight, bits)
        scale = weight.abs().amax(1, keepdim=True) / (2 ** (bits - 1) - 1)
        assert ((rounded - weight).abs() <= scale / 2 + 1e-7).all()  # round to nearest
        for row in rounded:
            assert row.unique().numel() <= 2**bits - 1
        assert torch.equal(rounded.abs().amax(1), weight.abs().amax(1))  # the largest weight is exact


def test_activations_round_per_tensor_or_per_token_with_zero_exact():
    x = torch.cat([torch.randn(1, 3, 16) * 0.01, torch.randn(1, 3, 16) * 10], dim=1)  # tokens of unequal range
    x[0, 0, 0] = 0.0
    per_tensor = int8_schemes.quantize_activation(x, per_token=False)
    per_token = int8_schemes.quantize_activation(x, per_token=True)
    assert per_tensor.unique().numel() <= 256
    assert per_tensor[0, 0, 0] == 0 and per_token[0, 0, 0] == 0
    small = slice(0, 3)  # the small tokens: lost in the big ones' range, kept in their own
    assert (per_token[0, small] - x[0, small]).abs().max() < (per_tensor[0, small] - x[0, small]).abs().max() / 10


def test_the_simulated_model_sees_the_rounding_and_the_original_does_not():
    model = tiny_vit32().eval()
    x = torch.randn(2, 3, *model.patch_embed.img_size)
    before = int8_schemes.features(model, x)
    simulated = int8_schemes.simulated(model, 7, "tensor")
    after = int8_schemes.features(simulated, x)
    assert not torch.allclose(after[0], before[0])
    assert torch.equal(int8_schemes.features(model, x)[0], before[0])  # a copy was rounded, not the model
    assert after[1].shape == before[1].shape and after[1].dim() == 4
