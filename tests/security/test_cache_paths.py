"""Nothing is written or deleted outside the cache: links out of it, names with path parts, publish folders."""

from __future__ import annotations

import json

import pytest
from _core_helpers import safetensors_bytes, tiny_entry, tiny_state_dict, write_manifest
from _drive_server import DriveFile, FakeDrive

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.errors import CachePathError
from rsp_zoo.hub import _publish as publish
from rsp_zoo.hub import _registry as registry
from rsp_zoo.hub import _release_download as release_download
from rsp_zoo.hub import _sources as weights


def _snapshot(folder):
    return {p.name: p.read_bytes() for p in folder.iterdir()}


@pytest.fixture
def outside(tmp_path):
    """A folder of the user's outside the cache: a mis-hashed weights file with its record, and another file."""
    folder = tmp_path / "outside"
    folder.mkdir()
    (folder / f"{'ab' * 32}.safetensors").write_bytes(b"not weights")
    (folder / f"{'ab' * 32}.json").write_text("{}")
    (folder / "keep.safetensors").write_bytes(b"precious")
    return folder


@pytest.mark.parametrize("linked", ["weights/tiny", "weights"])
def test_a_cache_folder_linking_out_is_refused_and_nothing_outside_changes(linked, outside, tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    link = weights.cache_dir() / linked
    link.parent.mkdir(parents=True, exist_ok=True)
    if linked == "weights":
        files = _snapshot(outside)
        (outside / "tiny").mkdir()
        for name, content in files.items():
            (outside / "tiny" / name).write_bytes(content)
    link.symlink_to(outside, target_is_directory=True)
    before = {p: p.read_bytes() for p in outside.rglob("*") if p.is_file()}
    weights_file = tmp_path / "w.safetensors"
    weights_file.write_bytes(safetensors_bytes(tiny_state_dict(seed=1))[0])

    assert cli.main(["import", "tiny", str(weights_file)]) == 1
    with pytest.raises(CachePathError, match="leads out of the cache"):
        rsp_zoo.load("tiny")
    with pytest.raises(CachePathError):
        weights.store_weights("tiny", tiny_state_dict(seed=2))
    assert cli.main(["list"]) == 0 and cli.main(["info", "tiny"]) == 0
    assert {p: p.read_bytes() for p in outside.rglob("*") if p.is_file()} == before


def test_the_cli_names_the_link(outside, tmp_path, monkeypatch, capsys):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    link = weights.cache_dir() / "weights" / "tiny"
    link.parent.mkdir(parents=True)
    link.symlink_to(outside)
    assert cli.main(["verify", "tiny"]) == 1
    assert "leads out of the cache" in capsys.readouterr().out
    weights_file = tmp_path / "w.safetensors"
    weights_file.write_bytes(safetensors_bytes(tiny_state_dict(seed=1))[0])
    assert cli.main(["import", "tiny", str(weights_file)]) == 1
    err = capsys.readouterr().err
    assert str(link) in err and "Remove the link" in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("name", ["../../../{here}/trav", "a/b", ".hidden", "..", "a\x00b", "a\\b", ""])
def test_names_with_path_parts_are_refused_where_manifests_are_read_and_written(name, tmp_path, monkeypatch, capsys):
    name = name.format(here=tmp_path.name)
    path = registry.user_manifest_path()
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({"schema_version": 1, "models": {name: tiny_entry()}}))
    weights_file = tmp_path / "w.safetensors"
    weights_file.write_bytes(safetensors_bytes(tiny_state_dict(seed=1))[0])
    assert cli.main(["import", name, str(weights_file)]) == 1
    assert "not allowed" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.safetensors"]  # nothing written beside the cache
    path.unlink()
    with pytest.raises(registry.ManifestError, match="not allowed"):
        registry.add_user_model({"name": name, **tiny_entry()})
    assert not path.exists()
    monkeypatch.setenv(registry.MANIFEST_ENV, str(tmp_path / "m.json"))
    (tmp_path / "m.json").write_text(json.dumps({"schema_version": 1, "models": {"ok": tiny_entry(aliases=[name])}}))
    with pytest.raises(registry.ManifestError, match="not allowed|non-empty"):
        rsp_zoo.list_models()


@pytest.fixture
def drive_release(tmp_path, monkeypatch):
    server = FakeDrive().start()
    monkeypatch.setenv(release_download.DRIVE_ENDPOINT_ENV, server.endpoint)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    server.files["someId"] = DriveFile(b"\x80\x02" + b"x" * 50_000)
    source = {"hf_hub": None, "package_file": None, "release_url": "https://drive.google.com/open?id=someId"}
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(source={**source, "release_note": None}))
    yield server
    server.stop()


@pytest.mark.parametrize("linked", [".tiny.pth.partial", ".tiny.pth.validator"])
def test_a_linked_partial_download_is_never_written_through(linked, drive_release, tmp_path, capsys):
    victim = tmp_path / "victim.bin"
    victim.write_bytes(b"precious")
    downloads = weights.cache_dir() / "downloads"
    downloads.mkdir(parents=True)
    (downloads / linked).symlink_to(victim)
    assert cli.main(["download", "tiny", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert linked in err and "symlink" in err and len(err.strip().splitlines()) == 1
    assert victim.read_bytes() == b"precious" and drive_release.body_gets == 0


def test_a_downloads_folder_linking_out_is_refused(drive_release, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    weights.cache_dir().mkdir(parents=True)
    (weights.cache_dir() / "downloads").symlink_to(elsewhere)
    with pytest.raises(CachePathError, match="leads out of the cache"):
        weights.download("tiny", progress=False)
    assert list(elsewhere.iterdir()) == [] and drive_release.requests == 0


def _mine(folder):
    folder.mkdir()
    (folder / "README.md").write_text("my own card")
    (folder / "config.json").write_text("{}")
    (folder / "notes.txt").write_text("mine")
    return _snapshot(folder)


def test_publish_refuses_a_non_empty_folder_unless_overwrite(tmp_path, capsys):
    out = tmp_path / "folder"
    before = _mine(out)
    assert cli.main(["publish", rsp_zoo.DEFAULT_MODEL, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "not empty" in err and "--overwrite" in err and len(err.strip().splitlines()) == 1
    assert _snapshot(out) == before
    assert cli.main(["publish", rsp_zoo.DEFAULT_MODEL, "--out", str(out), "--overwrite"]) == 0
    after = _snapshot(out)
    assert sorted(after) == sorted([*publish.FILES, "notes.txt"]) and after["notes.txt"] == b"mine"
    assert after["README.md"] != before["README.md"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder"]  # no scratch folder left


@pytest.mark.parametrize("existing", [False, True])
def test_a_publish_failing_part_way_leaves_the_folder_as_it_was(existing, tmp_path, monkeypatch):
    out = tmp_path / "folder"
    before = _mine(out) if existing else None

    def broken(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(publish, "model_card", broken)
    with pytest.raises(OSError, match="disk full"):
        publish.publish(rsp_zoo.DEFAULT_MODEL, out, overwrite=True)
    assert (_snapshot(out) == before) if existing else not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == (["folder"] if existing else [])


@pytest.mark.parametrize("repo_id", ["../..", "./x", "org/..", ".org/repo", "org/re--po", "org/repo/", "o rg/r"])
def test_publish_checks_the_repo_id(repo_id, tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["publish", rsp_zoo.DEFAULT_MODEL, "--out", str(tmp_path / "f"), "--repo-id", repo_id])
    assert exit_.value.code == 2 and "expected ORG/REPO" in capsys.readouterr().err
    with pytest.raises(ValueError, match="not ORG/REPO"):
        publish.publish(rsp_zoo.DEFAULT_MODEL, tmp_path / "f", repo_id=repo_id)
    assert not (tmp_path / "f").exists()
