"""Ten kinds of broken .safetensors file: `import` and `load` each give one line naming the problem."""

from __future__ import annotations

import json
import pickle
import struct

import pytest
import torch
from _core_helpers import safetensors_bytes, tiny_entry, tiny_state_dict, write_manifest

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.errors import CheckpointError
from rsp_zoo.hub import _sources as weights


def _header(obj) -> bytes:
    body = json.dumps(obj).encode()
    return struct.pack("<Q", len(body)) + body


def _good() -> bytes:
    return safetensors_bytes(tiny_state_dict(seed=6))[0]


def _bad_offsets() -> bytes:
    return _header({"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 4096]}}) + b"\0" * 16


BROKEN = {
    "truncated": lambda: _good()[:-100],
    "empty": lambda: b"",
    "shorter_than_its_length_field": lambda: b"\x10\0\0",
    "huge_header_length": lambda: struct.pack("<Q", 1 << 60) + b"{}",
    "non_json_header": lambda: struct.pack("<Q", 12) + b"not json!!!!",
    "header_not_an_object": lambda: _header([1, 2, 3]),
    "bad_offsets": _bad_offsets,
    "unknown_dtype": lambda: _header({"w": {"dtype": "F99", "shape": [1], "data_offsets": [0, 4]}}) + b"\0" * 4,
    "zip": None,  # a torch.save zip archive renamed
    "pickle": lambda: pickle.dumps({"model": {}}),
}


@pytest.mark.parametrize("kind", sorted(BROKEN))
def test_broken_file_is_one_line_error(kind, tmp_path, monkeypatch, capsys):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    path = tmp_path / f"{kind}.safetensors"
    if kind == "zip":
        torch.save({"model": tiny_state_dict(seed=6)}, path)
    else:
        path.write_bytes(BROKEN[kind]())
    assert cli.main(["import", "tiny", str(path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("rsp-zoo: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    assert str(path) in err and "safetensors" in err
    assert not list((weights.cache_dir() / "weights").rglob("*.safetensors"))
    with pytest.raises(CheckpointError, match=str(path)):
        rsp_zoo.load(path)


def test_a_good_safetensors_file_imports(tmp_path, monkeypatch, capsys):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    path = tmp_path / "good.safetensors"
    path.write_bytes(_good())
    assert cli.main(["import", "tiny", str(path)]) == 0
    assert weights.cached_path("tiny") is not None
