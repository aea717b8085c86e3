"""The trainer's errors: each stops a run for a reason the user can act on, in one line that says how."""

from __future__ import annotations


class TrainingError(RuntimeError):
    """A run stopped for a reason the user can act on; the message says what and how."""


class NonFiniteLossError(TrainingError):
    """The loss became NaN or infinite; the run stopped before the optimizer applied it."""


class Interrupted(TrainingError):
    """Ctrl-C (SIGINT): the run stopped at a step boundary, with a checkpoint when a step was done."""
