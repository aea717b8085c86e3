"""``training/pretrain.py`` with slow optimizer steps, so a test can signal it mid-run.

python tests/training/_slow_pretrain.py SECONDS_PER_STEP [pretrain flags ...]
"""

from __future__ import annotations

import sys
import time

from _training_helpers import REPO  # noqa: F401 - puts the checkout on sys.path

import training.engine as engine
from training.pretrain import cli

delay = float(sys.argv.pop(1))
real_step = engine.Trainer.optimizer_step


def slow_step(self, lr: float, log_step: bool) -> None:  # noqa: ANN001
    time.sleep(delay)
    real_step(self, lr, log_step)


engine.Trainer.optimizer_step = slow_step
sys.exit(cli(sys.argv[1:]))
