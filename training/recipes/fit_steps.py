"""How many training steps fit a time budget, from a short calibration run's log (the GPU stage's sizing).

    python -m training.recipes.fit_steps RUN/log.jsonl --seconds 300 [--skip 20]

Prints one integer: the seconds divided by the median ``step_s`` the run logged after step ``--skip``
(the first steps hold the GPU's and the loader's start-up). ``step_s`` is wall time per step, the
waits for the loader included, so the figure is what the machine sustains, not what the GPU could do.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from training.curves import read_log


def fit_steps(log: Path, seconds: float, skip: int = 20) -> int:
    """Whole steps of the logged speed that fit ``seconds``; an error when none logged or no time is left."""
    if seconds <= 0:
        raise SystemExit(f"fit_steps: {seconds:.0f} s left to train: give the stage a larger budget (BUDGET)")
    times = [row["step_s"] for row in read_log(log) if "step_s" in row and row["step"] > skip]
    if not times:
        raise SystemExit(f"fit_steps: {log} logs no step_s after step {skip}: calibrate longer or log more often")
    return int(seconds / statistics.median(times))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log", type=Path, help="the calibration run's log.jsonl")
    p.add_argument("--seconds", type=float, required=True, help="time the steps may take")
    p.add_argument("--skip", type=int, default=20, help="steps of start-up left out of the speed")
    args = p.parse_args(argv)
    if (steps := fit_steps(args.log, args.seconds, args.skip)) < 1:
        raise SystemExit(f"fit_steps: not one step fits {args.seconds:.0f} s at the logged speed")
    print(steps)
    return 0


if __name__ == "__main__":
    main()
