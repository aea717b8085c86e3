"""convert.py + weights.import_release: the authors' .pth checkpoints are imported safely and exactly."""

from __future__ import annotations

import argparse
import os

import pytest
import timm
import torch
from _core_helpers import TINY_KWARGS, tiny_entry, tiny_state_dict, write_manifest

import rsp_zoo
from rsp_zoo.errors import CheckpointError, ChecksumError
from rsp_zoo.hub import _convert as release
from rsp_zoo.hub import _sources as weights


def authors_checkpoint(encoder: dict[str, torch.Tensor], *, args_model: str = "rsp_vit_tiny_patch16") -> dict:
    """A checkpoint in the release's layout: full RSP state under 'model', plus training state."""
    dim, dec = encoder["cls_token"].shape[-1], 32
    model = dict(encoder)
    model.update(
        {
            "mask_token": torch.zeros(1, 1, dec),
            "decoder_embed.weight": torch.randn(dec, dim),
            "decoder_embed.bias": torch.zeros(dec),
            "decoder_pos_embed": torch.zeros(1, 5, dec),
            "decoder_blocks.0.norm1.weight": torch.ones(dec),
            "decoder_blocks.0.cross_attn.q.weight": torch.randn(dec, dec),
            "decoder_norm.weight": torch.ones(dec),
            "decoder_pred.weight": torch.randn(16 * 16 * 3, dec),
            "to_posterior.0.weight": torch.randn(2 * dim, 2 * dim),
            "to_posterior.2.weight": torch.randn(1024, 2 * dim),
            "to_prior.0.weight": torch.randn(2 * dim, dim),
            "to_prior.2.weight": torch.randn(1024, 2 * dim),
        }
    )
    optimizer = {"state": {0: {"step": torch.tensor(10.0), "exp_avg": torch.zeros(3)}}, "param_groups": [{"lr": 1e-4}]}
    args = argparse.Namespace(model=args_model, batch_size=64, epochs=400, blr=1.5e-4, input_size=224, kl_scale=0.01)
    return {"model": model, "optimizer": optimizer, "epoch": 399, "scaler": {"scale": 65536.0}, "args": args}


@pytest.fixture
def tiny(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    return tiny_state_dict(seed=3)


def _direct_model(state_dict):
    model = timm.create_model("vit_tiny_patch16_224", pretrained=False, num_classes=0, **TINY_KWARGS)
    model.load_state_dict(state_dict, strict=True)
    return model.eval()


def test_import_gives_the_same_features_as_the_weights_loaded_directly(tiny, tmp_path):
    pth = tmp_path / "rsp.pth"
    torch.save(authors_checkpoint(tiny), pth)
    path = weights.import_release("tiny", pth)
    assert path.parent == weights.cache_dir() / "weights" / "tiny"
    assert path.name == f"{weights.sha256_file(path)}.safetensors"
    images = torch.randn(2, 3, 32, 32)
    with torch.inference_mode():
        expected = _direct_model(tiny).forward_features(images)
        imported = rsp_zoo.load("tiny").forward_features(images)
        # The file itself, no registry name: its args.model names a 12-block ViT-Ti, which 2 blocks are not.
        with pytest.raises(CheckpointError, match="blocks.2"):
            rsp_zoo.load(pth)
        no_args = tmp_path / "no_args.pth"
        torch.save({k: v for k, v in authors_checkpoint(tiny).items() if k != "args"}, no_args)
        from_pth = rsp_zoo.load(no_args).forward_features(images)  # depth read from the tensors
    assert (imported - expected).abs().max() <= 1e-6
    assert (from_pth - expected).abs().max() <= 1e-6
    # Importing the same release again writes the same bytes (the file is content-addressed).
    assert weights.import_release("tiny", pth) == path


def test_architecture_is_read_from_args_or_from_tensor_shapes(tiny, tmp_path):
    checkpoint = authors_checkpoint(tiny)
    assert release.architecture_from_args(checkpoint["args"]) == "vit_tiny_patch16_224"
    assert release.architecture_from_args(argparse.Namespace(model="rsp_vit_base_patch16")) == "vit_base_patch16_224"
    assert release.infer_architecture(tiny) == ("vit_tiny_patch16_224", {"img_size": 32, "depth": 2})
    del checkpoint["args"]
    pth = tmp_path / "no_args.pth"
    torch.save(checkpoint, pth)
    model = rsp_zoo.load(pth)
    assert model.embed_dim == 192 and len(model.blocks) == 2 and model.patch_embed.img_size == (32, 32)


def test_a_pickle_that_would_run_code_is_refused_without_running_it(tiny, tmp_path):
    marker = tmp_path / "marker"

    class Payload:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    checkpoint = authors_checkpoint(tiny)
    checkpoint["args"] = Payload()
    pth = tmp_path / "evil.pth"
    torch.save(checkpoint, pth)
    with pytest.raises(CheckpointError, match="system") as err:
        weights.import_release("tiny", pth)
    assert "could run code" in str(err.value)
    with pytest.raises(CheckpointError):
        rsp_zoo.load(pth)
    assert not marker.exists()


@pytest.mark.parametrize("dropped", [["norm.weight", "cls_token"], ["blocks.1.attn.qkv.weight"]])
def test_missing_encoder_keys_are_refused_by_name(tiny, tmp_path, dropped):
    checkpoint = authors_checkpoint(tiny)
    for key in dropped:
        del checkpoint["model"][key]
    pth = tmp_path / "partial.pth"
    torch.save(checkpoint, pth)
    with pytest.raises(CheckpointError) as err:
        weights.import_release("tiny", pth)
    assert all(key in str(err.value) for key in dropped)
    assert weights.cached_path("tiny") is None


def test_unexpected_keys_and_the_wrong_architecture_are_refused(tiny, tmp_path):
    checkpoint = authors_checkpoint(tiny)
    checkpoint["model"]["head.weight"] = torch.zeros(10, 192)
    torch.save(checkpoint, tmp_path / "extra.pth")
    with pytest.raises(CheckpointError, match="head.weight"):
        weights.import_release("tiny", tmp_path / "extra.pth")
    torch.save(authors_checkpoint(tiny, args_model="rsp_vit_small_patch16"), tmp_path / "small.pth")
    with pytest.raises(CheckpointError, match="vit_small_patch16_224"):
        weights.import_release("tiny", tmp_path / "small.pth")
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="not a readable"):
        weights.import_release("tiny", tmp_path / "junk.pth")
    with pytest.raises(FileNotFoundError):
        weights.import_release("tiny", tmp_path / "absent.pth")


def test_import_of_other_weights_than_the_manifest_records_is_refused(tiny, tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(sha256="0" * 64, size_bytes=123))
    torch.save(authors_checkpoint(tiny), tmp_path / "rsp.pth")
    with pytest.raises(ChecksumError, match="0" * 64):
        weights.import_release("tiny", tmp_path / "rsp.pth")
    assert not list((weights.cache_dir() / "weights" / "tiny").glob("*.safetensors"))
