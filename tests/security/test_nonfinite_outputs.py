"""Finite weights are checked in the model's dtype, and `verify` fails on non-finite outputs or tolerances."""

from __future__ import annotations

import json

import pytest
import torch
from _core_helpers import tiny_entry, tiny_state_dict, write_manifest
from safetensors.torch import save_file

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.errors import CheckpointError
from rsp_zoo.hub import _sources as weights
from rsp_zoo.hub import _verify as verify


def _float64_beyond_float32(seed: int = 3) -> dict[str, torch.Tensor]:
    state = {k: v.double() for k, v in tiny_state_dict(seed=seed).items()}
    state["blocks.1.mlp.fc2.weight"][0, 3] = 1e300  # finite in float64, Inf in float32
    return state


def test_float64_weights_beyond_float32_are_refused_after_the_cast(tmp_path):
    path = tmp_path / "f64.safetensors"
    save_file(_float64_beyond_float32(), str(path), metadata={"format": "pt", "architecture": "vit_tiny_patch16_224"})
    with pytest.raises(CheckpointError, match=r"blocks\.1\.mlp\.fc2\.weight.*Inf") as err:
        rsp_zoo.load(path)
    assert "float32" in str(err.value)
    pth = tmp_path / "f64.pth"
    torch.save({"model": _float64_beyond_float32()}, pth)
    with pytest.raises(CheckpointError, match="not finite"):
        rsp_zoo.load(pth)


def _overflowing_weights() -> dict[str, torch.Tensor]:
    """Finite float32 weights whose final norm overflows: the [CLS] embedding is Inf."""
    state = tiny_state_dict(seed=4)
    state["norm.weight"] = torch.full_like(state["norm.weight"], 3e38)
    return state


@pytest.mark.parametrize("golden", [False, True])
def test_verify_fails_on_a_non_finite_embedding(golden, tmp_path, monkeypatch, capsys):
    record = None
    if golden:  # a record that a NaN comparison would pass: abs(nan - x) > atol is False
        record = {"image": verify.GOLDEN_IMAGE_ID, "cls_mean": 0.0, "cls_std": 1.0, "cls_norm": 1.0}
        record.update(cls_head=[0.0] * verify.GOLDEN_HEAD, atol=verify.GOLDEN_ATOL)
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(golden=record))
    weights.store_weights("tiny", _overflowing_weights())
    assert cli.main(["verify", "tiny"]) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and "not finite" in out


def test_compare_golden_never_matches_within_nan():
    stats = {"image": verify.GOLDEN_IMAGE_ID, "cls_mean": 0.1, "cls_std": 1.0, "cls_norm": 2.0, "cls_head": [0.1]}
    golden = {**stats, "atol": float("nan")}
    assert any("atol" in p for p in verify.compare_golden(stats, golden))
    assert verify.compare_golden(stats, {**stats, "atol": 1e-3}) == []
    assert verify.compare_golden({**stats, "cls_norm": float("inf")}, {**stats, "atol": 1e-3})


@pytest.mark.parametrize("atol", ["NaN", "Infinity", "0", "-1"])
def test_a_golden_record_with_a_bad_tolerance_is_refused_when_the_manifest_is_read(atol, tmp_path, monkeypatch, capsys):
    golden = {"image": verify.GOLDEN_IMAGE_ID, "cls_mean": 0.0, "cls_std": 1.0, "cls_norm": 1.0, "cls_head": [0.0]}
    path = write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(golden={**golden, "atol": 12345}))
    path.write_text(path.read_text().replace("12345", atol))
    assert json.loads(path.read_text())  # Python's json reads NaN and Infinity
    assert cli.main(["verify", "tiny"]) == 1
    err = capsys.readouterr().err
    assert "atol" in err and len(err.strip().splitlines()) == 1
