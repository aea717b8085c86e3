"""Listing never deletes, and removing a bad cache file never follows a link out of the cache."""

from __future__ import annotations

import pytest
from _core_helpers import tiny_entry, tiny_state_dict, write_manifest

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.errors import ChecksumError
from rsp_zoo.hub import _sources as weights


@pytest.fixture
def linked(tmp_path, monkeypatch):
    """A cache entry that is a symlink, named for another hash, to a precious file outside the cache."""
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    precious = tmp_path / "precious.safetensors"
    precious.write_bytes(b"x" * 1000)
    link = weights.cache_dir() / "weights" / "tiny" / f"{'ab' * 32}.safetensors"
    link.parent.mkdir(parents=True)
    link.symlink_to(precious)
    return precious, link


def test_list_and_info_delete_nothing(linked, capsys):
    precious, link = linked
    assert cli.main(["list"]) == 0
    assert cli.main(["info", "tiny"]) == 0
    assert precious.read_bytes() == b"x" * 1000 and link.is_symlink()
    assert "corrupt" in capsys.readouterr().out


def test_removal_unlinks_the_link_only(linked):
    precious, link = linked
    with pytest.raises(ChecksumError):
        rsp_zoo.load("tiny")
    assert precious.read_bytes() == b"x" * 1000
    assert not link.is_symlink() and not link.exists()


def test_a_corrupt_file_goes_with_its_record(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    path, _, _ = weights.store_weights("tiny", tiny_state_dict(seed=4))
    record = path.with_suffix(".json")
    assert record.is_file()
    path.write_bytes(path.read_bytes()[:-8] + b"\0" * 8)
    with pytest.raises(ChecksumError, match="deleted"):
        rsp_zoo.load("tiny")
    assert not path.exists() and not record.exists()
