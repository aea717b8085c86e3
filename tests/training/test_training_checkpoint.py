"""Checkpoint files: atomic writes, pruning, RNG round trips; and the prediction grid."""

from __future__ import annotations

import random

import numpy as np
import pytest
import torch

import training.checkpoint as checkpoint
from rsp_zoo.errors import CheckpointError
from training.checkpoint import (
    checkpoint_path,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    prune_checkpoints,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from training.config import model_config
from training.model import RSP
from training.visualize import prediction_grid


def test_a_failed_write_leaves_neither_a_final_nor_a_temporary_file(tmp_path, monkeypatch):
    path = checkpoint_path(tmp_path, 5)
    save_checkpoint(path, {"model": {"w": torch.ones(3)}, "epoch": 1})
    assert load_checkpoint(path)["epoch"] == 1

    def broken_save(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(checkpoint.torch, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        save_checkpoint(path, {"model": {}, "epoch": 2})
    assert load_checkpoint(path)["epoch"] == 1  # the previous complete file is untouched
    with pytest.raises(OSError):
        save_checkpoint(checkpoint_path(tmp_path, 6), {"model": {}})
    assert [p.name for p in tmp_path.iterdir()] == [path.name]


def test_unloadable_files_raise_checkpoint_errors(tmp_path):
    bad = tmp_path / "checkpoint-00000001.pth"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(CheckpointError, match="weights_only=True"):
        load_checkpoint(bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pth")
    torch.save({"no_model": 1}, tmp_path / "other.pth")
    with pytest.raises(CheckpointError, match="no 'model'"):
        load_checkpoint(tmp_path / "other.pth")


def test_keep_last_prunes_the_oldest(tmp_path):
    for step in (10, 2, 30, 4):
        save_checkpoint(checkpoint_path(tmp_path, step), {"model": {}})
    (tmp_path / "checkpoint-notes.pth").write_text("not ours")
    assert [p.name for p in list_checkpoints(tmp_path)][0] == "checkpoint-00000002.pth"
    prune_checkpoints(tmp_path, 2)
    assert [p.name for p in list_checkpoints(tmp_path)] == ["checkpoint-00000010.pth", "checkpoint-00000030.pth"]
    assert latest_checkpoint(tmp_path).name == "checkpoint-00000030.pth"
    assert latest_checkpoint(tmp_path / "empty") is None


def test_rng_states_round_trip_through_a_weights_only_file(tmp_path):
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    path = save_checkpoint(tmp_path / "c.pth", {"model": {}, "rng": [rng_state()]})
    expected = (random.random(), np.random.rand(), torch.rand(1).item())
    set_rng_state(load_checkpoint(path)["rng"][0])
    assert (random.random(), np.random.rand(), torch.rand(1).item()) == expected


def test_prediction_grid_has_current_future_posterior_and_prior_columns():
    torch.manual_seed(0)
    cfg = model_config("rsp_vit_tiny_patch16", img_size=32, embed_dim=16, depth=1, num_heads=2, decoder_embed_dim=16,
                       decoder_depth=1, decoder_num_heads=2)  # fmt: skip
    model = RSP(cfg)
    x_t, x_tk = torch.randn(3, 3, 32, 32), torch.randn(3, 3, 32, 32)
    grid = prediction_grid(model, x_t, x_tk, num_prior_samples=2, max_rows=2)
    assert grid.shape == (2 * 32, 5 * 32, 3) and grid.dtype == np.uint8
    assert model.training  # the mode is restored
