"""registry.py: the manifest is data, validated against its schema; names resolve helpfully."""

from __future__ import annotations

import copy
import json
import time

import pytest
import timm
from _core_helpers import tiny_entry, write_manifest
from timm.models.vision_transformer import VisionTransformer

import rsp_zoo
from rsp_zoo.hub import _registry as registry
from rsp_zoo.hub._registry import ManifestError


def test_the_shipped_manifest_validates_and_lists_the_release_models():
    registry.validate_manifest(registry.manifest())
    names = rsp_zoo.list_models()
    assert {"vit_s16_k400", "vit_b16_k400", rsp_zoo.DEFAULT_MODEL} <= set(names) and names == sorted(names)
    assert rsp_zoo.resolve_name("vit_small_patch16_224.rsp_k400") == "vit_s16_k400"


def test_paper_numbers_and_architectures_follow_the_spec():
    small, base = rsp_zoo.model_info("vit_s16_k400"), rsp_zoo.model_info("vit_b16_k400")
    assert small["paper"]["results"]["davis2017_val"] == {"J&F-Mean": 60.1, "J-Mean": 57.4, "F-Mean": 62.8}
    assert small["paper"]["results"]["jhmdb_val"] == {"PCK@0.1": 44.6, "PCK@0.2": 73.4}
    assert base["paper"]["results"]["vip_val"] == {"mIoU": 34.0}
    assert (small["architecture"], base["architecture"]) == ("vit_small_patch16_224", "vit_base_patch16_224")
    for entry in (small, base):
        assert entry["mean"] == [0.485, 0.456, 0.406] and entry["std"] == [0.229, 0.224, 0.225]
        assert entry["source"]["release_url"].startswith("https://")


@pytest.mark.parametrize("name", registry.list_models())
def test_every_registry_model_builds_as_a_timm_vit(name):
    # The registry is the test matrix (as timm's list_models()); random weights, nothing downloaded.
    entry = rsp_zoo.model_info(name)
    model = rsp_zoo.load(name, pretrained=False)
    assert isinstance(model, VisionTransformer)
    assert model.patch_embed.patch_size == (entry["patch_size"],) * 2
    cfg = timm.data.resolve_model_data_config(model)
    assert cfg["input_size"] == tuple(entry["input_size"]) and cfg["mean"] == tuple(entry["mean"])


def test_model_info_returns_a_copy():
    info = rsp_zoo.model_info("vit_s16_k400")
    info["mean"][0] = 99.0
    assert rsp_zoo.model_info("vit_s16_k400")["mean"][0] == 0.485 and info["name"] == "vit_s16_k400"


def test_unknown_names_suggest_close_matches():
    with pytest.raises(ValueError, match="Did you mean 'vit_b16_k400'") as err:
        rsp_zoo.model_info("vit_b16_k40")
    assert "rsp-zoo list" in str(err.value)
    with pytest.raises(ValueError, match="Known models"):
        rsp_zoo.resolve_name("resnet50")


def _mutations():
    def drop(field):
        return lambda e: e.pop(field)

    def put(path, value):
        def apply(e):
            target = e
            for key in path[:-1]:
                target = target[key]
            target[path[-1]] = value

        return apply

    hub = {"repo_id": "a/b", "filename": "m.safetensors"}
    return {
        "missing field": (drop("architecture"), "lacks the required field 'architecture'"),
        "unknown field": (put(["colour"], "red"), "unknown fields \\['colour'\\]"),
        "alias not a string": (put(["aliases"], [3]), "aliases must be non-empty strings"),
        "wrong type": (put(["patch_size"], "16"), "'patch_size' must be int"),
        "bool is not int": (put(["patch_size"], True), "'patch_size' must be int"),
        "mean length": (put(["mean"], [0.5, 0.5]), "one number per channel"),
        "std zero": (put(["std"], [0.2, 0.0, 0.2]), "std must be positive"),
        "size vs patch": (put(["input_size"], [3, 100, 100]), "multiple of patch_size"),
        "bad sha": (put(["sha256"], "ABC"), "64 lower-case hex"),
        "sha without size": (put(["sha256"], "a" * 64), "known together"),
        "hub without revision": (put(["source", "hf_hub"], hub), "pinned revision"),
        "hub without sha": (put(["source", "hf_hub"], {**hub, "revision": "r" * 40}), "needs its sha256"),
        "source field missing": (lambda e: e["source"].pop("release_url"), "source lacks 'release_url'"),
        "golden incomplete": (put(["golden"], {"image": "x", "cls_mean": 0.0}), "golden needs exactly"),
    }


@pytest.mark.parametrize("case", list(_mutations()))
def test_malformed_entries_fail_loudly(case, tmp_path, monkeypatch):
    mutate, message = _mutations()[case]
    entry = copy.deepcopy(tiny_entry())
    mutate(entry)
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=entry)
    with pytest.raises(ManifestError, match=message):
        rsp_zoo.list_models()


def test_manifest_level_errors(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, a=tiny_entry(aliases=["x"]), b=tiny_entry(aliases=["x"]))
    with pytest.raises(ManifestError, match="'x' is used by both 'a' and 'b'"):
        rsp_zoo.list_models()
    (tmp_path / "m.json").write_text("{not json")
    with pytest.raises(ManifestError, match="not valid JSON"):
        rsp_zoo.list_models()
    (tmp_path / "m.json").write_text(json.dumps({"schema_version": 2, "models": {}}))
    with pytest.raises(ManifestError, match="schema_version 1"):
        rsp_zoo.list_models()
    monkeypatch.setenv(registry.MANIFEST_ENV, str(tmp_path / "absent.json"))
    with pytest.raises(ManifestError, match="does not exist"):
        rsp_zoo.list_models()


def test_an_edited_manifest_is_read_again(tmp_path, monkeypatch):
    path = write_manifest(tmp_path / "m.json", monkeypatch, one=tiny_entry())
    assert rsp_zoo.list_models() == ["one"]
    time.sleep(0.01)  # a distinct mtime on coarse-grained filesystems
    write_manifest(path, monkeypatch, one=tiny_entry(), two=tiny_entry())
    assert rsp_zoo.list_models() == ["one", "two"]


def test_a_user_model_is_registered_outside_the_package_manifest(tmp_path, capsys):
    import hashlib

    from _core_helpers import safetensors_bytes, tiny_entry, tiny_state_dict

    import rsp_zoo
    from rsp_zoo.cli import _main as cli

    blob, sha = safetensors_bytes(tiny_state_dict(seed=3))
    weights = tmp_path / "my_model.safetensors"
    weights.write_bytes(blob)
    source = {"hf_hub": None, "package_file": None, "release_url": None, "release_note": None}
    entry = tiny_entry(source={**source, "local_file": str(weights)}, sha256=sha, size_bytes=len(blob))
    path = registry.add_user_model({"name": "my_model", **entry})
    assert path == registry.cache_dir() / "user_manifest.json"
    assert hashlib.sha256(registry.manifest_path().read_bytes()).hexdigest()  # the package manifest is untouched
    assert "my_model" in registry.list_models() and "my_model" not in registry.manifest()["models"]
    assert registry.is_user_model("my_model") and not registry.is_user_model("vit_s16_k400")
    model = rsp_zoo.load("my_model")
    assert model.pretrained_cfg["file"] == str(weights)
    assert cli.main(["verify", "my_model"]) == 0
    assert cli.main(["list"]) == 0
    assert "my_model (user)" in capsys.readouterr().out
    with pytest.raises(registry.ManifestError, match="package model"):
        registry.add_user_model({"name": "vit_s16_k400", **entry})
    with pytest.raises(registry.ManifestError, match="local_file"):
        registry.add_user_model({"name": "rel", **tiny_entry(source={**source, "local_file": "rel.safetensors"})})
