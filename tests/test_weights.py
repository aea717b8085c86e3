"""weights.py: the one weights resolver, against the real huggingface_hub code and a local HTTP Hub."""

from __future__ import annotations

import json
import multiprocessing
import os
import types
from pathlib import Path

import pytest
import torch
from _core_helpers import hosted_entry, safetensors_bytes, tiny_entry, tiny_state_dict, write_manifest
from _core_hfserver import FakeHub, Hosted
from safetensors.torch import load_file

import rsp_zoo
from rsp_zoo.errors import CheckpointError, ChecksumError, WeightsUnavailableError
from rsp_zoo.hub import _sources as weights

REPO = "rsp-test/tiny"


@pytest.fixture
def fake_hub(monkeypatch):
    server = FakeHub().start()
    monkeypatch.setenv("HF_ENDPOINT", server.endpoint)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    yield server
    server.stop()


@pytest.fixture
def tiny_weights():
    state_dict = tiny_state_dict(seed=1)
    blob, sha = safetensors_bytes(state_dict)
    return state_dict, blob, sha


@pytest.fixture
def hosted(fake_hub, tiny_weights, tmp_path, monkeypatch):
    """The tiny model hosted on the fake Hub and registered as 'tiny'."""
    _, blob, sha = tiny_weights
    fake_hub.files[(REPO, "model.safetensors")] = Hosted(blob)
    write_manifest(tmp_path / "manifest.json", monkeypatch, tiny=hosted_entry(REPO, blob, sha))
    return fake_hub.files[(REPO, "model.safetensors")]


def _hf_weight_files() -> list[Path]:
    """Files under the Hub cache's blobs/ and snapshots/ (locks and temporary downloads excluded)."""
    files = [p for p in Path(weights.hf_cache_dir()).rglob("*") if p.is_file() or p.is_symlink()]
    return [p for p in files if {"blobs", "snapshots"} & set(p.parts) and not p.name.endswith(".incomplete")]


def _assert_same_weights(model: torch.nn.Module, state_dict: dict[str, torch.Tensor]) -> None:
    loaded = model.state_dict()
    assert loaded.keys() == state_dict.keys()
    for key, value in state_dict.items():
        assert torch.equal(loaded[key], value), key


def test_cache_dir_honours_rsp_zoo_home(tmp_path, monkeypatch):
    monkeypatch.setenv("RSP_ZOO_HOME", str(tmp_path / "elsewhere"))
    assert weights.cache_dir() == tmp_path / "elsewhere"
    monkeypatch.delenv("RSP_ZOO_HOME")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert weights.cache_dir() == tmp_path / "xdg" / "rsp_zoo"


def test_good_download_is_verified_cached_and_then_works_offline(hosted, fake_hub, tiny_weights, monkeypatch):
    state_dict, blob, sha = tiny_weights
    assert weights.cached_path("tiny") is None
    path = weights.download("tiny", progress=False)
    assert weights.sha256_file(path, use_memo=False) == sha
    assert str(path).startswith(weights.hf_cache_dir())  # the Hub's own cache holds Hub downloads
    assert weights.cached_path("tiny") == path
    model = rsp_zoo.load("tiny")
    _assert_same_weights(model, state_dict)
    assert model.pretrained_cfg["file"] == str(path)
    gets = fake_hub.gets
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    fake_hub.stop()  # nothing to reach any more
    _assert_same_weights(rsp_zoo.load("tiny"), state_dict)
    assert fake_hub.gets == gets


def test_corrupted_download_is_refused_and_not_kept(hosted, fake_hub):
    hosted.corrupt = True
    with pytest.raises(ChecksumError, match="deleted"):
        rsp_zoo.load("tiny")
    assert not _hf_weight_files()
    assert weights.cached_path("tiny") is None
    hosted.corrupt = False  # the Hub is fixed: the next call downloads a good copy
    assert weights.sha256_file(weights.download("tiny", progress=False)) == hosted.sha256


def test_transfer_cut_once_resumes_and_verifies(hosted, fake_hub, monkeypatch):
    monkeypatch.setattr("huggingface_hub.file_download.time", types.SimpleNamespace(sleep=lambda s: None))
    hosted.cuts_left = 1
    path = weights.download("tiny", progress=False)
    assert weights.sha256_file(path, use_memo=False) == hosted.sha256
    assert fake_hub.gets == 2


def test_transfer_cut_every_time_leaves_nothing_trusted(hosted, fake_hub, monkeypatch):
    monkeypatch.setattr("huggingface_hub.file_download.time", types.SimpleNamespace(sleep=lambda s: None))
    hosted.cuts_left = 1000
    with pytest.raises(WeightsUnavailableError, match="retry"):
        weights.download("tiny", progress=False)
    assert weights.cached_path("tiny") is None
    assert not _hf_weight_files()
    hosted.cuts_left = 0
    assert weights.sha256_file(weights.download("tiny", progress=False)) == hosted.sha256


@pytest.mark.parametrize("flag", ["HF_HUB_OFFLINE", "RSP_ZOO_OFFLINE"])
def test_offline_not_cached_says_what_to_do(flag, hosted, fake_hub, monkeypatch):
    monkeypatch.setenv(flag, "1")
    with pytest.raises(WeightsUnavailableError) as err:
        rsp_zoo.load("tiny")
    assert flag in str(err.value) and "rsp-zoo download tiny" in str(err.value)
    assert fake_hub.gets == 0


def _fetch_in_child(queue) -> None:
    try:
        queue.put(("ok", str(weights.download("tiny", progress=False))))
    except BaseException as err:  # report, never hang the parent
        queue.put(("error", repr(err)))


def test_concurrent_loaders_all_succeed_with_one_good_copy(hosted, fake_hub):
    # Forked processes (modules already imported, so the test stays fast) resolve the same weights at
    # once, through the resolver load() uses; torch itself is not used in a forked child (OpenMP).
    hosted.delay_s = 0.01  # a slow transfer, so the processes overlap
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    procs = [context.Process(target=_fetch_in_child, args=(queue,), daemon=True) for _ in range(3)]
    for proc in procs:
        proc.start()
    try:
        results = [queue.get(timeout=60) for _ in procs]
    finally:
        for proc in procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.terminate()
    assert all(status == "ok" for status, _ in results), results
    paths = {path for _, path in results}
    assert len(paths) == 1
    blobs = [p for p in _hf_weight_files() if "blobs" in p.parts]
    assert [p.name for p in blobs] == [hosted.sha256]
    path = paths.pop()
    assert weights.sha256_file(path, use_memo=False) == hosted.sha256
    assert rsp_zoo.load("tiny").pretrained_cfg["file"] == path


def test_no_hosted_copy_points_to_the_release(tmp_path, monkeypatch):
    source = {"hf_hub": None, "package_file": None, "release_url": "https://example.org/rsp.pth", "release_note": None}
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(source=source))
    with pytest.raises(WeightsUnavailableError) as err:
        rsp_zoo.load("tiny")
    assert "https://example.org/rsp.pth" in str(err.value) and "rsp-zoo import tiny FILE" in str(err.value)
    with pytest.raises(WeightsUnavailableError):
        weights.download("tiny")


def test_package_file_loads_offline_with_an_empty_cache(tmp_path, monkeypatch, tiny_weights):
    state_dict, blob, sha = tiny_weights
    shipped = tmp_path / "shipped" / "tiny.safetensors"
    shipped.parent.mkdir()
    shipped.write_bytes(blob)
    package_dir = Path(rsp_zoo.__file__).parent
    source = {
        "hf_hub": None,
        "package_file": os.path.relpath(shipped, package_dir),
        "release_url": None,
        "release_note": None,
    }
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(source=source, sha256=sha, size_bytes=len(blob)))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    assert not weights.cache_dir().exists()
    model = rsp_zoo.load("tiny")
    _assert_same_weights(model, state_dict)
    assert Path(model.pretrained_cfg["file"]).samefile(shipped)
    # A damaged shipped file is refused but, being part of the installation, left in place.
    shipped.write_bytes(blob[:-1] + bytes([blob[-1] ^ 1]))
    with pytest.raises(ChecksumError, match="Reinstall"):
        rsp_zoo.load("tiny")
    assert shipped.exists()


def test_store_weights_is_content_addressed_and_checks_the_manifest(tmp_path, monkeypatch, tiny_weights):
    state_dict, blob, sha = tiny_weights
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    path, got_sha, size = weights.store_weights("tiny", state_dict, provenance={"note": "test"})
    assert path.name == f"{got_sha}.safetensors" and size == path.stat().st_size
    assert weights.sha256_file(path, use_memo=False) == got_sha
    assert json.loads(path.with_suffix(".json").read_text())["note"] == "test"
    assert not list(path.parent.glob("*.partial"))
    assert weights.cached_path("tiny") == path
    for key, value in load_file(path).items():
        assert torch.equal(value, state_dict[key])
    # From a file, and a second model's weights replace the first (one copy per model).
    other = tmp_path / "other.safetensors"
    other.write_bytes(safetensors_bytes(tiny_state_dict(seed=2))[0])
    path2, sha2, _ = weights.store_weights("tiny", other)
    assert weights.cached_path("tiny") == path2 and not path.exists()
    (tmp_path / "junk.safetensors").write_bytes(b"junk")
    with pytest.raises(CheckpointError, match="not a valid safetensors"):
        weights.store_weights("tiny", tmp_path / "junk.safetensors")
    assert sorted(p.name for p in path2.parent.iterdir()) == sorted([".lock", path2.name, f"{sha2}.json"])
    # The manifest records other weights: refused, nothing kept.
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(sha256="f" * 64, size_bytes=len(blob)))
    with pytest.raises(ChecksumError, match="not the published weights"):
        weights.store_weights("tiny", state_dict)
    assert not (path.parent / f"{got_sha}.safetensors").exists()


def test_damaged_cache_file_is_deleted_and_refused(tmp_path, monkeypatch, tiny_weights):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    path, _, _ = weights.store_weights("tiny", tiny_weights[0])
    data = bytearray(path.read_bytes())
    data[-1] ^= 1
    path.write_bytes(bytes(data))
    with pytest.raises(ChecksumError, match="deleted"):
        rsp_zoo.load("tiny")
    assert not path.exists()
    assert weights.cached_path("tiny") is None


def test_hf_hub_name_of_a_registry_model_uses_the_manifest(hosted, tiny_weights):
    model = rsp_zoo.load(f"hf-hub:{REPO}")
    _assert_same_weights(model, tiny_weights[0])
    assert model.pretrained_cfg["tag"] == "tiny"


def test_hf_hub_timm_repo_outside_the_registry(fake_hub, tiny_weights):
    state_dict, blob, _ = tiny_weights
    config = {
        "architecture": "vit_tiny_patch16_224",
        "num_classes": 0,
        "model_args": {"img_size": 32, "depth": 2},
        "pretrained_cfg": {"input_size": [3, 32, 32], "mean": [0.5, 0.5, 0.5], "std": [0.5, 0.5, 0.5], "crop_pct": 1.0},
    }
    fake_hub.files[("someone/vit", "model.safetensors")] = Hosted(blob)
    fake_hub.files[("someone/vit", "config.json")] = Hosted(json.dumps(config).encode())
    model = rsp_zoo.load("hf-hub:someone/vit")
    _assert_same_weights(model, state_dict)
    assert model.pretrained_cfg["mean"] == (0.5, 0.5, 0.5) and model.pretrained_cfg["crop_pct"] == 1.0
    # A copy that does not match the sha256 the Hub reports for it is refused; a missing repo is explained.
    fake_hub.files[("someone/bad", "model.safetensors")] = Hosted(blob, corrupt=True)
    fake_hub.files[("someone/bad", "config.json")] = Hosted(json.dumps(config).encode())
    with pytest.raises(ChecksumError):
        rsp_zoo.load("hf-hub:someone/bad")
    with pytest.raises(WeightsUnavailableError, match="hf-hub:nobody/none"):
        rsp_zoo.load("hf-hub:nobody/none")
    with pytest.raises(ValueError, match="ORG/REPO"):
        rsp_zoo.load("hf-hub:no-slash")


def test_missing_package_file_says_to_reinstall(tmp_path, monkeypatch):
    source = {"hf_hub": None, "package_file": "weights/absent.safetensors", "release_url": None, "release_note": None}
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(source=source, sha256="0" * 64, size_bytes=1))
    with pytest.raises(WeightsUnavailableError, match="reinstall rsp-zoo"):
        rsp_zoo.load("tiny")


@pytest.mark.parametrize(
    ("declared", "label"),
    [
        ({}, "none yet"),
        ({"release_url": "https://example.org/r.pth"}, "release (rsp-zoo import)"),
        (
            {"hf_hub": {"repo_id": "o/r", "filename": "m.safetensors", "revision": "0123456789abcdef"}},
            "hf-hub:o/r@01234567",
        ),
        (  # a Hub copy outranks the release link, as it does when weights are resolved
            {
                "hf_hub": {"repo_id": "o/r", "filename": "m.safetensors", "revision": "f" * 40},
                "release_url": "https://x",
            },
            "hf-hub:o/r@ffffffff",
        ),
        ({"package_file": "weights/m.safetensors", "release_url": "https://x"}, "package"),
        ({"local_file": "/somewhere/m.safetensors"}, "user file"),
    ],
)
def test_the_listed_source_is_the_first_declared_one_in_the_resolution_order(declared, label):
    from rsp_zoo.hub._sources import source_label

    entry = tiny_entry()
    entry["source"].update(declared)
    assert source_label(entry) == label
