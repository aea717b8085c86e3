"""training.memory.reuse_freed_memory: glibc keeps a training step's freed memory for the next step."""

from __future__ import annotations

import ctypes
import os
import subprocess
import sys
from pathlib import Path

import pytest

from training import memory

REPO = Path(__file__).resolve().parents[2]

# Page faults of training steps 3-6 of a small RSP (batch 32): a step frees tens of MiB of activations at once.
# "fresh" pins glibc's mmap threshold at its 128 KiB default, which also switches off its dynamic threshold: every
# large block is mapped afresh and unmapped when freed. Left alone, glibc sometimes raises the threshold by step 3
# by itself and sometimes not (steps 3-6 faulted 1,127 to 132,452 pages over fresh processes), so the untouched
# default is no stable yardstick.
_FAULTS = """
import ctypes, resource, sys, torch
from training.memory import reuse_freed_memory
from training.config import model_config
from training.model import RSP, Draws
if sys.argv[1] == "tuned":
    assert reuse_freed_memory()
else:
    assert ctypes.CDLL("libc.so.6").mallopt(-3, 128 * 1024) == 1  # M_MMAP_THRESHOLD
torch.manual_seed(0)
cfg = model_config("rsp_vit_tiny_patch16", img_size=112, depth=2, decoder_embed_dim=192, decoder_depth=2,
                   decoder_num_heads=3)
model = RSP(cfg).train()
b, s = 32, cfg.img_size
x = torch.randn(b, 3, s, s)
draws = Draws(perturb_eps=torch.randn(b, 3, s, s), post_index=torch.randint(0, cfg.discrete, (b, cfg.stoch)),
              prior_index=torch.randint(0, cfg.discrete, (b, cfg.stoch)), mask_noise=torch.rand(b, cfg.num_patches))
faults = []
for _ in range(6):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    model(x, x, draws).loss.backward()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(sum(faults[2:]))
"""


def _faults(mode: str) -> int:
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True, env=env)
    return int(done.stdout.split()[-1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_training_step_reuses_the_memory_the_previous_step_freed():
    # Mapped afresh, the freed activations go back to the kernel and the next step faults them in again.
    fresh, tuned = _faults("fresh"), _faults("tuned")
    assert fresh > 10_000, fresh
    assert tuned < fresh / 10, (tuned, fresh)


def test_without_glibc_it_reports_that_nothing_changed(monkeypatch):
    def no_libc(name: str) -> None:
        raise OSError(f"{name}: cannot open shared object file")

    monkeypatch.setattr(ctypes, "CDLL", no_libc)
    assert memory.reuse_freed_memory() is False
