"""Hub failures read as what they are, retries are bounded, and local commands send no request."""

from __future__ import annotations

import os
import pickle
import time

import pytest
import torch
from _core_helpers import hosted_entry, safetensors_bytes, tiny_entry, tiny_state_dict, write_manifest

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.errors import CheckpointError, WeightsUnavailableError

REPO = "rsp-test/tiny"


@pytest.fixture
def hosted(recorder, tmp_path, monkeypatch):
    blob, sha = safetensors_bytes(tiny_state_dict(seed=1))
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=hosted_entry(REPO, blob, sha))
    return recorder


@pytest.mark.parametrize(
    "status, needle",
    [
        (404, "not found.*repo id.*revision"),
        (500, "server error.*try again later"),
        (429, "rate.limit.*try again later"),
    ],
)
def test_hub_failures_are_told_apart_quickly(hosted, status, needle):
    hosted.status = status
    start = time.monotonic()
    with pytest.raises(WeightsUnavailableError, match=needle) as err:
        rsp_zoo.load("tiny")
    assert "connection" not in str(err.value)
    assert time.monotonic() - start < 15 and len(hosted.requests) <= 4, hosted.requests


def test_commands_that_need_no_network_send_no_request(hosted, capsys):
    assert cli.main(["list"]) == 0
    assert cli.main(["info", "tiny"]) == 0
    assert cli.main(["verify", "tiny"]) == 1
    capsys.readouterr()
    assert hosted.requests == []


def _custom_pickle(path):
    class Evil:
        def __reduce__(self):
            return (os.getcwd, ())

    with open(path, "wb") as handle:
        pickle.dump({"model": Evil()}, handle)


@pytest.mark.parametrize("kind", ["legacy_pickle_with_code", "zip_with_code", "truncated_zip"])
def test_refusals_never_suggest_weights_only_false(kind, tmp_path):
    path = tmp_path / f"{kind}.pth"
    if kind == "legacy_pickle_with_code":
        _custom_pickle(path)
    elif kind == "zip_with_code":
        torch.save({"model": {"x": torch.zeros(1)}, "args": time.struct_time((2024,) * 9)}, path)
    else:
        torch.save({"model": tiny_state_dict()}, path)
        path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(CheckpointError) as err:
        rsp_zoo.load(path)
    assert "weights_only" not in str(err.value)


def test_a_directory_and_a_symlink_loop_are_named_as_such(tmp_path, monkeypatch, capsys):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    folder = tmp_path / "dir.safetensors"
    folder.mkdir()
    loop = tmp_path / "loop.safetensors"
    loop.symlink_to(loop)
    with pytest.raises(IsADirectoryError, match="is a directory"):
        rsp_zoo.load(folder)
    with pytest.raises(OSError, match="symlink loop"):
        rsp_zoo.load(loop)
    for path, needle in ((folder, "is a directory"), (loop, "symlink loop")):
        assert cli.main(["import", "tiny", str(path)]) == 1
        assert needle in capsys.readouterr().err
