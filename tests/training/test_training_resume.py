"""Resuming checks the whole config: another run is refused by name, another batch or world size resumes exactly."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from _training_helpers import REPO, TINY_FLAGS

import training.data
from training.checkpoint import checkpoint_path, load_checkpoint, save_checkpoint
from training.data import ResumableDistributedSampler
from training.pretrain import cli


def _flags(clips: Path, out: Path, *extra: str) -> list[str]:
    return [*TINY_FLAGS, "--data_path", str(clips), "--output_dir", str(out), "--lr", "1e-3", "--warmup_steps", "1",
            "--log_every", "1", "--vis_every", "0", "--save_every", "1", "--keep_last", "0", *extra]  # fmt: skip


@pytest.fixture
def reads(monkeypatch) -> list[int]:
    """The sampler indices the loader reads, in order (the loader runs in this process: --num_workers 0)."""
    seen: list[int] = []
    real = training.data.FramePairDataset.__getitem__

    def spy(self, index: int):
        seen.append(int(index))
        return real(self, index)

    monkeypatch.setattr(training.data.FramePairDataset, "__getitem__", spy)
    return seen


def test_a_resume_with_another_batch_size_goes_on_from_the_samples_consumed(small_clips, tmp_path, reads):
    # The four clips make a pass of 4 samples: 2 steps of batch 2, or 4 of batch 1.
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    assert cli(_flags(small_clips, ref, "--batch_size", "2", "--max_steps", "2")) == 0
    one_pass = reads[:]
    assert sorted(i % 4 for i in one_pass) == [0, 1, 2, 3]
    reads.clear()
    assert cli(_flags(small_clips, cut, "--batch_size", "2", "--max_steps", "1")) == 0
    assert reads[:2] == one_pass[:2]  # (the loader then fetched the next batch before the loop stopped)
    reads.clear()
    # Batch 1 from the step-1 checkpoint: the pass's two remaining samples, then the next pass.
    assert cli(_flags(small_clips, cut, "--batch_size", "1", "--max_steps", "3", "--resume", "auto")) == 0
    assert reads == one_pass[2:]
    state = load_checkpoint(checkpoint_path(cut, 3))
    assert (state["pass"], state["samples_in_pass"], state["epoch"]) == (1, 0, 2.0)  # 2 pairs a read: 2 epochs
    assert state["config"]["optim"]["batch_size"] == 1


def test_a_batch_size_that_does_not_divide_the_position_is_refused(small_clips, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(_flags(small_clips, out, "--batch_size", "2", "--max_steps", "1")) == 0
    capsys.readouterr()
    assert cli(_flags(small_clips, out, "--batch_size", "3", "--max_steps", "2", "--resume", "auto")) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stopped 2 samples into pass 0" in err[0] and "--batch_size 3" in err[0], err


def test_the_position_is_right_under_another_world_size():
    from training.checkpoint import resume_batch
    from training.errors import TrainingError

    # One process of batch 4 consumed 4 samples; two processes of batch 1 go on from sample 4 of the same order.
    dataset = list(range(12))
    alone = ResumableDistributedSampler(dataset, num_replicas=1, rank=0, shuffle=True, seed=5)
    order = list(alone)
    micro = resume_batch(Path("c.pth"), samples=4, pass_index=0, batch_size=1, accum_iter=1, world_size=2)
    assert micro == 2
    rest = []
    for rank in range(2):
        sampler = ResumableDistributedSampler(dataset, num_replicas=2, rank=rank, shuffle=True, seed=5)
        sampler.skip = micro * 1  # what the loop sets: micro-batches x batch size
        rest.append(list(sampler))
    assert sorted(rest[0] + rest[1]) == sorted(order[4:])
    assert [rest[r][j] for j in range(4) for r in range(2)] == order[4:]  # dealt in turn, as before
    with pytest.raises(TrainingError, match=r"stopped 4 samples into pass 0, .* --batch_size 3 x --accum_iter 1 x 2"):
        resume_batch(Path("c.pth"), samples=4, pass_index=0, batch_size=3, accum_iter=1, world_size=2)
    with pytest.raises(TrainingError, match="--accum_iter 2"):  # one micro-batch of 2: half a step of 2 x 2
        resume_batch(Path("c.pth"), samples=2, pass_index=0, batch_size=2, accum_iter=2, world_size=1)


def test_a_resume_of_another_run_names_every_differing_setting(small_clips, tmp_path, capsys, caplog):
    out = tmp_path / "run"
    assert cli(_flags(small_clips, out, "--batch_size", "2", "--max_steps", "1")) == 0
    capsys.readouterr()
    other = ["--seed", "3", "--min_distance", "2", "--decoder_depth", "2"]
    assert cli(_flags(small_clips, out, "--batch_size", "2", "--max_steps", "2", "--resume", "auto", *other)) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checkpoint-00000001.pth was trained with" in err[0], err
    for item in ("--seed 0 (flags: 3)", "--min_distance 4 (flags: 2)", "--decoder_depth 1 (flags: 2)"):
        assert item in err[0]
    # What steers the optimiser may change, with a warning naming it.
    with caplog.at_level("WARNING"):
        assert cli(_flags(small_clips, out, "--batch_size", "2", "--max_steps", "2", "--resume", "auto",
                          "--clip_grad", "1.0")) == 0  # fmt: skip
    assert any("--clip_grad None (flags: 1.0)" in r.getMessage() for r in caplog.records)


def test_an_older_checkpoint_with_the_flags_as_a_dict_resumes(small_clips, tmp_path, capsys):
    out = tmp_path / "run"
    assert cli(_flags(small_clips, out, "--batch_size", "2", "--max_steps", "1")) == 0
    path = checkpoint_path(out, 1)
    state = load_checkpoint(path)
    # What the trainer wrote before TrainConfig: vars(args), micro-batches of its own batch size, no sample count.
    flat = {k: v for section in state.pop("config").values() for k, v in section.items()}
    state["args"] = {**flat, "world_size": 1, "local_rank": -1, "dist_url": "env://", "ratio": "1.0"}
    state["epoch"], state["batch_in_epoch"] = state.pop("pass"), state.pop("samples_in_pass") // 2
    state["format"] = "rsp-zoo-train-1"
    save_checkpoint(path, state)
    assert cli(_flags(small_clips, out, "--batch_size", "1", "--max_steps", "3", "--resume", str(path))) == 0
    assert load_checkpoint(checkpoint_path(out, 3))["pass"] == 1  # samples 2 and 3 of the pass, then pass 1
    # One that records no config at all is refused in one line.
    del state["args"], state["model_config"]
    save_checkpoint(path, state)
    capsys.readouterr()
    assert cli(_flags(small_clips, out, "--batch_size", "2", "--max_steps", "3", "--resume", str(path))) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "records no training config" in err[0], err
    assert torch.load(path, weights_only=True)["step"] == 1  # refused, untouched


@pytest.mark.slow
def test_a_resume_on_two_processes_goes_on_from_one_process_position(small_clips, tmp_path):
    out = tmp_path / "run"
    # One process, batch 1: two steps consume samples 0 and 1 of the 4-sample pass.
    assert cli(_flags(small_clips, out, "--batch_size", "1", "--max_steps", "2")) == 0
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(REPO / "training" / "pretrain.py"),
           *_flags(small_clips, out, "--batch_size", "1", "--max_steps", "3", "--resume", "auto")]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    # Step 3 on two processes reads samples 2 and 3: the pass ends there.
    state = load_checkpoint(checkpoint_path(out, 3))
    assert (state["world_size"], state["pass"], state["samples_in_pass"]) == (2, 1, 0)
    assert "batch_in_epoch" not in state


def _to_layout_1(state: dict, keep_samples: bool) -> dict:
    """A checkpoint as the trainer wrote it before "pass": the pass as "epoch", micro-batches as "batch_in_epoch"."""
    old = dict(state, format="rsp-zoo-train-1", epoch=state.pop("pass"))
    old["batch_in_epoch"] = state["samples_in_pass"] // (state["config"]["optim"]["batch_size"] * state["world_size"])
    if not keep_samples:  # older still: no sample count
        del old["samples_in_pass"]
    optim = old["config"]["optim"]
    optim["start_epoch"] = optim.pop("start_pass")
    return old


@pytest.mark.parametrize("keep_samples", [True, False], ids=["samples_in_pass", "batch_in_epoch only"])
def test_a_checkpoint_in_the_old_layout_resumes_where_it_stopped(small_clips, tmp_path, keep_samples):
    # Pass 0 is 4 samples, 2 steps of batch 2: the cut at step 1 is in the middle of it, the end at step 3 in pass 1.
    ref, cut = tmp_path / "ref", tmp_path / "cut"
    assert cli(_flags(small_clips, ref, "--batch_size", "2", "--max_steps", "3")) == 0
    assert cli(_flags(small_clips, cut, "--batch_size", "2", "--max_steps", "1")) == 0
    path = checkpoint_path(cut, 1)
    save_checkpoint(path, _to_layout_1(load_checkpoint(path), keep_samples))
    assert cli(_flags(small_clips, cut, "--batch_size", "2", "--max_steps", "3", "--resume", str(path))) == 0
    a, b = load_checkpoint(checkpoint_path(ref, 3)), load_checkpoint(checkpoint_path(cut, 3))
    assert (b["pass"], b["samples_in_pass"], b["epoch"], b["format"]) == (1, 2, 3.0, "rsp-zoo-train-2")
    assert "batch_in_epoch" not in b and b["config"]["optim"]["start_pass"] == 0
    worst = max((a["model"][k] - b["model"][k]).abs().max().item() for k in a["model"])
    assert worst <= 1e-6, f"resumed weights differ by {worst}"


def test_the_authors_start_epoch_flag_sets_the_first_pass():
    from training.pretrain import parse_config

    assert parse_config(["--data_path", "v", "--start_epoch", "3"])[0].optim.start_pass == 3
    assert parse_config(["--data_path", "v", "--start_pass", "2"])[0].optim.start_pass == 2
