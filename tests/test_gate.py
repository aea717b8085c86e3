"""The accuracy gates: the task gate refuses features that keep the cosine but lose the neighbours."""

from __future__ import annotations

import math

import pytest
import torch

from rsp_zoo.runtime import _precision as runtime
from rsp_zoo.runtime._calibrate import gate_for
from rsp_zoo.runtime._gate import EXACT, TASK, agreement, gate_problem


def _shared(batch: int, patches: int, spread: float, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """[CLS] (B, D) and a patch grid (B, 4, patches / 4, D) close to one shared direction, as ViT tokens are."""
    generator = torch.Generator().manual_seed(seed)
    base = torch.zeros(64)
    base[0] = 1.0

    def near(*shape: int) -> torch.Tensor:
        return base + spread * torch.randn(*shape, 64, generator=generator)

    return near(batch), near(batch, 4, patches // 4)


def _noisy(features: tuple[torch.Tensor, torch.Tensor], strength: float) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(1)
    return tuple(
        t + strength * t.norm(dim=-1, keepdim=True) / 8 * torch.randn(t.shape, generator=generator) for t in features
    )


def test_the_same_features_hold_both_gates():
    ref = _shared(16, 16, 0.1)
    measured = agreement(ref, ref)
    assert measured.cls_cosine == pytest.approx(1.0) and set(measured.measures.values()) == {1.0}
    assert gate_problem(EXACT, measured) is None and gate_problem(TASK, measured) is None


def test_scrambled_neighbours_with_a_high_cosine_are_refused():
    """Each image and patch takes another's features: every cosine stays above even the exact gate's
    0.9999 (the shared direction dominates), but who is nearest to whom is lost."""
    ref = _shared(32, 16, 0.001)
    cls, grid = ref
    scrambled = (cls.roll(1, dims=0), grid.flatten(1, 2).roll(3, dims=1).reshape(grid.shape))
    measured = agreement(ref, scrambled)
    assert measured.cls_cosine > 0.9999 and gate_problem(EXACT, measured) is None  # the cosine cannot tell
    assert measured.measures["patch_neighbours"] < 0.5 and measured.measures["cls_neighbours"] < 0.5
    assert "patch top-7 neighbours kept" in gate_problem(TASK, measured)
    only_cls = agreement(ref, (scrambled[0], grid))  # the patches kept, the [CLS] neighbourhoods lost
    assert only_cls.measures["patch_neighbours"] == 1.0 and "[CLS] top-5 neighbours kept" in gate_problem(
        TASK, only_cls
    )


def test_small_noise_holds_the_task_gate_and_large_noise_does_not():
    ref = _shared(16, 16, 0.1)
    small, large = agreement(ref, _noisy(ref, 0.02)), agreement(ref, _noisy(ref, 0.5))
    assert gate_problem(TASK, small) is None
    assert gate_problem(EXACT, small) is not None  # below 0.9999: only the task gate admits it
    assert gate_problem(TASK, large) is not None


def test_a_linear_read_out_ignores_a_shared_offset_but_not_noise_on_the_spread():
    """The same vector added to every [CLS] lowers the cosine and moves no read-out; noise the size of the
    batch's own spread keeps a high cosine (the shared direction) and ruins the read-out."""
    cls, grid = _shared(16, 16, 0.01)
    offset = agreement((cls, grid), (cls + 0.05 * torch.ones(64), grid))
    assert offset.measures["cls_variation"] == pytest.approx(1.0) and offset.cls_cosine < 0.9999
    generator = torch.Generator().manual_seed(2)
    noisy = agreement((cls, grid), (cls + 0.01 * torch.randn(cls.shape, generator=generator), grid))
    assert noisy.cls_cosine > 0.995 and noisy.measures["cls_variation"] < 0.5
    assert "kept" in gate_problem(TASK, noisy)


def test_what_a_small_batch_cannot_measure_is_not_held_against_it():
    cls, grid = _shared(2, 16, 0.1)
    measured = agreement((cls, grid), (cls, grid))
    assert (
        measured.measures["cls_neighbours"] is None and measured.measures["patch_neighbours"] == 1.0
    )  # 2 images: the other is nearest
    assert "[CLS] variation kept not measurable" in measured.describe()
    one = agreement((cls[:1], grid[:1, :1, :1]), (cls[:1], grid[:1, :1, :1]))  # one patch of one frame
    assert one.measures["patch_neighbours"] is None and gate_problem(TASK, one) is None  # exact: nothing to show
    strays = agreement((cls[:1], grid[:1]), _noisy((cls[:1], grid[:1]), 0.02))  # int8-like, on one frame
    assert 0.995 < strays.cls_cosine < 0.9999 and strays.measures["patch_neighbours"] > 0.9
    assert "not measurable on this batch (it needs 3 images)" in gate_problem(TASK, strays)


def test_non_finite_features_fail_every_gate():
    cls, grid = _shared(4, 16, 0.1)
    broken = grid.clone()
    broken[0, 0, 0, 0] = math.nan
    measured = agreement((cls, grid), (cls, broken))
    assert math.isnan(measured.cls_cosine)
    assert "nan" in gate_problem(EXACT, measured) and "nan" in gate_problem(TASK, measured)


@pytest.mark.parametrize("bf16_units", [True, False], ids=["amx-cpu", "no-bf16-cpu"])
def test_the_gate_of_a_precision(monkeypatch, bf16_units):
    monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: bf16_units)
    assert gate_for("exact") is EXACT
    assert gate_for("auto") is (EXACT if bf16_units else TASK)  # int8 is admitted by the tasks where no bf16 is
    with pytest.raises(ValueError, match="auto or exact"):
        gate_for("fp32")
    assert "0.9999" in EXACT.describe() and "top-7 neighbours" in TASK.describe()
