"""``training/pretrain.py`` with slow optimizer steps, so a test can signal it mid-run.

python tests/training/_slow_pretrain.py SECONDS_PER_STEP [pretrain flags ...]
"""

from __future__ import annotations

import sys
import time

import training.loop as loop
from training.pretrain import cli

delay = float(sys.argv.pop(1))
real_step = loop.Trainer.optimizer_step


def slow_step(self: loop.Trainer, lr: float, log_step: bool) -> None:
    time.sleep(delay)
    real_step(self, lr, log_step)


loop.Trainer.optimizer_step = slow_step
sys.exit(cli(sys.argv[1:]))
