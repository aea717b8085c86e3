"""Outputs never replace a user's file unasked (issue 30, item 1).

Every command that writes a file follows ``rsp_zoo.data.check_new_output``: an existing output,
or a file written beside it that the user never named (the ``.json`` beside a ``.npy``), is refused
in one line naming it and ``--overwrite``; a folder, a path under a file and a path inside the
inputs are refused even with ``--overwrite``; writes go to a temporary name renamed when complete.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_lerobot import FIXTURE, TOP  # the LeRobot fixture and its camera

from rsp_zoo.cli._main import main
from rsp_zoo.data._fileio import atomic_path, atomic_write, check_new_output
from rsp_zoo.errors import OutputExistsError, OutputPathError, RspZooError

TINY = ["--random-init", "--img-size", "32", "--no-progress"]


def _one_line_error(capsys, *words: str) -> str:
    err = capsys.readouterr().err
    assert err.startswith("rsp-zoo: error: ") and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err and all(w in err for w in words), err
    return err


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture
def image(tmp_path) -> Path:
    path = tmp_path / "frame.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (40, 48, 3), dtype=np.uint8)).save(path)
    return path


# ---------------------------------------------------------------------------------------------
# embed


def test_embed_npy_refuses_an_unrelated_json_beside_it(tmp_path, image, capsys):
    (tmp_path / "results.json").write_text('{"mine": 1}')
    before = _files(tmp_path)
    assert main(["embed", "vit_t16_metaworld", str(image), "--out", str(tmp_path / "results.npy"), *TINY]) == 1
    _one_line_error(capsys, "results.json", "input order", "--overwrite")
    assert _files(tmp_path) == before  # no results.npy either: the pair is checked before anything is written


@pytest.mark.parametrize("name", ["emb.npy", "emb.safetensors"])
def test_embed_refuses_an_existing_out(tmp_path, image, capsys, name):
    (tmp_path / name).write_bytes(b"someone's results")
    before = _files(tmp_path)
    assert main(["embed", "vit_t16_metaworld", str(image), "--out", str(tmp_path / name), *TINY]) == 1
    _one_line_error(capsys, name, "exists", "--overwrite")
    assert _files(tmp_path) == before


def test_embed_overwrite_replaces_both_files_and_leaves_no_temporary(tmp_path, image, capsys):
    from rsp_zoo.embed import load_embeddings

    out = tmp_path / "emb.npy"
    out.write_bytes(b"old")
    (tmp_path / "emb.json").write_text("old")
    assert main(["embed", "vit_t16_metaworld", str(image), "--out", str(out), *TINY, "--overwrite"]) == 0
    array, header = load_embeddings(out)
    assert array.shape == (1, 192) and Path(header["inputs"][0]["source"]).name == "frame.png"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["emb.json", "emb.npy", "frame.png"]


def test_embed_refuses_an_out_under_a_file_and_inside_an_input_folder(tmp_path, image, capsys):
    assert main(["embed", "vit_t16_metaworld", str(image), "--out", str(image / "emb.npy"), *TINY]) == 1
    _one_line_error(capsys, "frame.png is a file, not a folder")
    frames = tmp_path / "frames"
    frames.mkdir()
    shutil.copy(image, frames / "a.png")
    argv = ["embed", "vit_t16_metaworld", str(frames), "--out", str(frames / "emb.npy"), *TINY, "--overwrite"]
    assert main(argv) == 1
    _one_line_error(capsys, "lies inside the input")
    assert sorted(p.name for p in frames.iterdir()) == ["a.png"]


def test_embed_lerobot_refuses_the_datasets_own_files_even_with_overwrite(tmp_path, capsys):
    root = tmp_path / "dataset"
    shutil.copytree(FIXTURE, root)
    before = _files(root)
    for out in (root / "data" / "chunk-000" / "file-000.parquet", root / "features.safetensors"):
        for extra in ([], ["--overwrite"]):
            argv = ["embed", "--lerobot", str(root), "--camera", TOP, "--out", str(out), *TINY, *extra]
            assert main(argv) == 1
            _one_line_error(capsys, str(out), "lies inside the input", str(root))
    assert _files(root) == before


@pytest.mark.parametrize("name", ["features.parquet", "features.safetensors"])
def test_embed_lerobot_refuses_an_existing_out_and_overwrite_replaces_it(tmp_path, capsys, name):
    out = tmp_path / name
    out.write_bytes(b"an earlier run")
    argv = ["embed", "--lerobot", str(FIXTURE), "--camera", TOP, "--out", str(out), *TINY]
    assert main(argv) == 1
    _one_line_error(capsys, name, "exists", "--overwrite")
    assert out.read_bytes() == b"an earlier run"
    assert main([*argv, "--overwrite"]) == 0
    assert out.read_bytes() != b"an earlier run" and [p.name for p in tmp_path.iterdir()] == [name]


def test_embed_safetensors_overwrite_replaces_it(tmp_path, image):
    from rsp_zoo.embed import load_embeddings

    out = tmp_path / "emb.safetensors"
    out.write_bytes(b"old")
    assert main(["embed", "vit_t16_metaworld", str(image), "--out", str(out), *TINY, "--overwrite"]) == 0
    assert load_embeddings(out)[0].shape == (1, 192)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["emb.safetensors", "frame.png"]


def test_embed_refuses_to_write_over_the_weights_file_it_reads(tmp_path, image, capsys):
    import rsp_zoo
    from rsp_zoo.hub import resolve_weights

    weights = tmp_path / "mine.safetensors"
    weights.write_bytes(resolve_weights(rsp_zoo.model_info("vit_t16_metaworld")).read_bytes())
    before = weights.read_bytes()
    assert main(["embed", str(weights), str(image), "--out", str(weights), "--no-progress", "--overwrite"]) == 1
    _one_line_error(capsys, "is the input")
    assert weights.read_bytes() == before


# ---------------------------------------------------------------------------------------------
# export


def test_export_wants_an_onnx_path(tmp_path, capsys):
    weights = tmp_path / "model.safetensors"
    weights.write_bytes(b"precious weights")
    assert main(["export", "vit_t16_metaworld", *TINY[:3], "--onnx", str(weights), "--overwrite"]) == 1
    _one_line_error(capsys, "--onnx", "must end in .onnx")
    assert weights.read_bytes() == b"precious weights"


@pytest.mark.parametrize("existing", ["enc.onnx", "enc.fp32.onnx"])
def test_export_refuses_an_existing_graph(tmp_path, capsys, existing):
    (tmp_path / existing).write_bytes(b"an earlier graph")
    argv = ["export", "vit_t16_metaworld", *TINY[:3], "--onnx", str(tmp_path / "enc.onnx"), "--int8", "--no-verify"]
    assert main(argv) == 1
    _one_line_error(capsys, existing, "exists", "--overwrite")
    assert _files(tmp_path) == {existing: b"an earlier graph"}


@pytest.mark.parametrize("existing", [True, False])
def test_an_export_failing_mid_write_leaves_the_target_as_it_was(tmp_path, capsys, monkeypatch, existing):
    from rsp_zoo.runtime import _onnx_export

    out = tmp_path / "enc.onnx"
    if existing:
        out.write_bytes(b"an earlier graph")

    def half_then_disk_full(wrapper, path, *args, **kwargs):
        Path(path).write_bytes(b"half a graph")
        raise OSError("No space left on device")

    monkeypatch.setattr(_onnx_export, "_trace_to_onnx", half_then_disk_full)
    argv = ["export", "vit_t16_metaworld", *TINY[:3], "--onnx", str(out), "--no-verify", "--overwrite"]
    assert main(argv) == 1
    _one_line_error(capsys, "No space left on device")
    assert _files(tmp_path) == ({"enc.onnx": b"an earlier graph"} if existing else {})


def test_an_int8_quantisation_failing_mid_write_leaves_no_graph(tmp_path, capsys, monkeypatch):
    import onnxruntime.quantization

    def half_then_disk_full(source, target, **kwargs):
        Path(target).write_bytes(b"half an int8 graph")
        raise OSError("No space left on device")

    monkeypatch.setattr(onnxruntime.quantization, "quantize_dynamic", half_then_disk_full)
    out = tmp_path / "enc.onnx"
    argv = ["export", "vit_t16_metaworld", *TINY[:3], "--onnx", str(out), "--int8", "--no-verify"]
    assert main(argv) == 1
    _one_line_error(capsys, "No space left on device")
    assert [p.name for p in tmp_path.iterdir()] == ["enc.fp32.onnx"]  # the finished fp32 graph, no int8 part


def test_export_overwrite_replaces_the_graph_through_a_temporary_name(tmp_path, capsys):
    out = tmp_path / "enc.onnx"
    out.write_bytes(b"an earlier graph")
    argv = ["export", "vit_t16_metaworld", *TINY[:3], "--onnx", str(out), "--no-verify", "--overwrite"]
    assert main(argv) == 0
    assert out.read_bytes() != b"an earlier graph" and [p.name for p in tmp_path.iterdir()] == ["enc.onnx"]


# ---------------------------------------------------------------------------------------------
# eval, training/export.py


def test_eval_refuses_results_inside_the_dataset(tmp_path, capsys):
    data = tmp_path / "DAVIS"
    (data / "Annotations" / "480p").mkdir(parents=True)
    out = data / "Annotations" / "480p"
    assert main(["eval", "davis", "--data", str(data), "--model", "vit_t16_metaworld", "--out", str(out)]) == 1
    _one_line_error(capsys, "lies inside the input")
    (tmp_path / "run").write_text("a file")
    assert main(["eval", "davis", "--data", str(data), "--model", "m", "--out", str(tmp_path / "run")]) == 1
    _one_line_error(capsys, "is a file: name the folder")


def test_scoring_and_the_metaworld_run_folders_refuse_a_file_or_the_dataset(tmp_path, capsys):
    data = tmp_path / "DAVIS"
    (data / "Annotations" / "480p").mkdir(parents=True)
    argv = ["eval", "davis", "--data", str(data), "--results", str(tmp_path), "--out", str(data / "tables")]
    assert main(argv) == 1
    _one_line_error(capsys, "lies inside the input")
    notes = tmp_path / "notes.txt"
    notes.write_text("mine")
    for argv in (
        ["eval", "metaworld", "--model", "vit_t16_metaworld", "--out", str(notes)],
        ["eval", "metaworld-state", "--model", "vit_t16_metaworld", "--out", str(notes)],
        ["data", "metaworld-davis", "--out", str(notes)],
    ):
        assert main(argv) == 1
        _one_line_error(capsys, "notes.txt is a file: name the folder")
    assert notes.read_text() == "mine"


def test_training_export_refuses_an_existing_out_and_the_checkpoint_itself(tmp_path):
    from training.export import main as export_main

    checkpoint = tmp_path / "checkpoint-00000010.pth"
    checkpoint.write_bytes(b"the training state")
    out = tmp_path / "mine.safetensors"
    out.write_bytes(b"an earlier export")
    with pytest.raises(OutputExistsError, match="mine.safetensors exists: pass --overwrite"):
        export_main([str(checkpoint), "--name", "mine", "--out", str(out)])
    with pytest.raises(OutputPathError, match="is the input"):
        export_main([str(checkpoint), "--name", "mine", "--out", str(checkpoint), "--overwrite"])
    assert checkpoint.read_bytes() == b"the training state" and out.read_bytes() == b"an earlier export"


# ---------------------------------------------------------------------------------------------
# the rule and the writers


def test_check_new_output(tmp_path):
    (tmp_path / "a.npy").write_bytes(b"")
    (tmp_path / "link.npy").symlink_to(tmp_path / "gone.npy")  # a dangling link is a file the write replaces
    for name in ("a.npy", "link.npy"):
        with pytest.raises(OutputExistsError) as exc:
            check_new_output(tmp_path / name)
        assert isinstance(exc.value, RspZooError) and isinstance(exc.value, FileExistsError)
        assert check_new_output(tmp_path / name, overwrite=True) == tmp_path / name
    assert check_new_output(tmp_path / "new" / "deeper" / "b.npy") == tmp_path / "new" / "deeper" / "b.npy"
    with pytest.raises(OutputPathError, match="is a folder"):
        check_new_output(tmp_path, overwrite=True)
    with pytest.raises(OutputPathError, match="a.npy is a file, not a folder"):
        check_new_output(tmp_path / "a.npy" / "b.npy", overwrite=True)
    with pytest.raises(OutputPathError, match="lies inside the input"):
        check_new_output(tmp_path / "x" / "b.npy", overwrite=True, inputs=[tmp_path / "x"])
    assert check_new_output(tmp_path, folder=True) == tmp_path


def test_a_file_that_appears_while_writing_is_kept(tmp_path):
    target = tmp_path / "out.bin"

    def meanwhile(handle):
        target.write_bytes(b"written by another process")
        handle.write(b"ours")

    with pytest.raises(OutputExistsError, match="out.bin exists"):
        atomic_write(target, meanwhile, overwrite=False)
    assert target.read_bytes() == b"written by another process" and [p.name for p in tmp_path.iterdir()] == ["out.bin"]
    assert atomic_write(target, b"ours").read_bytes() == b"ours"  # the default replaces, as before


def test_atomic_path_renames_when_complete_and_cleans_up_on_failure(tmp_path):
    target = tmp_path / "graph.onnx"
    with pytest.raises(RuntimeError, match="export failed"):
        with atomic_path(target) as partial:
            assert partial.parent == tmp_path and partial.name.startswith(".graph.onnx.")
            assert partial.suffix == ".onnx"
            partial.write_bytes(b"half")
            raise RuntimeError("export failed")
    assert list(tmp_path.iterdir()) == []
    with atomic_path(target) as partial:
        partial.write_bytes(b"whole")
    assert target.read_bytes() == b"whole" and list(tmp_path.iterdir()) == [target]
    with pytest.raises(OutputExistsError), atomic_path(target, overwrite=False) as partial:
        partial.write_bytes(b"another")
    assert target.read_bytes() == b"whole" and list(tmp_path.iterdir()) == [target]


def test_a_failure_while_writing_the_pair_keeps_the_old_pair(tmp_path, monkeypatch):
    from rsp_zoo.embed import Embeddings, save_embeddings

    result = Embeddings(
        array=np.ones((1, 4), np.float32), records=[{}], output="cls", precision="fp32", backend="torch", metadata={}
    )
    (tmp_path / "e.npy").write_bytes(b"old array")
    (tmp_path / "e.json").write_text("old order")
    before = _files(tmp_path)

    replace = os.replace

    def refused_for_the_order(src, dst):  # the input order cannot be put in place (after the array was written)
        if str(dst).endswith(".json"):
            raise OSError("No space left on device")
        replace(src, dst)

    monkeypatch.setattr(os, "replace", refused_for_the_order)
    with pytest.raises(OSError, match="No space left"):
        save_embeddings(result, tmp_path / "e.npy")
    assert _files(tmp_path) == before and len(list(tmp_path.iterdir())) == 2


def test_save_embeddings_refuses_before_writing_anything(tmp_path):
    from rsp_zoo.embed import Embeddings, save_embeddings

    result = Embeddings(
        array=np.zeros((1, 4), np.float32), records=[{}], output="cls", precision="fp32", backend="torch", metadata={}
    )
    (tmp_path / "e.json").write_text("mine")
    with pytest.raises(OutputExistsError, match="input order"):
        save_embeddings(result, tmp_path / "e.npy", overwrite=False)
    assert [p.name for p in tmp_path.iterdir()] == ["e.json"]
    assert [p.name for p in save_embeddings(result, tmp_path / "e.npy")] == ["e.npy", "e.json"]
