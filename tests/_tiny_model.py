"""The default model's architecture with random weights at 32x32 (a 2x2 patch grid): fast embedding tests."""

from __future__ import annotations

import torch
from timm.models.vision_transformer import VisionTransformer

import rsp_zoo


def tiny_vit32() -> VisionTransformer:
    torch.manual_seed(0)
    model = rsp_zoo.load("vit_t16_metaworld", pretrained=False)
    model.set_input_size(img_size=(32, 32))
    model.pretrained_cfg = {**model.pretrained_cfg, "input_size": (3, 32, 32)}
    return model
