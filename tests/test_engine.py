"""The unmeasured path per CPU kind, each engine against eager fp32, the int8 graph's check, `export --int8`."""

from __future__ import annotations

import onnx
import pytest
import torch
from _tiny_model import tiny_vit32

from rsp_zoo.cli._main import main
from rsp_zoo.data._features import extract_features
from rsp_zoo.errors import RspZooError
from rsp_zoo.runtime import _engine as engine_module
from rsp_zoo.runtime import _onnx_quantize as onnx_quantize
from rsp_zoo.runtime import _precision as runtime
from rsp_zoo.runtime._engine import Encoder, check_engine, fastest_engine
from rsp_zoo.runtime._onnx_export import export_onnx
from rsp_zoo.runtime._onnx_quantize import quantize_int8

CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def tiny():
    return tiny_vit32()


@pytest.mark.parametrize("bf16_units", [True, False], ids=["amx-cpu", "avx2-cpu"])
def test_fastest_engine_follows_the_cpu(monkeypatch, bf16_units):
    monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: bf16_units)
    # Unmeasured, a CPU without bf16 units stays in eager fp32: int8 lost to it on batches.
    assert fastest_engine(CPU) == (("torch", "bf16") if bf16_units else ("torch", "fp32"))
    assert check_engine("auto", "auto", CPU) == fastest_engine(CPU)
    assert check_engine("openvino", "auto", CPU) == ("openvino", "fp32")
    assert check_engine("onnxruntime", "auto", CPU) == ("onnxruntime", "int8")
    with pytest.raises(ValueError, match="the openvino backend runs fp32, not int8: use --backend onnxruntime"):
        check_engine("openvino", "int8", CPU)
    with pytest.raises(ValueError, match="the openvino backend runs on the CPU"):
        check_engine("openvino", "fp32", torch.device("meta"))
    monkeypatch.setattr(engine_module.importlib.util, "find_spec", lambda name: None)
    assert engine_module.backend_installed("torch") and not engine_module.backend_installed("openvino")


@pytest.mark.parametrize("int8_dot", [True, False], ids=["vnni-cpu", "avx2-cpu"])
def test_int8_graph_is_verified_with_reduce_range_where_needed(tiny, tmp_path, monkeypatch, int8_dot):
    monkeypatch.setattr(runtime, "cpu_has_int8_dot", lambda: int8_dot)
    fp32 = export_onnx(tiny, tmp_path / "m.onnx", verify=False)
    report = quantize_int8(tiny, fp32.path, tmp_path / "m.int8.onnx", img_size=(32, 32))
    assert report.reduce_range is not int8_dot  # 7-bit weights where u8s8 kernels could saturate
    assert report.ok and set(report.min_cosine) == {"cls", "patch_tokens"}, report.summary()
    assert "MatMulInteger" in {n.op_type for n in onnx.load(str(report.path)).graph.node}
    monkeypatch.setitem(onnx_quantize.INT8_MIN_COSINE, "cls", 1.01)  # no quantised graph can meet it
    strict = quantize_int8(tiny, fp32.path, tmp_path / "strict.onnx", img_size=(32, 32))
    assert not strict.ok and "FAILED" in strict.summary()


def test_encoder_refuses_an_int8_graph_that_fails_its_check(tiny, monkeypatch):
    monkeypatch.setitem(onnx_quantize.INT8_MIN_COSINE, "cls", 1.01)
    with pytest.raises(RspZooError, match="int8 graph strays from fp32"):
        Encoder(tiny, "onnxruntime", "int8")(torch.randn(2, 3, 32, 32))


@pytest.mark.parametrize(
    ("backend", "precision"),
    [("torch", "bf16"), ("onnxruntime", "int8"), ("onnxruntime", "fp32"), ("openvino", "fp32")],
)
def test_encoder_paths_agree_with_eager_fp32_at_any_size(tiny, backend, precision):
    if backend == "openvino":
        pytest.importorskip("openvino", reason="the optional [openvino] extra")
    run = Encoder(tiny, backend, precision)
    for size in ((32, 32), (48, 64)):  # the ONNX paths build one verified graph per size
        x = torch.randn(3, 3, *size)
        with torch.inference_mode():
            expected = extract_features(tiny, x)
        cls, grid = run(x)
        assert grid.shape == expected.patch_grid.shape and cls.dtype == torch.float32
        cosine = torch.nn.functional.cosine_similarity(cls, expected.cls)
        assert float(cosine.min()) > (0.999999 if precision == "fp32" else 0.99)
    assert run.label == f"{backend} {precision}"
    # Per size: the fp32 graph's parity, then the int8 graph's cosine or OpenVINO's own parity.
    assert len(run.checks) == (
        0 if backend == "torch" else 2 if backend == "onnxruntime" and precision == "fp32" else 4
    )


def test_export_int8_command_writes_and_checks_the_quantised_graph(tmp_path, capsys, monkeypatch):
    out = tmp_path / "enc.onnx"
    argv = ["export", "vit_t16_metaworld", "--random-init", "--img-size", "32", "--onnx", str(out), "--int8"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "parity ok" in printed and "int8 vs fp32 cosine" in printed and printed.rstrip().endswith("ok")
    assert "MatMulInteger" in {n.op_type for n in onnx.load(str(out)).graph.node}
    assert (tmp_path / "enc.fp32.onnx").is_file()
    monkeypatch.setitem(onnx_quantize.INT8_MIN_COSINE, "patch_tokens", 1.01)
    assert main(argv) == 1
    assert capsys.readouterr().out.rstrip().endswith("FAILED")
    assert main([*argv, "--no-verify"]) == 0  # still quantised, only the check skipped
    assert "int8 check skipped" in capsys.readouterr().out
    assert main([*argv, "--fp16"]) != 0
    assert "rsp-zoo: error: --int8 quantises a fixed-size fp32 graph: drop --fp16" in capsys.readouterr().err


@pytest.mark.parametrize("bf16_units", [True, False], ids=["amx-cpu", "avx2-cpu"])
def test_probe_encoders_run_the_fastest_path_for_the_cpu(monkeypatch, bf16_units):
    from rsp_zoo.eval.robot.probe import load_encoders

    monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: bf16_units)
    runners = load_encoders("vit_t16_metaworld", baseline=False)
    assert runners["pretrained"].engine.label == ("torch bf16" if bf16_units else "torch fp32")
    exact = load_encoders("vit_t16_metaworld", baseline=False, engine=("torch", "fp32"))
    assert exact["pretrained"].engine.label == "torch fp32"


def test_static_int8_graph_is_qdq_calibrated_on_real_frames_and_checked(tiny, tmp_path):
    fp32 = export_onnx(tiny, tmp_path / "m.onnx", verify=False)
    report = quantize_int8(tiny, fp32.path, tmp_path / "m.qdq.onnx", img_size=(32, 32), method="static")
    ops = {n.op_type for n in onnx.load(str(report.path)).graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops and "MatMulInteger" not in ops
    assert report.method == "static" and report.ok, report.summary()
    run = Encoder(tiny, "onnxruntime", "int8", int8_method="static")
    x = torch.randn(2, 3, 32, 32)
    with torch.inference_mode():
        expected = extract_features(tiny, x).cls
    assert float(torch.nn.functional.cosine_similarity(run(x)[0], expected).min()) > 0.99
    with pytest.raises(ValueError, match="method must be one of dynamic, static"):
        quantize_int8(tiny, fp32.path, tmp_path / "x.onnx", img_size=(32, 32), method="qat")
