"""A checkpoint missing blocks loads as nothing smaller than its `args.model` says."""

from __future__ import annotations

import argparse

import pytest
import timm
import torch

import rsp_zoo
from rsp_zoo.errors import CheckpointError


def test_a_vit_s_checkpoint_without_its_last_block_is_refused(tmp_path):
    torch.manual_seed(0)
    state = timm.create_model("vit_small_patch16_224", pretrained=False, num_classes=0).state_dict()
    state = {k: v for k, v in state.items() if not k.startswith("blocks.11.")}
    path = tmp_path / "cut.pth"
    torch.save({"model": state, "args": argparse.Namespace(model="rsp_vit_small_patch16")}, path)
    with pytest.raises(CheckpointError, match=r"blocks\.11"):
        rsp_zoo.load(path)
