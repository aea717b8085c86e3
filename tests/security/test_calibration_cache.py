"""A hand-edited or corrupt calibration.json is named in one warning, ignored, measured again and rewritten;
a cached engine runs only if its record held the code's gate and it holds it again on the job's first batch."""

from __future__ import annotations

import json
import math
import warnings

import numpy as np
import pytest
import torch
from _fake_engine import fake_engines
from _tiny_model import tiny_vit32
from PIL import Image

from rsp_zoo.cli import main
from rsp_zoo.runtime import _calibrate as calibrate
from rsp_zoo.runtime._calibrate import cache_path, choose_engine
from rsp_zoo.runtime._gate import EXACT, TASK

INT8 = ("onnxruntime", "int8")
ONNX = ("onnxruntime", "fp32")
ENGINES = [("torch", "fp32"), ONNX, INT8]
SECONDS = {("torch", "fp32"): 1.0, ONNX: 0.5, INT8: 0.25}
STRAYS = {INT8: 0.999}  # the fastest engine, below the 0.9999 gate: never the honest choice


@pytest.fixture(scope="module")
def tiny():
    return tiny_vit32()


@pytest.fixture
def fakes(monkeypatch):
    fake_engines(monkeypatch, ENGINES, SECONDS, STRAYS)


def _choose(model, batch: int = 8, gate=EXACT):
    """choose_engine on a batch of ``batch`` frames, and the warnings it gave about the cache file."""
    x = torch.randn(batch, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        choice, _ = choose_engine(model, x, gate=gate)
    return choice, [str(w.message) for w in caught if str(cache_path()) in str(w.message)]


def _entries() -> dict:
    return json.loads(cache_path().read_text())["entries"]


def _assert_measured_again_and_rewritten(model, choice, said: list[str], fragment: str) -> None:
    assert len(said) == 1 and fragment in said[0] and said[0].endswith("ignored, measuring again"), said
    assert choice.source == "measured" and choice.engine == ONNX
    assert any(fragment in line and "calibration cache not used" in line for line in choice.explain())
    assert list(_entries().values()) == [choice.to_json()]  # the bad record is replaced, not kept
    again, said = _choose(model)
    assert again.source == "cache" and again.engine == ONNX and not said


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (b"\x00\xff not json", "is not JSON"),
        (b'{"version": 1, "entries": {"x": ', "is not JSON"),
        (b"", "is not JSON"),
        (b"[" * 100_000, "is not JSON"),  # nested past the parser's recursion limit
        (b"[]", "holds an array, not an object"),
        (b'"calibration"', "holds a string, not an object"),
        (b'{"entries": {}}', "field 'version' is None"),
        (b'{"version": 2}', "field 'entries' is null"),
        (b'{"version": 2, "entries": []}', "field 'entries' is an array"),
    ],
    ids=["binary", "truncated", "empty", "nested", "a-list", "a-string", "no-version", "no-entries", "entries-list"],
)
def test_corrupt_file_is_named_once_then_measured_and_rewritten(tiny, fakes, content, fragment):
    cache_path().parent.mkdir(parents=True, exist_ok=True)
    cache_path().write_bytes(content)
    choice, said = _choose(tiny)
    _assert_measured_again_and_rewritten(tiny, choice, said, fragment)


def test_oversized_file_and_another_versions_file(tiny, fakes, monkeypatch):
    cache_path().parent.mkdir(parents=True, exist_ok=True)
    cache_path().write_text(json.dumps({"version": 99, "entries": {}}))
    choice, said = _choose(tiny)  # another rsp-zoo's file: a plain miss, replaced without a word
    assert choice.source == "measured" and not said and len(_entries()) == 1
    monkeypatch.setattr("rsp_zoo.runtime._calibration_cache.MAX_CACHE_BYTES", 4000)  # one entry takes about 1 kB
    cache_path().write_text(json.dumps({"version": 1, "entries": {}, "padding": "x" * 8000}))
    choice, said = _choose(tiny)
    _assert_measured_again_and_rewritten(tiny, choice, said, "bytes, more than a calibration cache holds")


def _set(field: str, value):
    def edit(entry):
        *path, last = field.split(".")
        target = entry
        for name in path:
            target = target[name]
        target[last] = value
        return entry

    return edit


def _drop(field: str):
    return lambda entry: {k: v for k, v in entry.items() if k != field}


ENTRY_EDITS = {
    "nan-rate": (_set("rates.onnxruntime fp32", math.nan), "field 'rates' gives onnxruntime fp32 nan"),
    "string-rate": (_set("rates.onnxruntime fp32", "fast"), "field 'rates' gives onnxruntime fp32 'fast'"),
    "negative-rate": (_set("rates.onnxruntime fp32", -16.0), "field 'rates' gives onnxruntime fp32 -16.0"),
    "zero-rate": (_set("rates.torch fp32", 0), "field 'rates' gives torch fp32 0"),
    "infinite-rate": (_set("rates.onnxruntime fp32", math.inf), "field 'rates' gives onnxruntime fp32 inf"),
    "no-such-path": (_set("engine", ["onnxruntime", "fp16"]), "field 'engine' is ['onnxruntime', 'fp16']"),
    "engine-a-string": (_set("engine", "onnxruntime fp32"), "field 'engine' is 'onnxruntime fp32'"),
    "unknown-rate-name": (_set("rates.tpu int4", 99.0), "field 'rates' names 'tpu int4', which is no engine"),
    "unknown-cosine-name": (_set("cosines.gpu", 1.0), "field 'cosines' names 'gpu'"),
    "string-cosine": (_set("cosines.onnxruntime fp32", "1"), "field 'cosines' gives onnxruntime fp32 '1'"),
    "cosine-above-one": (_set("cosines.onnxruntime fp32", 2.0), "field 'cosines' gives onnxruntime fp32 2.0"),
    "no-cosines": (_drop("cosines"), "field 'cosines' is missing"),
    "no-engine": (_drop("engine"), "field 'engine' is missing"),
    "no-key": (_drop("key"), "field 'key' is missing"),
    "key-a-string": (_set("key", "x"), "field 'key' is a string, not an object"),
    "unknown-backend": (_set("engine", ["tensorrt", "fp32"]), "field 'engine' is ['tensorrt', 'fp32']"),
    "engine-three-parts": (_set("engine", ["torch", "fp32", "x"]), "field 'engine' is ['torch', 'fp32', 'x']"),
    "nan-cosine": (
        _set("cosines.onnxruntime fp32", math.nan),
        "onnxruntime fp32 is timed, but its record fails the exact gate: [CLS] cosine to eager fp32 nan",
    ),
    "measured-at-a-number": (_set("measured_at", 5), "field 'measured_at' is a number"),
    "seconds-a-string": (_set("seconds", "1 s"), "field 'seconds' is a string"),
    "rates-a-list": (_set("rates", [1.0]), "field 'rates' is an array"),
    "batch-a-string": (_set("measured_batch", "8"), "field 'measured_batch' is '8'"),
    "reference-untimed": (_set("rates", {"onnxruntime fp32": 16.0}), "field 'rates' has no torch fp32"),
    "rejected-a-list": (_set("rejected", ["x"]), "field 'rejected' is an array"),
    "entry-a-list": (lambda entry: [entry], "the entry is an array, not an object"),
    # The gate is the code's: a key edited to a lax threshold, or to other weights / another torch, is not this run's.
    "lax-gate": (_set("key.gate", 0), "field 'key.gate' is 0, not this run's {'name': 'exact', 'min_cls_cosine'"),
    "lax-threshold": (
        _set("key.gate.min_cls_cosine", 0.9),
        "field 'key.gate' is {'name': 'exact', 'min_cls_cosine': 0.9",
    ),
    # The entry names the gate that admitted it; the thresholds are the code's, the name must be its key's.
    "no-gate": (_drop("gate"), "field 'gate' is missing"),
    "unknown-gate": (_set("gate", "lenient"), "field 'gate' is 'lenient', not one of exact, task"),
    "gate-not-the-keys": (_set("gate", "task"), "field 'gate' is 'task', but the key was gated by 'exact'"),
    "measures-a-list": (_set("measures", [1.0]), "field 'measures' is an array"),
    "measures-a-string": (_set("measures", {"torch fp32": "all"}), "field 'measures' gives 'torch fp32' 'all'"),
    "other-torch": (_set("key.torch", "1.0.0"), "field 'key.torch' is '1.0.0'"),
    "other-weights": (_set("key.tensors_sha256", "0" * 64), "field 'key.tensors_sha256'"),
    # A path the gate never passed (int8 measured at 0.999), named as the choice.
    "ungated-choice": (_set("engine", list(INT8)), "onnxruntime int8, which the accuracy gate never passed"),
    "ungated-timed": (
        lambda entry: _set("engine", list(INT8))(_set("rates.onnxruntime int8", 1e6)(entry)),
        "onnxruntime int8 is timed, but its record fails the exact gate: [CLS] cosine to eager fp32 0.999000 < 0.9999",
    ),
}


@pytest.mark.parametrize("case", list(ENTRY_EDITS))
def test_edited_entry_is_named_once_then_measured_and_rewritten(tiny, fakes, case):
    edit, fragment = ENTRY_EDITS[case]
    honest, said = _choose(tiny)
    assert honest.engine == ONNX and not said and "onnxruntime int8" in honest.rejected
    data = json.loads(cache_path().read_text())
    (name,) = data["entries"]
    data["entries"][name] = edit(data["entries"][name])
    cache_path().write_text(json.dumps(data))  # Python writes NaN / Infinity, as a careless edit might
    choice, said = _choose(tiny)
    _assert_measured_again_and_rewritten(tiny, choice, said, fragment)
    assert f"entry {name}: " in said[0]


@pytest.mark.parametrize(
    ("broken", "fragment"),
    [((), "strays on this job's first batch: [CLS] cosine to eager fp32 0.999000 < 0.9999"), ((INT8,), "RuntimeError")],
    ids=["strays", "fails"],
)
def test_a_cached_choice_is_rechecked_on_the_first_batch(tiny, monkeypatch, broken, fragment):
    """A record edited to say int8 held the gate (cosine 1.0, fastest) passes every field check; the
    first batch, against eager fp32, does not: eager runs and the failure is recorded."""
    fake_engines(monkeypatch, ENGINES, SECONDS, STRAYS)
    honest, _ = _choose(tiny)
    data = json.loads(cache_path().read_text())
    (entry,) = data["entries"].values()
    entry["engine"], entry["rates"]["onnxruntime int8"], entry["cosines"]["onnxruntime int8"] = list(INT8), 1e6, 1.0
    entry["rejected"] = {}
    cache_path().write_text(json.dumps(data))
    assert calibrate.cached_choice(honest.key).engine == INT8  # a well-formed record: only running it tells
    fake_engines(monkeypatch, ENGINES, SECONDS, STRAYS, broken=broken)
    choice, said = _choose(tiny)
    assert len(said) == 1 and "the cached onnxruntime int8" in said[0] and fragment in said[0]
    assert choice.source == "measured" and choice.engine == ONNX
    assert "first batch" in choice.rejected["onnxruntime int8"]  # recorded: the next job does not try it again
    again, said = _choose(tiny)
    assert again.source == "cache" and again.engine == ONNX and not said
    assert any("re-checked on this job's first batch" in line for line in again.explain())


TASK_EDITS = {  # a record of int8 admitted by the task gate, edited: the code's task thresholds still hold it
    "lowered": (
        _set("measures.onnxruntime int8.patch_neighbours", 0.5),
        "onnxruntime int8 is timed, but its record fails the task gate: patch top-7 neighbours kept 0.500 < 0.95",
    ),
    "dropped": (_set("measures", {}), "its record fails the task gate: patch top-7 neighbours kept nan"),
    "renamed-measure": (
        _set("measures.onnxruntime int8", {"anything": 1.0}),
        "field 'measures' gives 'onnxruntime int8' {'anything': 1.0}",
    ),
}


@pytest.mark.parametrize("case", list(TASK_EDITS))
def test_a_task_gate_record_is_held_to_the_codes_task_gate(tiny, fakes, case):
    honest, said = _choose(tiny, gate=TASK)  # int8 at cosine 0.999, its neighbours and variation kept
    assert honest.engine == INT8 and honest.gate == "task" and not said
    edit, fragment = TASK_EDITS[case]
    data = json.loads(cache_path().read_text())
    (name,) = data["entries"]
    data["entries"][name] = edit(data["entries"][name])
    cache_path().write_text(json.dumps(data))
    choice, said = _choose(tiny, gate=TASK)
    assert len(said) == 1 and fragment in said[0], said
    assert choice.source == "measured" and choice.engine == INT8  # measured again: it holds the gate honestly


def test_a_cached_task_choice_whose_first_batch_scrambles_the_neighbours_is_not_used(tiny, monkeypatch):
    fake_engines(monkeypatch, ENGINES, SECONDS, STRAYS)
    assert _choose(tiny, batch=16, gate=TASK)[0].engine == INT8
    fake_engines(monkeypatch, ENGINES, SECONDS, STRAYS, scrambled={INT8})  # this job's frames: neighbours lost
    choice, said = _choose(tiny, batch=16, gate=TASK)
    assert len(said) == 1 and "the cached onnxruntime int8 strays on this job's first batch: patch top-7" in said[0]
    assert choice.engine == ONNX and "first batch" in choice.rejected["onnxruntime int8"]
    assert _choose(tiny, batch=16)[0].key != choice.key  # the exact gate's entry is another one


def test_a_cached_engine_this_machine_does_not_run_is_measured_again(tiny, fakes):
    honest, _ = _choose(tiny)
    data = json.loads(cache_path().read_text())
    (entry,) = data["entries"].values()
    entry["engine"], entry["rates"]["openvino fp32"], entry["cosines"]["openvino fp32"] = ["openvino", "fp32"], 1e6, 1.0
    cache_path().write_text(json.dumps(data))  # well-formed and gated, but OpenVINO is no candidate here
    choice, said = _choose(tiny)
    assert len(said) == 1 and "the cached openvino fp32 is an engine this machine does not run" in said[0]
    assert choice.source == "measured" and choice.engine == ONNX


def test_a_broken_entry_costs_no_other_entry(tiny, fakes):
    _choose(tiny, batch=1)
    honest, _ = _choose(tiny, batch=8)
    data = json.loads(cache_path().read_text())
    name = calibrate.entry_id(honest.key)
    data["entries"][name]["rates"]["torch fp32"] = math.nan
    other = {k: v for k, v in data["entries"].items() if k != name}
    cache_path().write_text(json.dumps(data))
    choice, said = _choose(tiny, batch=8)
    assert len(said) == 1 and choice.source == "measured"
    assert {k: v for k, v in _entries().items() if k != name} == other  # the batch-1 entry is kept as it was
    kept, said = _choose(tiny, batch=1)
    assert kept.source == "cache" and not said


def test_an_engine_with_nan_output_never_holds_the_gate(tiny, monkeypatch):
    fake_engines(monkeypatch, ENGINES[:2], SECONDS, {ONNX: math.nan})
    choice, _ = _choose(tiny)
    assert choice.engine == ("torch", "fp32") and "nan < 0.9999" in choice.rejected["onnxruntime fp32"]
    assert calibrate.cached_choice(choice.key).engine == ("torch", "fp32")  # and the record is a valid one


def test_an_unwritable_cache_is_a_warning_not_a_failure(tiny, fakes):
    cache_path().mkdir(parents=True)  # calibration.json is a folder
    choice, said = _choose(tiny)
    assert choice.engine == ONNX and choice.source == "measured"
    assert any("cannot be read" in line for line in said) and any("not updated" in line for line in said)


def _folder(tmp_path):
    folder = tmp_path / "images"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        Image.fromarray(rng.integers(0, 255, (40, 40, 3), dtype=np.uint8)).save(folder / f"{i}.png")
    return folder


CLI_EDITS = {  # the three: a NaN rate, a string rate, a path that does not exist
    "nan-rate": (_set("rates.torch fp32", math.nan), "field 'rates' gives torch fp32 nan"),
    "string-rate": (_set("rates.torch fp32", "fast"), "field 'rates' gives torch fp32 'fast'"),
    "no-such-path": (_set("engine", ["torch", "fp64"]), "field 'engine' is ['torch', 'fp64']"),
}


def test_embed_explain_names_a_bad_cache_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(calibrate, "candidates", lambda: [("torch", "fp32")])  # one cheap, real engine
    monkeypatch.setattr("rsp_zoo.embed._files.ONNX_MIN_IMAGES", 3)
    argv = ["embed", "vit_t16_metaworld", str(_folder(tmp_path)), "--random-init", "--img-size", "32"]
    argv += ["--out", str(tmp_path / "emb.npy"), "--overwrite", "--no-progress", "--explain"]
    torch.manual_seed(0)  # the same random weights every run: each looks up the entry the run before wrote
    assert main(argv) == 0
    for case, (edit, fragment) in CLI_EDITS.items():
        data = json.loads(cache_path().read_text())
        (name,) = data["entries"]
        data["entries"][name] = edit(data["entries"][name])
        cache_path().write_text(json.dumps(data))
        capsys.readouterr()
        torch.manual_seed(0)
        assert main(argv) == 0, case
        out, err = capsys.readouterr()
        assert "Traceback" not in out + err, case
        warned = [line for line in err.splitlines() if "calibration.json" in line]
        assert len(warned) == 1 and warned[0].startswith("rsp-zoo: warning: ") and fragment in warned[0], err
        explained = [line for line in out.splitlines() if "calibration cache not used" in line]
        assert len(explained) == 1 and fragment in explained[0] and name in explained[0], out
        assert "measured now" in out, case
