"""verify.py: re-hashing and the golden [CLS] check catch wrong weights and wrong preprocessing."""

from __future__ import annotations

import pytest
from _core_helpers import tiny_entry, tiny_state_dict, write_manifest

import rsp_zoo
from rsp_zoo.hub import _sources as weights
from rsp_zoo.hub import _verify as verify


@pytest.fixture
def stored(tmp_path, monkeypatch):
    """'tiny' with imported weights and the golden record computed from them."""
    manifest = tmp_path / "m.json"
    write_manifest(manifest, monkeypatch, tiny=tiny_entry())
    path, _, _ = weights.store_weights("tiny", tiny_state_dict(seed=8))
    golden = verify.golden_stats(rsp_zoo.load("tiny"))
    write_manifest(manifest, monkeypatch, tiny=tiny_entry(golden=golden))
    return manifest, path, golden


def test_golden_image_and_stats_are_deterministic(stored):
    _, _, golden = stored
    image = verify.golden_image()
    assert image.shape == (240, 320, 3) and image.dtype.name == "uint8" and 10 < image.mean() < 245
    assert verify.golden_stats(rsp_zoo.load("tiny")) == golden
    assert len(golden["cls_head"]) == verify.GOLDEN_HEAD


def test_verify_passes_for_the_right_weights_and_preprocessing(stored):
    report = verify.verify("tiny")
    assert report.ok, report.summary
    assert "[ok] sha256" in report.summary and "[ok] golden" in report.summary


def test_verify_catches_wrong_weights(stored):
    weights.store_weights("tiny", tiny_state_dict(seed=9))  # other weights, hash-consistent in themselves
    report = verify.verify("tiny")
    assert not report.ok and "[FAIL] golden" in report.summary


def test_verify_catches_wrong_preprocessing(stored, monkeypatch):
    manifest, _, golden = stored
    write_manifest(manifest, monkeypatch, tiny=tiny_entry(golden=golden, std=[0.25, 0.25, 0.25]))
    assert not verify.verify("tiny").ok


def test_verify_catches_a_damaged_file_and_a_missing_one(stored):
    _, path, _ = stored
    data = bytearray(path.read_bytes())
    data[100] ^= 1
    path.write_bytes(bytes(data))
    report = verify.verify("tiny")
    assert not report.ok and "sha256" in report.summary
    assert path.exists()  # verify reports, never deletes
    with pytest.raises(rsp_zoo.ChecksumError, match="deleted"):
        rsp_zoo.load("tiny")  # loading removes the damaged copy: now it is missing
    report = verify.verify("tiny")
    assert not report.ok and "not available locally" in report.summary


def test_compare_golden_reports_each_difference(stored):
    _, _, golden = stored
    moved = {**golden, "cls_mean": golden["cls_mean"] + 1.0}
    assert verify.compare_golden(golden, golden) == []
    assert verify.compare_golden(moved, golden)[0].startswith("cls_mean")
    assert "this version computes" in verify.compare_golden(golden, {**golden, "image": "older image"})[0]
