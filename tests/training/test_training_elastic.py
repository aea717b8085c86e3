"""torchrun restarts: a SIGKILLed worker, ``--max-restarts=1``, and the restarted group's process-group store."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch.distributed as dist
from _training_helpers import REPO, TINY_FLAGS

from training import checkpoint

PRETRAIN = str(REPO / "training" / "pretrain.py")

# One rank of a group set up as torchrun's restarted workers see it (the agent's store, a restart count).
_RANK_CODE = """
import sys, time, torch, torch.distributed as dist
from training.distributed import setup_distributed
time.sleep(float(sys.argv[1]))
info = setup_distributed("cpu", timeout_s=20)
total = torch.ones(1)
dist.all_reduce(total)
dist.destroy_process_group()
print("sum", int(total.item()))
"""


@contextlib.contextmanager
def _reaped(procs: list[subprocess.Popen]) -> Iterator[list[subprocess.Popen]]:
    """Kill whatever is still running when the block ends (a hung rank must not outlive the test)."""
    try:
        yield procs
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()


def _start_group(port: int, restart: int, argv: tuple[str, str], code: str = _RANK_CODE) -> list[subprocess.Popen]:
    """Two ranks running ``code`` with ``argv[rank]``, set up as torchrun's workers of restart ``restart``."""
    procs = []
    for rank, arg in enumerate(argv):
        env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO), "MASTER_ADDR": "127.0.0.1",
               "MASTER_PORT": str(port), "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": "2",
               "TORCHELASTIC_USE_AGENT_STORE": "True", "TORCHELASTIC_RESTART_COUNT": str(restart)}  # fmt: skip
        procs.append(
            subprocess.Popen(
                [sys.executable, "-c", code, arg],
                env=env,
                text=True,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
            )  # fmt: skip
        )
    return procs


def test_a_restarted_group_does_not_read_the_dead_groups_store_entries():
    # torchrun's agent keeps one store for every restart; the restarted rank 0 starts first here, so it
    # finds the previous group's entries before the new rank 1 writes its own (before the fix: a hang).
    server = dist.TCPStore("127.0.0.1", 0, is_master=True, multi_tenant=True)
    for restart, delays in enumerate([("0", "0"), ("0", "2")]):
        with _reaped(_start_group(server.port, restart, delays)) as procs:
            deadline = time.monotonic() + 45
            for proc in procs:
                try:
                    out, _ = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pytest.fail(f"restart {restart}: a rank was still setting up its process group after 45 s")
                assert proc.returncode == 0, f"restart {restart}: {out[-2000:]}"
                assert out.strip().splitlines()[-1] == "sum 2"


# One rank's --resume auto choice, each rank looking at its own folder (a view that differs between ranks).
_RESUME_CODE = """
import sys, torch.distributed as dist
from training.checkpoint import newest_loadable_on_every_rank
from training.distributed import setup_distributed
info = setup_distributed("cpu", timeout_s=20)
path, state = newest_loadable_on_every_rank(sys.argv[1], info)
dist.destroy_process_group()
print("resume", path.name, state["step"])
"""


def test_every_rank_resumes_from_the_checkpoint_the_main_rank_chose(tmp_path):
    # Before the fix each rank picked its own newest checkpoint: rank 1 here would have resumed at step 2.
    views = []
    for rank, step in enumerate((4, 2)):
        views.append(tmp_path / f"rank{rank}")
        checkpoint.save_checkpoint(checkpoint.checkpoint_path(views[-1], step), {"model": {}, "step": step})
    server = dist.TCPStore("127.0.0.1", 0, is_master=True, multi_tenant=True)
    with _reaped(_start_group(server.port, 0, (str(views[0]), str(views[1])), _RESUME_CODE)) as procs:
        for proc in procs:
            out, _ = proc.communicate(timeout=60)
            assert proc.returncode == 0, out[-2000:]
            assert out.strip().splitlines()[-1] == "resume checkpoint-00000004.pth 4"


def _records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]


def _rank_of(pid: int) -> int | None:
    env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return next((int(e[5:]) for e in env if e.startswith(b"RANK=")), None)


@pytest.mark.slow
def test_torchrun_restarts_after_a_sigkilled_worker_and_resumes_from_its_checkpoint(small_clips, tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "--max-restarts", "1", PRETRAIN, *TINY_FLAGS, "--data_path", str(small_clips), "--output_dir", str(out),
           "--batch_size", "2", "--max_steps", "30", "--lr", "1e-3", "--warmup_steps", "2", "--log_every", "5",
           "--save_every", "5", "--vis_every", "0", "--resume", "auto", "--dist_timeout", "60"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    log_file = tmp_path / "torchrun.log"
    with log_file.open("w") as log, _reaped([]) as procs:
        agent = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, text=True)
        procs.append(agent)
        deadline = time.monotonic() + 60
        while not checkpoint.list_checkpoints(out):
            assert agent.poll() is None, log_file.read_text()[-3000:]
            assert time.monotonic() < deadline, "no checkpoint within 60 s"
            time.sleep(0.02)
        workers = subprocess.run(["pgrep", "-P", str(agent.pid)], capture_output=True, text=True).stdout.split()
        victim = next(int(pid) for pid in workers if _rank_of(int(pid)) == 1)
        os.kill(victim, signal.SIGKILL)
        # Rank 0 cannot finish another step without rank 1: this is the checkpoint the restart must pick.
        expected = int(checkpoint.latest_checkpoint(out).stem.split("-")[1])
        t_kill = time.monotonic()
        try:
            rc = agent.wait(timeout=90)
        except subprocess.TimeoutExpired:
            agent.send_signal(signal.SIGTERM)  # the agent stops its workers before it exits
            agent.wait(timeout=60)
            pytest.fail("torchrun was still running 90 s after the SIGKILL:\n" + log_file.read_text()[-3000:])
    text = log_file.read_text()
    assert rc == 0, f"torchrun exited {rc} {time.monotonic() - t_kill:.0f} s after the SIGKILL:\n{text[-3000:]}"
    assert f"resumed from {out / f'checkpoint-{expected:08d}.pth'} at step {expected}" in text
    records = _records(out)
    starts = [r for r in records if r.get("event") == "start"]
    assert [r["step"] for r in starts] == [0, expected] and all(r["world_size"] == 2 for r in starts)
    after = [r["step"] for r in records[records.index(starts[1]) :] if "loss" in r]
    assert after == list(range(expected + 1, 31))
    end = records[-1]
    assert end["event"] == "end" and end["step"] == 30
    assert end["param_checksums"][0] == end["param_checksums"][1]
