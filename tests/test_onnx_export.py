"""ONNX export: graph shape and names, parity in onnxruntime, the options, and the CLI's verdict."""

from __future__ import annotations

import copy

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import rsp_zoo
from rsp_zoo.cli._main import main
from rsp_zoo.data._features import extract_features
from rsp_zoo.runtime import _onnx_export as export_module
from rsp_zoo.runtime._onnx_export import ExportReport, ParityCheck, export_onnx, fixed_size_copy


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    return rsp_zoo.load("vit_t16_metaworld", pretrained=False)


def _ops(path) -> set[str]:
    return {node.op_type for node in onnx.load(str(path)).graph.node}


def test_fixed_size_export_has_no_resize_and_matches_pytorch(tiny, tmp_path):
    report = export_onnx(tiny, tmp_path / "m.onnx", img_size=(32, 48))
    assert report.ok, report.checks
    assert {(c.label, c.batch) for c in report.checks} == {("random", 1), ("random", 7), ("real", 1), ("real", 7)}
    assert report.max_abs_diff < 1e-4
    assert "Resize" not in _ops(report.path)  # the position table was resampled ahead of export
    session = ort.InferenceSession(str(report.path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["images"]
    assert [o.name for o in session.get_outputs()] == ["cls", "patch_tokens"]
    # A batch size never traced, against eager PyTorch at that size (which resamples on the fly).
    x = torch.randn(3, 3, 32, 48)
    cls, tokens = session.run(None, {"images": x.numpy()})
    with torch.no_grad():
        ref = extract_features(tiny, x)
    assert cls.shape == (3, 192) and tokens.shape == (3, 6, 192)
    np.testing.assert_allclose(cls, ref.cls.numpy(), atol=1e-4)
    np.testing.assert_allclose(tokens, ref.patch_grid.flatten(1, 2).numpy(), atol=1e-4)


def test_dynamic_size_with_preprocessing_in_graph(tiny, tmp_path):
    report = export_onnx(tiny, tmp_path / "d.onnx", img_size=32, dynamic_size=True, preprocess_in_graph=True)
    assert report.ok, report.checks
    assert {c.size for c in report.checks} == {(32, 32), (48, 16)}  # two sizes, one graph
    assert report.input_shape == ["batch", "height", "width", 3]
    session = ort.InferenceSession(str(report.path), providers=["CPUExecutionProvider"])
    frames = np.random.default_rng(0).integers(0, 256, (2, 64, 80, 3), dtype=np.uint8)
    cls, tokens = session.run(None, {"frames": frames})
    with torch.no_grad():
        ref = extract_features(tiny, rsp_zoo.preprocess(tiny, resize=False)(frames))
    assert tokens.shape == (2, 20, 192)
    np.testing.assert_allclose(cls, ref.cls.numpy(), atol=1e-4)


def test_dynamic_size_at_the_models_own_size(tiny, tmp_path):
    sized = copy.deepcopy(tiny)
    sized.set_input_size(img_size=(32, 32))  # the traced size is now the model's grid (2x2)
    report = export_onnx(sized, tmp_path / "own.onnx", img_size=32, dynamic_size=True, batch_sizes=(1,))
    assert report.ok, report.checks
    assert {c.size for c in report.checks} == {(32, 32), (48, 16)}


def test_fp16_export_is_checked_against_fp32(tiny, tmp_path):
    report = export_onnx(tiny, tmp_path / "h.onnx", img_size=32, fp16=True, batch_sizes=(1,))
    assert report.fp16 and report.ok
    assert 1e-5 < report.max_abs_diff < 0.1  # fp16 rounding is visible but small
    initializers = onnx.load(str(report.path)).graph.initializer
    assert any(t.data_type == onnx.TensorProto.FLOAT16 for t in initializers)


def test_bad_options_raise_value_errors(tiny, tmp_path):
    with pytest.raises(ValueError, match="opset 18"):
        export_onnx(tiny, tmp_path / "x.onnx", dynamic_size=True, opset=17, verify=False)
    with pytest.raises(ValueError, match="multiples of the patch size"):
        export_onnx(tiny, tmp_path / "x.onnx", img_size=40, verify=False)
    for opset in (11, 30):
        with pytest.raises(ValueError, match="choose 14 to 20"):
            export_onnx(tiny, tmp_path / "x.onnx", opset=opset, verify=False)


def test_fixed_size_copy_leaves_the_model_alone(tiny):
    before = tiny.pos_embed.detach().clone()
    fixed = fixed_size_copy(tiny, (32, 32))
    assert fixed.pos_embed.shape == (1, 5, 192) and not fixed.dynamic_img_size
    assert torch.equal(tiny.pos_embed, before) and tiny.dynamic_img_size


def test_report_fails_over_the_tolerance(tmp_path):
    def report(diff: float, fp16: bool = False) -> ExportReport:
        check = ParityCheck("random", 1, (32, 32), {"cls": diff, "patch_tokens": diff / 2}, output_scale=4.0)
        tolerance = 2e-2 if fp16 else 1e-4
        return ExportReport(tmp_path, 18, fp16, False, False, "images", [], {}, tolerance, [check])

    assert report(5e-5).ok and not report(2e-4).ok
    assert report(5e-2, fp16=True).ok and not report(0.1, fp16=True).ok  # relative to the output scale
    assert not ExportReport(tmp_path, 18, False, False, False, "images", [], {}, 1e-4).ok  # nothing checked


def test_export_command_prints_the_parity_and_succeeds(tmp_path, capsys):
    # In-process main(): the console script itself is driven by test_cli's subprocess tests.
    out = tmp_path / "cli.onnx"
    assert main(["export", "vit_t16_metaworld", "--random-init", "--img-size", "32", "--onnx", str(out)]) == 0
    printed = capsys.readouterr().out
    assert out.is_file()
    assert "parity ok" in printed
    assert printed.count("onnxruntime vs PyTorch") == 4  # random + real, batch 1 and 7
    assert "output cls: float32 [batch, 192]" in printed and "output patch_tokens: float32 [batch, 4, 192]" in printed


def test_export_command_fails_when_parity_fails(tmp_path, capsys, monkeypatch):
    # A tolerance no float computation can meet: the command must report FAILED and exit 1.
    monkeypatch.setattr(export_module, "FP32_TOLERANCE", 0.0)
    argv = ["export", "vit_t16_metaworld", "--random-init", "--img-size", "32", "--onnx", str(tmp_path / "f.onnx")]
    assert main(argv) == 1
    assert "parity FAILED" in capsys.readouterr().out
