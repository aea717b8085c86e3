"""What a weights file records must agree with its tensors; a malformed file is one clear line, never a traceback."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
import timm
import torch
from _core_helpers import TINY_KWARGS, tiny_state_dict
from _core_hfserver import FakeHub, Hosted
from PIL import Image
from safetensors.torch import save, save_file

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.errors import CheckpointError

ARCH = "vit_tiny_patch16_224"


def _file(path, kwargs=None, architecture=ARCH, state=None):
    meta = {"format": "pt", "architecture": architecture}
    if kwargs is not None:
        meta["model_kwargs"] = json.dumps(kwargs)
    save_file(state or tiny_state_dict(seed=0), str(path), metadata=meta)
    return path


@pytest.mark.parametrize(
    ("kwargs", "architecture", "named"),
    [
        ({"img_size": 224, "depth": 2}, ARCH, "img_size=224"),  # the 32-px table would be resampled
        ({"img_size": 32, "depth": 12}, ARCH, "depth=12"),
        ({"img_size": 32, "depth": 2, "embed_dim": 384}, ARCH, "embed_dim=384"),
        ({"img_size": 32, "depth": 2, "global_pool": "avg", "fc_norm": False}, ARCH, "global_pool=.avg"),
        ({"img_size": 32, "depth": 2, "fc_norm": False}, ARCH, "fc_norm"),
        ({"img_size": 32, "depth": 2, "pre_norm": True}, ARCH, "pre_norm"),
        ({"img_size": 32, "depth": 2}, "vit_tiny_patch16_clip_quickgelu_224", "quickgelu"),
        ({"img_size": 32, "depth": 2}, "vit_base_patch16_clip_224", "clip"),
        ({"img_size": 32, "depth": 2}, "hf-hub:org/repo", "hf-hub"),
        ({"img_size": 32, "depth": 2}, "local-dir:/tmp/x", "local-dir"),
        ({"img_size": 32, "depth": 2}, "5", "'5'"),
        ({"img_size": 32, "depth": 2, "num_heads": 5}, ARCH, "5 heads"),
    ],
)
def test_a_record_the_tensors_contradict_is_refused_naming_the_conflict(kwargs, architecture, named, tmp_path):
    path = _file(tmp_path / "m.safetensors", kwargs, architecture)
    for pretrained in (True, False):
        with pytest.raises(CheckpointError, match=named) as err:
            rsp_zoo.load(path, pretrained=pretrained)
        assert "\n" not in str(err.value)


def test_the_head_count_comes_from_the_record_and_the_sizes_from_the_tensors(tmp_path):
    path = _file(tmp_path / "m.safetensors", {**TINY_KWARGS, "num_heads": 6})
    model = rsp_zoo.load(path)
    assert model.blocks[0].attn.num_heads == 6 and model.patch_embed.img_size == (32, 32)
    assert model.global_pool == "token" and model.has_class_token


def test_a_hub_config_contradicting_its_weights_is_refused(monkeypatch):
    hub = FakeHub().start()
    monkeypatch.setenv("HF_ENDPOINT", hub.endpoint)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    try:
        for repo, config in {
            "o/size": {"architecture": ARCH, "model_args": {"img_size": 224, "depth": 2}},
            "o/pool": {"architecture": ARCH, "model_args": {**TINY_KWARGS, "global_pool": "avg"}},
            "o/arch": {"architecture": 5, "model_args": TINY_KWARGS},
            "o/interp": {"architecture": ARCH, "model_args": TINY_KWARGS, "pretrained_cfg": {"interpolation": "evil"}},
        }.items():
            hub.files[(repo, "model.safetensors")] = Hosted(save(tiny_state_dict(seed=1)))
            hub.files[(repo, "config.json")] = Hosted(json.dumps(config).encode())
            with pytest.raises(CheckpointError, match=r"img_size=224|global_pool|5|interpolation"):
                rsp_zoo.load(f"hf-hub:{repo}")
    finally:
        hub.stop()


def test_a_trainer_checkpoint_of_a_non_standard_width_loads_as_its_model_config_records(tmp_path):
    torch.manual_seed(0)
    direct = timm.create_model(ARCH, num_classes=0, embed_dim=48, num_heads=2, **TINY_KWARGS).eval()
    config = {"arch": "rsp_vit_tiny_patch16", "img_size": 32, "patch_size": 16, "embed_dim": 48, "depth": 2}
    config.update(num_heads=2, mlp_ratio=4.0, decoder_depth=1)
    path = tmp_path / "checkpoint-00000010.pth"
    torch.save({"model": direct.state_dict(), "model_config": config, "args": {"arch": config["arch"]}}, path)
    model = rsp_zoo.load(path)
    assert model.embed_dim == 48 and model.blocks[0].attn.num_heads == 2
    x = torch.randn(1, 3, 32, 32)
    with torch.inference_mode():
        assert torch.equal(model(x), direct(x))
    # A model_config the tensors contradict (a file cut short, or another run's config) is refused.
    torch.save({"model": direct.state_dict(), "model_config": {**config, "depth": 4}, "args": {}}, path)
    with pytest.raises(CheckpointError, match="depth=4"):
        rsp_zoo.load(path)


def _header_file(path, header: dict, data: bytes = b"") -> None:
    blob = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(blob)) + blob + data)


def _broken(tmp_path, case: str):
    path = tmp_path / ("w.pth" if case.startswith("pth") else "w.safetensors")
    state = tiny_state_dict(seed=0)
    if case == "pth a":
        path.write_bytes(b"a")
    elif case == "pth R":
        path.write_bytes(b"R")
    elif case == "pth random":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif case == "pth int keys":
        torch.save({"model": {0: state["cls_token"], **state}}, path)
    elif case == "float shape":
        _header_file(path, {"cls_token": {"dtype": "F32", "shape": [1.5, 2], "data_offsets": [0, 12]}}, b"\0" * 12)
    elif case in ("metadata str", "metadata list"):
        meta = "x" if case == "metadata str" else ["x"]
        tensor = {"dtype": "F32", "shape": [1], "data_offsets": [0, 4]}
        _header_file(path, {"__metadata__": meta, "a": tensor}, b"\0" * 4)
    elif case == "1-D pos_embed":
        state["pos_embed"] = state["pos_embed"].flatten()
        save_file(state, str(path), metadata={"format": "pt"})
    elif case.startswith("arch "):
        save_file(state, str(path), metadata={"format": "pt", "architecture": case[5:]})
    return path


@pytest.mark.parametrize(
    "case",
    [
        "pth a", "pth R", "pth random", "pth int keys", "float shape", "metadata str", "metadata list",
        "1-D pos_embed", "arch hf-hub:org/repo", "arch local-dir:/tmp", "arch 5",
    ],
)  # fmt: skip
def test_a_broken_weights_file_is_one_clear_line(case, tmp_path, capsys):
    path = _broken(tmp_path, case)
    image = tmp_path / "i.png"
    Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(image)
    assert cli.main(["embed", str(path), str(image), "--out", str(tmp_path / "o.npy")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("rsp-zoo: error: ") and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "o.npy").exists()
