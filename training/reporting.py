"""Rank 0's run outputs: ``log.jsonl`` (always), TensorBoard (when installed and asked for), a bar or lines."""

from __future__ import annotations

import contextlib
import json
import logging
import sys
from pathlib import Path
from typing import Any

from .config import RunConfig
from .errors import TrainingError

log = logging.getLogger("rsp.train")


class Reporter:
    """Rank 0's outputs: JSONL (always), TensorBoard (when installed and --log_dir is set), a bar or lines."""

    def __init__(self, run: RunConfig, total_steps: int, start_step: int, enabled: bool) -> None:
        self.enabled = enabled
        self.file = None
        self.tb = None
        self.bar = None
        if not enabled:
            return
        self.path = Path(run.output_dir) / "log.jsonl"
        self.file = open(self.path, "a")  # closed in close()
        if run.log_dir:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(log_dir=run.log_dir)
            except ImportError:  # TensorBoard is optional
                log.info("tensorboard is not installed; logging to %s only", self.path)
        if sys.stderr.isatty() and not run.no_progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total_steps, initial=start_step, unit="step", dynamic_ncols=True)

    def write(self, record: dict[str, Any], console: bool = False) -> None:
        if not self.enabled:
            return
        try:
            self.file.write(json.dumps(record) + "\n")
            self.file.flush()
        except OSError as err:  # a full disk: the checkpoints already written stay as they are
            raise TrainingError(
                f"cannot write {self.path.resolve()}: {err.strerror or err}. Free space there, "
                "then rerun with --resume auto (the checkpoints written so far are intact)"
            ) from err
        step = record.get("step", 0)
        if self.tb is not None:
            for key, value in record.items():
                if isinstance(value, (int, float)) and key != "step":
                    self.tb.add_scalar(f"train/{key}", value, step)
        if self.bar is not None and "loss" in record:
            self.bar.n = step
            self.bar.set_postfix(
                loss=f"{record['loss']:.4f}", kl=f"{record['kl_value']:.3f}", lr=f"{record['lr']:.2e}", refresh=False
            )
            self.bar.refresh()
        elif console:
            shown = {k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in record.items()}
            print(" ".join(f"{k}={v}" for k, v in shown.items()), flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.tb is not None:
            self.tb.close()
        if self.file is not None:
            with contextlib.suppress(OSError):  # the write that failed already raised the error to report
                self.file.close()
