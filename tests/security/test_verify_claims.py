"""`verify` says what it checked: an import record, or only a file's own name."""

from __future__ import annotations

from _core_helpers import safetensors_bytes, tiny_entry, tiny_state_dict, write_manifest

from rsp_zoo.hub import _sources as weights
from rsp_zoo.hub import _verify as verify


def test_a_file_copied_into_the_cache_is_not_called_recorded(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    blob, sha = safetensors_bytes(tiny_state_dict(seed=5))
    path = weights.cache_dir() / "weights" / "tiny" / f"{sha}.safetensors"
    path.parent.mkdir(parents=True)
    path.write_bytes(blob)
    summary = verify.verify("tiny").summary
    assert "recorded at import" not in summary
    assert "no import record" in summary


def test_an_imported_file_matches_its_record(tmp_path, monkeypatch):
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    weights.store_weights("tiny", tiny_state_dict(seed=5))
    summary = verify.verify("tiny").summary
    assert "matches the import record" in summary and "no import record" not in summary
