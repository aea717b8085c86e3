"""Weights holding NaN or Inf are refused at import and at load, and `verify` fails on them."""

from __future__ import annotations

import argparse

import pytest
import torch
from _core_helpers import tiny_entry, tiny_state_dict, write_manifest
from safetensors.torch import save_file

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.errors import CheckpointError
from rsp_zoo.hub import _sources as weights


@pytest.fixture
def nan_weights(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    state = tiny_state_dict(seed=2)
    state["blocks.1.mlp.fc2.weight"][0, 3] = float("nan")
    return state


def test_import_refuses_a_nan_checkpoint_naming_the_tensor(nan_weights, tmp_path, capsys):
    pth = tmp_path / "rsp.pth"
    torch.save({"model": nan_weights, "args": argparse.Namespace(model="rsp_vit_tiny_patch16")}, pth)
    assert cli.main(["import", "tiny", str(pth)]) == 1
    err = capsys.readouterr().err
    assert "blocks.1.mlp.fc2.weight" in err and "NaN" in err
    assert not list((weights.cache_dir() / "weights").rglob("*.safetensors"))


def test_load_and_verify_refuse_a_nan_file(nan_weights, tmp_path, capsys):
    path = tmp_path / "nan.safetensors"
    save_file(nan_weights, str(path), metadata={"format": "pt", "architecture": "vit_tiny_patch16_224"})
    with pytest.raises(CheckpointError, match=r"blocks\.1\.mlp\.fc2\.weight"):
        rsp_zoo.load(path)
    # A NaN file that reached the cache by other means: load refuses it and verify fails.
    cached = weights.cache_dir() / "weights" / "tiny" / f"{weights.sha256_file(path)}.safetensors"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(path.read_bytes())
    with pytest.raises(CheckpointError, match="not finite"):
        rsp_zoo.load("tiny")
    assert cli.main(["verify", "tiny"]) == 1
    assert "nan" not in capsys.readouterr().out.split("FAIL", 1)[0].lower().replace("name", "")
