"""What a user meets when a run is stopped, a disk fills, or a checkpoint is damaged."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _training_helpers import REPO, TINY_FLAGS

import training.checkpoint as checkpoint
import training.loop as loop
from rsp_zoo.errors import CheckpointError
from training.pretrain import cli

SLOW_PRETRAIN = str(Path(__file__).with_name("_slow_pretrain.py"))


def _flags(clips: Path, out: Path, *extra: str) -> list[str]:
    return [*TINY_FLAGS, "--data_path", str(clips), "--output_dir", str(out), "--batch_size", "2", "--lr", "1e-3",
            "--warmup_steps", "1", "--log_every", "2", "--vis_every", "0", *extra]  # fmt: skip


def _logged_steps(out: Path) -> list[int]:
    log = out / "log.jsonl"
    lines = log.read_text().splitlines() if log.exists() else []
    return [r["step"] for r in map(json.loads, lines) if "loss" in r]


def test_ctrl_c_writes_a_final_checkpoint_and_one_line_saying_how_to_resume(small_clips, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, SLOW_PRETRAIN, "0.4", *_flags(small_clips, out, "--max_steps", "50", "--save_every", "1000")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={"OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin", "PYTHONPATH": str(REPO)})  # fmt: skip
    deadline = time.monotonic() + 120
    while len(_logged_steps(out)) < 3:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "the run logged no steps"
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err
    last = err.strip().splitlines()[-1]
    assert last.startswith("pretrain.py: stopped by Ctrl-C at step ") and "--resume auto" in last
    saved = checkpoint.list_checkpoints(out)
    assert len(saved) == 1 and str(saved[0]) in last
    step = int(saved[0].stem.split("-")[1])
    assert 3 <= step < 50 and step == _logged_steps(out)[-1]
    assert checkpoint.load_checkpoint(saved[0])["step"] == step
    assert not list(out.glob(".checkpoint-*.partial"))

    # The line's advice works: the run goes on from there to the end.
    assert cli(_flags(small_clips, out, "--max_steps", str(step + 2), "--save_every", "1000", "--resume", "auto")) == 0
    assert _logged_steps(out)[-2:] == [step + 1, step + 2]


def test_a_full_disk_ends_in_one_line_naming_the_folder_and_the_intact_checkpoint(small_clips, tmp_path, monkeypatch,
                                                                                   capsys):  # fmt: skip
    real = loop.save_checkpoint

    def fills_up(path: Path, state: dict) -> Path:
        if state["step"] >= 4:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, state)

    monkeypatch.setattr(loop, "save_checkpoint", fills_up)
    out = tmp_path / "full"
    assert cli(_flags(small_clips, out, "--max_steps", "6", "--save_every", "2")) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pretrain.py: error: cannot write the step-4 checkpoint in ")
    assert str(out.resolve()) in err[0] and "No space left on device" in err[0]
    assert f"the previous checkpoint {out / 'checkpoint-00000002.pth'} is intact" in err[0]
    assert checkpoint.load_checkpoint(out / "checkpoint-00000002.pth")["step"] == 2


def test_resuming_with_other_decoder_flags_lists_the_differences(small_clips, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(_flags(small_clips, out, "--max_steps", "2")) == 0
    capsys.readouterr()
    other = [*_flags(small_clips, out, "--max_steps", "4", "--resume", "auto"), "--decoder_depth", "2",
             "--decoder_embed_dim", "32"]  # fmt: skip
    assert cli(other) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "size mismatch" not in err[0]
    assert "--decoder_embed_dim 64 (flags: 32)" in err[0] and "--decoder_depth 1 (flags: 2)" in err[0]
    assert "checkpoint-00000002.pth" in err[0]


def test_stale_partial_files_are_removed_when_a_run_starts(small_clips, tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    stale = [out / ".checkpoint-00000003.pth.abc123.partial", out / ".checkpoint-00000009.pth.x.partial"]
    for path in stale:
        path.write_bytes(b"\0" * 1000)
    keep = out / "notes.partial"
    keep.write_text("not ours")
    assert cli(_flags(small_clips, out, "--max_steps", "1")) == 0
    assert not any(p.exists() for p in stale) and keep.exists()


def test_resume_auto_passes_over_a_truncated_newest_checkpoint(small_clips, tmp_path, caplog):
    out = tmp_path / "run"
    assert cli(_flags(small_clips, out, "--max_steps", "4", "--save_every", "2", "--keep_last", "0")) == 0
    newest = out / "checkpoint-00000004.pth"
    newest.write_bytes(newest.read_bytes()[:5000])  # cut off, as by a crash outside atomic_write
    with caplog.at_level("INFO"):
        assert cli(_flags(small_clips, out, "--max_steps", "5", "--save_every", "2", "--resume", "auto")) == 0
    passed = [r.getMessage() for r in caplog.records if r.levelname == "WARNING" and "passing over" in r.getMessage()]
    assert len(passed) == 1 and "checkpoint-00000004.pth" in passed[0] and "\n" not in passed[0]
    assert any("resumed from" in r.getMessage() and "checkpoint-00000002.pth" in r.getMessage() for r in caplog.records)
    assert torch.load(out / "checkpoint-00000005.pth", weights_only=True)["step"] == 5


def test_a_zero_byte_checkpoint_gives_a_reason(tmp_path):
    empty = tmp_path / "checkpoint-00000007.pth"
    empty.write_bytes(b"")
    with pytest.raises(CheckpointError, match=r"is empty \(0 bytes\): its write was cut off"):
        checkpoint.load_checkpoint(empty)
    torch.save({"model": {}}, tmp_path / "whole.pth")
    cut = tmp_path / "cut.pth"
    cut.write_bytes((tmp_path / "whole.pth").read_bytes()[:40])
    with pytest.raises(CheckpointError) as info:
        checkpoint.load_checkpoint(cut)
    reason = str(info.value).split("weights_only=True:")[1].split(". Is it")[0].strip()
    assert reason and "40 bytes" in str(info.value)


def test_pruning_counts_only_checkpoints_that_load(tmp_path, caplog):
    for step in (2, 4, 6):
        checkpoint.save_checkpoint(checkpoint.checkpoint_path(tmp_path, step), {"model": {}, "step": step})
    for step in (8, 10, 12):  # newer, but empty: writes cut off outside atomic_write
        checkpoint.checkpoint_path(tmp_path, step).write_bytes(b"")
    with caplog.at_level("WARNING"):
        deleted = checkpoint.prune_checkpoints(tmp_path, 1)
    assert [p.name for p in deleted] == ["checkpoint-00000002.pth", "checkpoint-00000004.pth"]
    left = [p.name for p in checkpoint.list_checkpoints(tmp_path)]
    assert left == ["checkpoint-00000006.pth", "checkpoint-00000008.pth", "checkpoint-00000010.pth",
                    "checkpoint-00000012.pth"]  # fmt: skip
    reported = [r.getMessage() for r in caplog.records if "not counting" in r.getMessage()]
    assert len(reported) == 3 and all("is empty (0 bytes)" in m for m in reported)
    assert checkpoint.newest_loadable(tmp_path)[0].name == "checkpoint-00000006.pth"


def test_resume_auto_with_empty_newer_checkpoints_keeps_the_good_ones(small_clips, tmp_path):
    out = tmp_path / "run"
    assert cli(_flags(small_clips, out, "--max_steps", "6", "--save_every", "2", "--keep_last", "0")) == 0
    (out / "checkpoint-00000010.pth").write_bytes(b"")
    assert cli(_flags(small_clips, out, "--max_steps", "7", "--save_every", "2", "--keep_last", "1",
                      "--resume", "auto")) == 0  # fmt: skip
    names = [p.name for p in checkpoint.list_checkpoints(out)]
    assert names == ["checkpoint-00000007.pth", "checkpoint-00000010.pth"]
    assert checkpoint.load_checkpoint(out / "checkpoint-00000007.pth")["step"] == 7


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--accum_iter", "0"], "--accum_iter (optim.accum_iter) must be >= 1, got 0"),
        (["--log_every", "0"], "--log_every (run.log_every) must be >= 1, got 0"),
        (["--prefetch_factor", "0", "--num_workers", "1"], "--prefetch_factor (data.prefetch_factor) must be >= 1"),
        (["--min_crop_scale", "2"], "--min_crop_scale (data.min_crop_scale) must be <= 1.0, got 2.0"),
        (["--lr", "inf"], "--lr (optim.lr) must be a finite number, got inf"),
        (["--max_steps", "-1"], "--max_steps (optim.max_steps) must be >= 1, got -1"),
        (["--output_dir", "FILE"], "is a file, not a folder"),
    ],
)
def test_a_bad_flag_is_one_line_naming_it(extra, message, small_clips, tmp_path, capsys):
    afile = tmp_path / "a_file"
    afile.write_text("not a folder")
    extra = [str(afile) if e == "FILE" else e for e in extra]
    assert cli([*_flags(small_clips, tmp_path / "run"), *extra]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pretrain.py: error: ") and message in err[0], err
    assert afile.read_text() == "not a folder"


def test_an_index_file_that_is_not_an_index_is_rebuilt(small_clips, tmp_path):
    index = tmp_path / "index.json"
    index.write_text("[1, 2]")
    out = tmp_path / "run"
    assert cli([*_flags(small_clips, out, "--max_steps", "1"), "--index_file", str(index)]) == 0
    assert len(json.loads(index.read_text())["videos"]) == 4


def test_a_full_disk_while_logging_is_one_line(small_clips, tmp_path, monkeypatch, capsys):
    import training.reporting as reporting

    class FillsUp:
        def __init__(self, path: Path, mode: str) -> None:
            self.real, self.writes = open(path, mode), 0

        def write(self, text: str) -> int:
            self.writes += 1
            if self.writes > 2:
                raise OSError(errno.ENOSPC, "No space left on device")
            return self.real.write(text)

        def flush(self) -> None:
            self.real.flush()

        def close(self) -> None:
            self.real.close()

    monkeypatch.setattr(reporting, "open", FillsUp, raising=False)
    out = tmp_path / "run"
    assert cli(_flags(small_clips, out, "--max_steps", "4", "--save_every", "1")) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and "log.jsonl" in err[0], err
    assert "--resume auto" in err[0]
    assert checkpoint.load_checkpoint(out / "checkpoint-00000001.pth")["step"] == 1


def test_export_of_a_checkpoint_missing_a_block_is_one_line(small_clips, tmp_path):
    out = tmp_path / "run"
    assert cli(_flags(small_clips, out, "--max_steps", "1")) == 0
    path = out / "checkpoint-00000001.pth"
    state = checkpoint.load_checkpoint(path)
    state["model"] = {k: v for k, v in state["model"].items() if not k.startswith("blocks.1.")}
    checkpoint.save_checkpoint(path, state)
    result = subprocess.run([sys.executable, "-m", "training.export", str(path), "--name", "cut", "--out",
                             str(tmp_path / "cut.safetensors")], capture_output=True, text=True, cwd=REPO,
                            env={k: v for k, v in os.environ.items() if k != "PYTHONPATH"})  # fmt: skip
    err = result.stderr.strip().splitlines()
    assert result.returncode == 1 and len(err) == 1, result.stderr[-2000:]
    assert err[0].startswith("export.py: error: ") and "missing blocks.1." in err[0]
    assert not (tmp_path / "cut.safetensors").exists()


@pytest.fixture(scope="module")
def saved_state(small_clips, tmp_path_factory) -> dict:
    """A whole checkpoint of a one-step run, to damage field by field."""
    out = tmp_path_factory.mktemp("whole")
    assert cli(_flags(small_clips, out, "--max_steps", "1")) == 0
    return checkpoint.load_checkpoint(out / "checkpoint-00000001.pth")


def _set(key: str, value):
    return lambda state: state.update({key: value})


def _drop(*keys: str):
    return lambda state: [state.pop(k) for k in keys]


def _old_layout(**changes):
    """Layout 1 (the pass as "epoch", micro-batches as "batch_in_epoch"), with ``changes`` (None: left out)."""

    def edit(state: dict) -> None:
        state["format"], state["epoch"] = "rsp-zoo-train-1", state.pop("pass")
        state["batch_in_epoch"] = state.pop("samples_in_pass") // 2
        for key, value in changes.items():
            state.pop(key) if value is None else state.update({key: value})

    return edit


def _rng(edit):
    return lambda state: edit(state["rng"][0])


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_set("rng", "abc"), "'rng' must be a list of generator states, got 'abc'"),
        (_set("rng", [5]), "rng[0] is not a generator state (TypeError"),
        (_rng(lambda r: r.update(python=[3, [1, 2], None])), "rng[0] is not a generator state (ValueError"),
        (_rng(lambda r: r.pop("numpy")), "rng[0] is not a generator state (KeyError"),
        (_rng(lambda r: r["numpy"].update(keys=[1, 2, 3])), "rng[0] is not a generator state"),
        (_rng(lambda r: r.update(torch=torch.zeros(3))), "rng[0] is not a generator state"),
        (_rng(lambda r: r.update(cuda=[1.5])), "rng[0] is not a generator state"),
        (_set("pass", -1), "'pass' must be a whole number >= 0, got -1"),
        (_set("pass", float("nan")), "'pass' must be a whole number >= 0, got nan"),
        (_set("pass", 1.0), "'pass' must be a whole number >= 0, got 1.0"),
        (_set("step", True), "'step' must be a whole number >= 0, got True"),
        (_drop("step"), "has no 'step' entry"),
        (_drop("pass"), "has no 'pass' entry"),
        (_set("world_size", 2.5), "'world_size' must be a whole number >= 1, got 2.5"),
        (_set("world_size", 0), "'world_size' must be a whole number >= 1, got 0"),
        (_set("samples_in_pass", "2"), "'samples_in_pass' must be a whole number >= 0, got '2'"),
        (_set("epoch", -2.0), "'epoch' must be a number >= 0, got -2.0"),
        (_old_layout(epoch=-1), "'epoch' must be a whole number >= 0, got -1"),
        (_old_layout(epoch=None), "has no 'epoch' entry"),
        (_old_layout(batch_in_epoch=float("inf")), "'batch_in_epoch' must be a whole number >= 0, got inf"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_a_damaged_resume_field_is_one_line_naming_it(damage, message, saved_state, small_clips, tmp_path, capsys):
    import copy

    out = tmp_path / "run"
    out.mkdir()
    state = copy.deepcopy(saved_state)
    damage(state)
    path = checkpoint.save_checkpoint(out / "checkpoint-00000001.pth", state)
    assert cli(_flags(small_clips, out, "--max_steps", "2", "--resume", "auto")) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("pretrain.py: error: "), err
    assert message in err[0] and str(path) in err[0], err
    assert not (out / "checkpoint-00000002.pth").exists()
