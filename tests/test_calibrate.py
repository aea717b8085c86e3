"""The measured engine choice: candidates per CPU kind, the gate, never slower than eager, and its cache."""

from __future__ import annotations

import json
import multiprocessing

import numpy as np
import pytest
import torch
from _fake_engine import fake_engines
from _tiny_model import tiny_vit32
from PIL import Image

from rsp_zoo.cli._main import main
from rsp_zoo.data._features import extract_features
from rsp_zoo.embed._files import embed, load_embeddings
from rsp_zoo.runtime import _calibrate as calibrate
from rsp_zoo.runtime import _engine as engine_module
from rsp_zoo.runtime import _precision as runtime
from rsp_zoo.runtime._calibrate import (
    Choice,
    batch_bucket,
    cache_key,
    cache_path,
    cached_choice,
    choose_engine,
    store_choice,
)

EXACT_ONNX = [("torch", "fp32"), ("onnxruntime", "fp32")]


@pytest.fixture(scope="module")
def tiny():
    return tiny_vit32()


@pytest.fixture(params=[True, False], ids=["amx-cpu", "no-bf16-cpu"])
def bf16_units(request, monkeypatch) -> bool:
    monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: request.param)
    return request.param


def test_batch_buckets():
    assert [batch_bucket(b) for b in (1, 2, 8, 9, 32, 500)] == [1, 8, 8, 32, 32, 32]
    with pytest.raises(ValueError, match="batch size must be >= 1"):
        batch_bucket(0)


@pytest.mark.parametrize("openvino", [True, False], ids=["openvino", "no-openvino"])
def test_candidates_follow_the_cpu(monkeypatch, bf16_units, openvino):
    monkeypatch.setattr(calibrate, "backend_installed", lambda b: b != "openvino" or openvino)
    found = calibrate.candidates()
    assert found[0] == ("torch", "fp32")  # the reference is always measured, first
    assert (("torch", "bf16") in found) is bf16_units  # emulated bf16 is never timed
    assert (("openvino", "fp32") in found) is openvino
    assert {("onnxruntime", "fp32"), ("onnxruntime", "int8")} <= set(found)  # the gate decides on int8


def test_fastest_engine_that_holds_the_gate_wins(tiny, monkeypatch, bf16_units):
    engines = [("torch", "fp32"), *([("torch", "bf16")] if bf16_units else []), ("onnxruntime", "fp32")]
    engines.append(("openvino", "fp32"))
    seconds = {("torch", "fp32"): 1.0, ("torch", "bf16"): 0.2, ("onnxruntime", "fp32"): 0.8, ("openvino", "fp32"): 0.1}
    # OpenVINO is fastest but strays (as an int8 graph would); bf16 holds the gate on the AMX CPU.
    cosines = {("openvino", "fp32"): 0.9995, ("torch", "bf16"): 0.99995}
    fake_engines(monkeypatch, engines, seconds, cosines)
    choice, run = choose_engine(tiny, torch.randn(3, 3, 32, 32), use_cache=False)
    assert choice.engine == (("torch", "bf16") if bf16_units else ("onnxruntime", "fp32"))
    assert run.engine == choice.engine and choice.measured_batch == 8 and choice.key["bucket"] == 8
    assert "openvino fp32" in choice.rejected and "0.999500 < 0.9999" in choice.rejected["openvino fp32"]
    assert choice.rates["torch fp32"] == pytest.approx(8.0)
    text = "\n".join(choice.explain())
    assert f"{' '.join(choice.engine)}: " in text and "<- chosen" in text and "not eligible" in text


def test_never_slower_than_eager_and_broken_runtimes_are_skipped(tiny, monkeypatch, bf16_units):
    engines = [("torch", "fp32"), ("onnxruntime", "fp32"), ("openvino", "fp32")]
    seconds = {("torch", "fp32"): 1.0, ("onnxruntime", "fp32"): 0.97, ("openvino", "fp32"): 0.01}
    fake_engines(monkeypatch, engines, seconds, broken={("openvino", "fp32")})
    choice, _ = choose_engine(tiny, torch.randn(1, 3, 32, 32), use_cache=False)
    assert choice.engine == ("torch", "fp32")  # 3% faster is inside the noise margin
    assert choice.rejected["openvino fp32"] == "RuntimeError: this runtime cannot run the graph here"
    assert "no engine holding the exact gate" in choice.explain()[-1]
    fake_engines(monkeypatch, [("torch", "fp32")], seconds, broken={("torch", "fp32")})
    with pytest.raises(RuntimeError, match="cannot run"):  # the reference itself failing is an error
        choose_engine(tiny, torch.randn(1, 3, 32, 32), use_cache=False)


def test_auto_encoder_calibrates_once_per_size_and_bucket_and_matches_eager(tiny, monkeypatch):
    monkeypatch.setattr(calibrate, "candidates", lambda: list(EXACT_ONNX))
    run = calibrate.CalibratedEngine(tiny)
    x = torch.randn(10, 3, 32, 32)
    cls, grid = run(x)
    with torch.inference_mode():
        expected = extract_features(tiny, x)
    torch.testing.assert_close(cls, expected.cls, atol=1e-4, rtol=0)
    assert grid.shape == expected.patch_grid.shape
    choice = run.choices[((32, 32), 32)]
    assert choice.source == "measured" and set(choice.rates) == {"torch fp32", "onnxruntime fp32"}
    assert run.label == f"auto: 32x32 b32 {' '.join(choice.engine)}"
    # The same size and bucket again, and a second encoder: no new measurement (the cache answers).
    monkeypatch.setattr(calibrate, "measure", lambda *a: pytest.fail("measured again"))
    run(x[:9])
    again = calibrate.CalibratedEngine(tiny)
    again(x)
    assert again.choices[((32, 32), 32)].source == "cache"
    assert again.choices[((32, 32), 32)].engine == choice.engine
    # The graph checks of the engine that runs are reported, whether it was measured or read from the cache.
    exact_graph = choice.engine == ("onnxruntime", "fp32")
    assert any("fp32 graph: max abs diff" in c for c in run.checks + again.checks) is exact_graph
    assert len(again.checks) == len(run.checks)
    assert "from the calibration cache" in again.choices[((32, 32), 32)].explain()[0]
    # each_bucket=False: a short last batch reuses the size's engine instead of calibrating.
    again.each_bucket = False
    again(x[:1])
    assert list(again.choices) == [((32, 32), 32)]


def _choice(key: dict, engine=("onnxruntime", "fp32"), when: str = "2026-12-16 10:00:00 UTC") -> Choice:
    timed = {"torch fp32": 1.0, "onnxruntime fp32": 2.0}  # both held the gate: a record the cache trusts
    return Choice(engine, key, measured_batch=1, rates=timed, cosines=dict.fromkeys(timed, 1.0), measured_at=when)


def test_cache_key_goes_stale_with_cpu_versions_weights_and_shape(tiny, monkeypatch):
    key = cache_key(tiny, (32, 32), 1)
    store_choice(_choice(key))
    assert cached_choice(cache_key(tiny, (32, 32), 1)).engine == ("onnxruntime", "fp32")
    assert cached_choice(cache_key(tiny, (32, 32), 8)) is None
    assert cached_choice(cache_key(tiny, (48, 32), 1)) is None
    other = tiny_vit32()
    with torch.no_grad():
        other.norm.weight.add_(1.0)
    assert cached_choice(cache_key(other, (32, 32), 1)) is None  # other weights
    monkeypatch.setattr(calibrate, "_version", lambda package: "99.0")  # onnxruntime / openvino upgraded
    assert cached_choice(cache_key(tiny, (32, 32), 1)) is None
    monkeypatch.undo()
    monkeypatch.setattr(runtime, "cpu_model", lambda: "Another CPU")
    assert cached_choice(cache_key(tiny, (32, 32), 1)) is None
    monkeypatch.setattr(torch, "__version__", "9.9.9")
    stale = cache_key(tiny, (32, 32), 1)
    assert stale["torch"] == "9.9.9" and cached_choice(stale) is None


@pytest.mark.parametrize(
    "content",
    [b"", b'{"version": 1, "entries": {"x": ', b"\x00\xff not json", b"[]", b'{"version": 99, "entries": {}}'],
    ids=["empty", "truncated", "binary", "a-list", "other-version"],
)
def test_corrupt_cache_is_a_miss_and_is_rewritten(content):
    key = {"k": 1}
    path = cache_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(content)
    assert cached_choice(key) is None
    store_choice(_choice(key))
    assert cached_choice(key).engine == ("onnxruntime", "fp32")
    assert json.loads(path.read_text())["version"] == calibrate.CACHE_VERSION


def test_malformed_entry_is_a_miss():
    key = {"k": 2}
    store_choice(_choice(key))
    data = json.loads(cache_path().read_text())
    (entry,) = data["entries"].values()
    del entry["rates"]
    cache_path().write_text(json.dumps(data))
    assert cached_choice(key) is None
    entry["rates"], entry["engine"] = {}, ["torch"]
    cache_path().write_text(json.dumps(data))
    assert cached_choice(key) is None


def test_cache_keeps_the_newest_entries(monkeypatch):
    monkeypatch.setattr(calibrate, "MAX_CACHE_ENTRIES", 3)
    for i in range(5):
        store_choice(_choice({"k": i}, when=f"2026-12-16 10:00:0{i} UTC"))
    assert [cached_choice({"k": i}) is not None for i in range(5)] == [False, False, True, True, True]


def _writer(worker: int, count: int) -> None:
    for i in range(count):
        store_choice(_choice({"worker": worker, "i": i}))


def test_concurrent_writers_lose_no_entry():
    context = multiprocessing.get_context("fork")  # the children only read and write the JSON file
    workers = [context.Process(target=_writer, args=(w, 6)) for w in range(4)]
    for process in workers:
        process.start()
    for process in workers:
        process.join(60)
    assert [p.exitcode for p in workers] == [0] * 4
    assert all(cached_choice({"worker": w, "i": i}) for w in range(4) for i in range(6))
    assert len(json.loads(cache_path().read_text())["entries"]) == 24
    assert not list(cache_path().parent.glob("*.partial"))


def test_embed_explain_prints_the_calibrated_choice(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(calibrate, "candidates", lambda: list(EXACT_ONNX))
    monkeypatch.setattr("rsp_zoo.embed._files.ONNX_MIN_IMAGES", 3)  # a big job, in miniature
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(5):
        Image.fromarray(rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)).save(folder / f"{i}.png")
    out = tmp_path / "emb.npy"
    argv = ["embed", "vit_t16_metaworld", str(folder), "--out", str(out), "--random-init", "--img-size", "32"]
    assert main([*argv, "--batch-size", "4", "--no-progress", "--explain"]) == 0
    printed = capsys.readouterr().out
    assert "engine for 32x32 inputs, batch bucket 8:" in printed and "measured now" in printed
    assert "torch fp32:" in printed and "onnxruntime fp32:" in printed and "<- chosen" in printed
    _, header = load_embeddings(out)
    assert (header["backend"], header["precision"]) in EXACT_ONNX and header["explain"][0].startswith("engine for")
    assert main([*argv, "--fp32", "--no-progress", "--explain", "--overwrite"]) == 0
    assert "torch fp32: asked for" in capsys.readouterr().out
    assert main([*argv, "--precision", "exact", "--no-progress", "--explain", "--overwrite"]) == 0
    assert "holding the exact gate" in capsys.readouterr().out or load_embeddings(out)[1]["engine"].startswith("exact")
    result = embed(tiny_vit32(), [folder], precision="auto", progress=False)  # 5 >= 3 images: calibrated
    assert result.metadata["engine"].startswith("auto: 32x32 b8")


def test_openvino_backend_falls_out_when_not_installed(monkeypatch):
    monkeypatch.setattr(engine_module.importlib.util, "find_spec", lambda name: None)
    assert ("openvino", "fp32") not in calibrate.candidates()
    bf16 = [("torch", "bf16")] if runtime.cpu_has_native_bf16() else []
    assert calibrate.candidates() == [("torch", "fp32"), *bf16]


INT8_ENGINES = [("torch", "fp32"), ("onnxruntime", "fp32"), ("onnxruntime", "int8")]
INT8_SECONDS = {("torch", "fp32"): 1.0, ("onnxruntime", "fp32"): 0.9, ("onnxruntime", "int8"): 0.5}


def test_auto_admits_int8_by_the_task_gate_where_no_bf16_is_and_exact_never(tiny, monkeypatch, bf16_units):
    """int8 at cosine 0.999 with its neighbours kept: "auto" takes it on a CPU without bf16 units (and
    records that the task gate admitted it); "exact" keeps today's 0.9999 gate on every CPU."""
    fake_engines(monkeypatch, INT8_ENGINES, INT8_SECONDS, {("onnxruntime", "int8"): 0.999})
    x = torch.randn(16, 3, 32, 32)
    auto, exact = calibrate.CalibratedEngine(tiny), calibrate.CalibratedEngine(tiny, precision="exact")
    auto(x), exact(x)
    (chosen,), (kept,) = auto.choices.values(), exact.choices.values()
    assert kept.engine == ("onnxruntime", "fp32") and kept.gate == "exact" and "0.999000 < 0.9999" in str(kept.rejected)
    assert chosen.engine == (("onnxruntime", "fp32") if bf16_units else ("onnxruntime", "int8"))
    assert chosen.gate == ("exact" if bf16_units else "task") and exact.label.startswith("exact: 32x32 b32")
    assert (chosen.key != kept.key) is not bf16_units  # one entry per gate: neither answers for the other
    assert cached_choice(chosen.key).gate == chosen.gate and cached_choice(kept.key).gate == "exact"
    if not bf16_units:
        measured = chosen.measures["onnxruntime int8"]
        assert measured["patch_neighbours"] == measured["cls_neighbours"] == 1.0 and "task gate" in chosen.explain()[-1]


def test_the_task_gate_refuses_int8_that_scrambles_the_neighbours(tiny, monkeypatch):
    monkeypatch.setattr(runtime, "cpu_has_native_bf16", lambda: False)
    int8 = ("onnxruntime", "int8")
    fake_engines(monkeypatch, INT8_ENGINES, INT8_SECONDS, {int8: 0.9995}, scrambled={int8})
    choice, _ = choose_engine(tiny, torch.randn(16, 3, 32, 32), gate=calibrate.gate_for("auto"), use_cache=False)
    assert choice.engine == ("onnxruntime", "fp32")
    assert "patch top-7 neighbours kept" in choice.rejected["onnxruntime int8"]
    assert choice.cosines["onnxruntime int8"] > 0.995  # the cosine alone would have let it through


def test_exact_is_one_more_precision_everywhere(tiny, monkeypatch):
    from rsp_zoo.embed._files import resolve_engine
    from rsp_zoo.envs.gym import FrameEmbedder

    cpu = torch.device("cpu")
    assert "exact" in engine_module.PRECISIONS
    assert engine_module.check_engine("auto", "exact", cpu) == engine_module.fastest_engine(cpu)  # unmeasured
    assert engine_module.check_engine("onnxruntime", "exact", cpu) == ("onnxruntime", "fp32")  # never its int8
    assert resolve_engine("auto", "exact", cpu, 10_000) == ("auto", "exact")
    assert resolve_engine("auto", "exact", cpu, 3) == engine_module.fastest_engine(cpu)
    assert isinstance(calibrate.make_engine(tiny, "auto", "exact"), calibrate.CalibratedEngine)
    assert FrameEmbedder(tiny, precision="exact").engine.gate is calibrate.EXACT
