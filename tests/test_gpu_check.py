"""benchmarks/gpu_check.sh --dry-run: every step of the GPU check runs on the CPU and lands in one JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_the_dry_run_runs_every_step_and_writes_one_json(tmp_path):
    out = tmp_path / "check.json"
    env = {
        **os.environ,
        "PYTHON": sys.executable,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
    }
    cmd = ["bash", str(ROOT / "benchmarks" / "gpu_check.sh"), "--dry-run", "--out", str(out)]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=400)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    result = json.loads(out.read_text())
    failed = [(s["name"], s["rc"], s["log_tail"][-800:]) for s in result["steps"] if s["rc"] != 0]
    assert result["ok"] and not failed, failed
    assert [s["name"] for s in result["steps"]] == [
        "cuda_tests",
        "train_step",
        "clips",
        "smoke",
        "resume",
        "loader",
        "inference",
    ]
    assert result["dry_run"] and result["device"] == "cpu"
    assert result["torchrun"]["resumed"], result["torchrun"]
    assert result["train_step"][0]["flops"] > 0 and result["train_step"][0]["mfu_h100_bf16"] > 0
    assert result["loader"]["need_pairs_s"] > 0 and result["loader"]["rows"][0]["pairs_s"] > 0
    assert {r["path"] for r in result["inference"]} >= {"eager fp32", "bf16 autocast"}
    # An existing output is refused, never overwritten.
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "--overwrite" in again.stderr
