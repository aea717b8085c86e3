"""Start-up time of the ``rsp-zoo`` command line: wall time of light commands against bare Python.

    python benchmarks/cli_startup.py [--repeats 5] [--json FILE]

Each command runs ``--repeats`` times as a fresh ``python -m rsp_zoo`` process; the table gives
the median wall time and its ratio to the baseline measured in the same run, a Python process
that imports nothing (``python -c pass``), plus whether torch was imported.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

COMMANDS = (["--help"], ["--version"], ["list"], ["info", "vit_s16_k400"])
# Runs a command in-process, then reports whether it imported torch.
_PROBE = (
    "import sys, rsp_zoo.cli\n"
    "try:\n    rsp_zoo.cli.main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
    "print('torch' in sys.modules, file=sys.stderr)"
)


def median_wall(argv: list[str], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        subprocess.run(argv, capture_output=True, check=False)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = parser.parse_args()
    baseline = median_wall([sys.executable, "-c", "pass"], args.repeats)
    rows = [{"command": "python -c pass (baseline)", "seconds": baseline, "ratio": 1.0, "torch": False}]
    for command in COMMANDS:
        seconds = median_wall([sys.executable, "-m", "rsp_zoo", *command], args.repeats)
        probe = subprocess.run([sys.executable, "-c", _PROBE, *command], capture_output=True, text=True, check=False)
        torch = probe.stderr.strip().splitlines()[-1] == "True"
        rows.append(
            {"command": "rsp-zoo " + " ".join(command), "seconds": seconds, "ratio": seconds / baseline, "torch": torch}
        )
    print(f"median of {args.repeats} runs, {sys.executable}")
    print(f"{'command':32s} {'seconds':>8s} {'x baseline':>10s}  imports torch")
    for row in rows:
        print(f"{row['command']:32s} {row['seconds']:8.3f} {row['ratio']:10.1f}  {'yes' if row['torch'] else 'no'}")
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(rows, handle, indent=1)


if __name__ == "__main__":
    main()
