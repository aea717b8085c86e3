"""Manifest entries set checked architecture kwargs only; a broken user manifest hides none of the package's models."""

from __future__ import annotations

import json

import pytest
import torch
from _core_helpers import tiny_entry, write_manifest

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.hub import _registry as registry


class _Payload:
    """Unpickling it creates ``marker``: the sign that a pickle ran code."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _payload_file(tmp_path):
    marker = tmp_path / "payload-ran"
    payload = tmp_path / "x.pth"
    torch.save({"model": _Payload(marker)}, payload)
    return payload, marker


def _user_manifest(**entries):
    path = registry.user_manifest_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"schema_version": 1, "models": entries}))
    return path


@pytest.mark.parametrize("architecture", ["vit_tiny_patch16_224", "deit_tiny_patch16_224"])
def test_a_user_entry_naming_a_checkpoint_runs_nothing_and_hides_nothing(architecture, tmp_path, capsys):
    payload, marker = _payload_file(tmp_path)
    kwargs = {"checkpoint_path": str(payload)}
    _user_manifest(evil=tiny_entry(architecture=architecture, model_kwargs=kwargs))
    assert cli.main(["list"]) == 0
    out, err = capsys.readouterr()
    assert "vit_t16_metaworld" in out and "evil" not in out
    assert "checkpoint_path" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert cli.main(["info", "vit_t16_metaworld"]) == 0
    assert cli.main(["info", "evil"]) == 1
    err = capsys.readouterr().err
    assert "user manifest" in err and "checkpoint_path" in err and len(err.strip().splitlines()) == 1
    assert not marker.exists()


def test_param_count_never_hands_unchecked_kwargs_to_timm(tmp_path):
    payload, marker = _payload_file(tmp_path)
    entry = tiny_entry(architecture="deit_tiny_patch16_224", model_kwargs={"checkpoint_path": str(payload)})
    assert cli._param_count(entry) is None
    assert cli._param_count(tiny_entry(architecture="hf-hub:org/repo")) is None
    assert not marker.exists()


@pytest.mark.parametrize(
    ("field", "value", "named"),
    [
        ("model_kwargs", {"checkpoint_path": "/x.pth"}, "checkpoint_path"),
        ("model_kwargs", {"pretrained_cfg_overlay": {"file": "/x"}}, "pretrained_cfg_overlay"),
        ("model_kwargs", {"no_such_kwarg": 1}, "no_such_kwarg"),
        ("model_kwargs", {"depth": "2"}, "depth"),
        ("model_kwargs", {"global_pool": "evil"}, "global_pool"),
        ("architecture", "hf-hub:org/repo", "architecture"),
        ("architecture", "local-dir:/tmp/x", "architecture"),
        ("interpolation", "evil", "interpolation"),
        ("crop_mode", "evil", "crop_mode"),
        ("crop_pct", 0, "crop_pct"),
    ],
)
def test_the_package_manifest_is_checked_the_same_way(field, value, named, tmp_path, monkeypatch, capsys):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(**{field: value}))
    assert cli.main(["list"]) == 1
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_a_broken_user_manifest_leaves_the_package_models_usable(tmp_path, capsys):
    path = _user_manifest(mine=tiny_entry(interpolation="evil"))
    before = path.read_bytes()
    with pytest.warns(UserWarning, match="interpolation"):
        model = rsp_zoo.load("vit_t16_metaworld", pretrained=False)
    assert model.pretrained_cfg["interpolation"] == "bicubic"
    with pytest.raises(ValueError, match="user's own models are not known.*interpolation"):
        rsp_zoo.load("mine", pretrained=False)
    # Adding a model must not replace the broken file (its other entries would be lost).
    with pytest.raises(registry.ManifestError, match="fix or delete"):
        registry.add_user_model({"name": "other", **tiny_entry()})
    assert path.read_bytes() == before
    path.write_bytes(b"\xff\xfe not json")
    assert cli.main(["list"]) == 0
    err = capsys.readouterr().err
    assert "user manifest" in err and "Traceback" not in err


def test_a_user_entry_with_good_kwargs_still_loads(tmp_path):
    _user_manifest(mine=tiny_entry(model_kwargs={"img_size": 32, "depth": 2, "num_heads": 3, "qkv_bias": True}))
    assert rsp_zoo.load("mine", pretrained=False).blocks[0].attn.num_heads == 3
    assert cli._param_count(rsp_zoo.model_info("mine")) > 0


def test_embed_with_a_broken_user_manifest_is_one_line_and_the_package_model_still_embeds(tmp_path, capsys):
    import numpy as np
    from PIL import Image

    _user_manifest(mine=tiny_entry(interpolation="evil"))
    image = tmp_path / "i.png"
    Image.fromarray(np.zeros((40, 40, 3), np.uint8)).save(image)
    assert cli.main(["embed", "mine", str(image), "--out", str(tmp_path / "a.npy")]) == 1
    err = capsys.readouterr().err
    assert "interpolation" in err and "Traceback" not in err and not (tmp_path / "a.npy").exists()
    assert cli.main(["embed", "vit_t16_metaworld", str(image), "--out", str(tmp_path / "b.npy")]) == 0
    assert np.isfinite(np.load(tmp_path / "b.npy")).all()
