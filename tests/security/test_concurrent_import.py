"""Parallel `rsp-zoo import` of different files: every process succeeds and the last writer's file stays."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import torch
from _core_helpers import tiny_entry, tiny_state_dict, write_manifest

from rsp_zoo.hub import _sources as weights


def test_parallel_imports_of_two_files_leave_one_good_copy(tmp_path, monkeypatch):
    manifest = write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry())
    files = []
    for seed in (1, 2):
        files.append(tmp_path / f"rsp{seed}.pth")
        torch.save(
            {"model": tiny_state_dict(seed=seed), "args": argparse.Namespace(model="vit_tiny_patch16")}, files[-1]
        )
    env = {**os.environ, "RSP_ZOO_MANIFEST": str(manifest), "RSP_ZOO_HOME": str(weights.cache_dir())}
    folder = weights.cache_dir() / "weights" / "tiny"
    for _ in range(3):
        procs = [
            subprocess.Popen(
                [sys.executable, "-m", "rsp_zoo", "import", "tiny", str(files[i % 2])],
                env=env,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for i in range(4)
        ]
        outputs = [p.communicate(timeout=300) for p in procs]
        assert all(p.returncode == 0 for p in procs), outputs
        written = {out.strip().splitlines()[-1] for out, _ in outputs}
        left = sorted(folder.glob("*.safetensors"))
        assert len(left) == 1 and str(left[0]) in written, (left, written)
        assert left[0].name == f"{weights.sha256_file(left[0], use_memo=False)}.safetensors"
        assert sorted(p.name for p in folder.glob("*.json")) == [left[0].with_suffix(".json").name]
        assert not [p for p in folder.iterdir() if p.name.startswith(".") and not p.name.endswith(".lock")]
        assert weights.cached_path("tiny") == left[0]
