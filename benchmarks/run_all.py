"""Every benchmark of the project in one table: each measurement beside its baseline from the same run.

    python benchmarks/run_all.py                  # full runs (about 20 minutes on 2 CPU cores)
    python benchmarks/run_all.py --quick          # smoke runs of each
    python benchmarks/run_all.py --device cuda    # training step and propagation on the GPU
    python benchmarks/run_all.py --only train_step propagation --json out/bench/all.json
    python benchmarks/run_all.py --authors_repo ~/src/RSP   # the training step also beside the authors' code

Each benchmark runs in its own process (``benchmarks/<name>.py --json FILE``), so the peak
memory column is that process's own: peak resident memory on the CPU (``ru_maxrss``), or, for the
training step, the row's own peak (CUDA allocator peak on a GPU). The matmul-limit column is the
row's FLOPs at this machine's measured square-matmul rate (fp32, or bf16 for bf16 rows): images/s
for inference, seconds a step for training, with the share of it the row reaches. The individual
scripts print more detail (ISA, accuracy); see their docstrings.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
BENCHMARKS = ("inference", "train_step", "propagation")


def run_benchmark(name: str, extra: list[str], out_dir: Path) -> tuple[Any, float]:
    """Run ``benchmarks/<name>.py`` with ``--json``; returns (its JSON, the process's peak RSS in GiB)."""
    result = out_dir / f"{name}.json"
    cmd = [sys.executable, str(HERE / f"{name}.py"), "--json", str(result), *extra]
    print(f"$ {' '.join(cmd)}", flush=True)
    proc = subprocess.Popen(cmd)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise SystemExit(f"benchmarks/{name}.py failed with exit code {proc.returncode}")
    return json.loads(result.read_text()), usage.ru_maxrss / 2**20  # KiB -> GiB (Linux)


def _accuracy_note(data: dict[str, Any], path: str) -> str:
    """The path's accuracy against eager fp32 for each model checked: [CLS] cosine and J&F change."""
    parts = []
    for model, paths in data.get("accuracy", {}).items():
        entry = paths.get(path, {})
        if "min_cosine" not in entry:
            continue
        parts.append(f"{model}: cos {entry['min_cosine']:.5f}, J&F {entry['jf_change']:+.2f}")
    return "; ".join(parts)


def inference_rows(data: dict[str, Any], peak: float) -> list[dict[str, Any]]:
    rows = []
    for r in data["results"]:
        if "note" in r or r["path"] == "eager fp32":
            continue
        base = next(b for b in data["results"] if b["batch"] == r["batch"] and b["path"] == "eager fp32")
        default = f" (the default: {r['chosen']})" if r["path"] == data.get("default_path") else ""
        latency = f", {r['ms_per_batch']:.1f} ms/frame" if r["batch"] == 1 else ""
        base_latency = f", {base['ms_per_batch']:.1f} ms/frame" if r["batch"] == 1 else ""
        rows.append(
            {
                "benchmark": "inference",
                "measurement": f"{data['model']} {r['path']}{default}, batch {r['batch']}, setup {r['setup_s']:.0f} s "
                f"[{data.get('cpu', '?')}] ({_accuracy_note(data, r['path'])})",
                "value": f"{r['images_per_s']:.1f} img/s{latency}",
                "baseline": f"eager fp32 {base['images_per_s']:.1f} img/s{base_latency} "
                f"({base['images_per_s'] / base['limit_images_per_s']:.0%} of its limit)",
                "ratio": r["ratio"],
                "peak": peak,
                "limit": f"{r['limit_images_per_s']:.1f} img/s {r['limit_kind']}, "
                f"{r['images_per_s'] / r['limit_images_per_s']:.0%} of it",
            }
        )
    return rows


def _step_limit(r: dict[str, Any]) -> str:
    """A training row's matmul limit: the seconds its FLOPs take at the matmul rate, and the share reached."""
    if not r.get("limit_s"):
        return "-"
    return f"{r['limit_s']:.2f} s/step ({r['flops'] / 1e9:.0f} GFLOP), {r['limit_s'] / r['step_s']:.0%} of it"


def _pairs_row(measurement: str, r: dict[str, Any], base_label: str, base: dict[str, Any]) -> dict[str, Any]:
    """One training-step row: ``r``'s pairs/s against ``base``'s, measured in the same run."""
    return {
        "benchmark": "train_step",
        "measurement": measurement,
        "value": f"{r['pairs_per_s']:.3f} pairs/s",
        "baseline": f"{base_label} {base['pairs_per_s']:.3f} pairs/s",
        "ratio": r["pairs_per_s"] / base["pairs_per_s"],
        "peak": r["peak_gib"],
        "limit": _step_limit(r),
    }


def train_step_rows(data: dict[str, Any], _peak: float) -> list[dict[str, Any]]:
    results = {r["row"]: r for r in data["results"]}
    base = results["release"]
    rows = [
        _pairs_row(f"{name} (peak {r['peak_gib']:.2f} GiB vs release {base['peak_gib']:.2f} GiB)", r, "release", base)
        for name, r in results.items()
        if name != "release"
    ]
    authors = results.get("authors fp32")
    if authors:  # the yardstick: the authors' own fp32 step (run with --authors_repo)
        rows += [
            _pairs_row(f"{name} vs the authors' code", r, "authors fp32", authors)
            for name, r in results.items()
            if name.startswith("ours") or name == "authors bf16"
        ]
    return rows


def propagation_rows(data: list[dict[str, Any]], peak: float) -> list[dict[str, Any]]:
    rows = []
    for r in data:
        where = f"{r['grid']} grid ({r['frame']})"
        if r.get("mask_loops_s"):
            rows.append(
                {
                    "benchmark": "propagation",
                    "measurement": f"neighbourhood mask, {where}",
                    "value": f"{r['mask_vectorised_s'] * 1e3:.2f} ms",
                    "baseline": f"4 nested loops {r['mask_loops_s']:.1f} s",
                    "ratio": r["mask_loops_s"] / r["mask_vectorised_s"],
                    "peak": peak,
                }
            )
        rows.append(
            {
                "benchmark": "propagation",
                "measurement": f"propagation step (queue 30), {where}",
                "value": f"{r['step_s'] * 1e3:.0f} ms",
                "baseline": f"dense recipe {r['reference_step_s'] * 1e3:.0f} ms",
                "ratio": r["reference_step_s"] / r["step_s"],
                "peak": peak,
            }
        )
        # A whole frame: features + our step + decoding, against the same frame with the dense step.
        ours = r["propagate_frame_s"] + r["features_frame_s"]
        dense = ours - r["step_s"] + r["reference_step_s"]
        rows.append(
            {
                "benchmark": "propagation",
                "measurement": f"frame incl. ViT-S/16 features (excl.: {r['propagate_frame_s'] * 1e3:.0f} ms), {where}",
                "value": f"{ours * 1e3:.0f} ms",
                "baseline": f"with the dense step {dense * 1e3:.0f} ms",
                "ratio": dense / ours,
                "peak": peak,
            }
        )
    return rows


ROW_MAKERS = {"inference": inference_rows, "train_step": train_step_rows, "propagation": propagation_rows}


def print_table(rows: list[dict[str, Any]]) -> None:
    print("\n| benchmark | measurement | value | baseline (same run) | ratio | peak memory | matmul limit |")
    print("|---|---|---|---|---:|---:|---|")
    for r in rows:
        print(
            f"| {r['benchmark']} | {r['measurement']} | {r['value']} | {r['baseline']} | {r['ratio']:,.2f}x "
            f"| {r['peak']:.2f} GiB | {r.get('limit', '-')} |"
        )


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description="Run every benchmark and print one table.")
    p.add_argument("--quick", action="store_true", help="smoke runs (fewer steps and repeats)")
    p.add_argument("--device", default="cpu", help="device for the training-step and propagation benchmarks")
    p.add_argument("--only", nargs="+", choices=BENCHMARKS, default=list(BENCHMARKS))
    p.add_argument("--authors_repo", help="a checkout of github.com/huiwon-jang/RSP: the training step adds its rows")
    p.add_argument("--json", help="also write the table rows here")
    args = p.parse_args(argv)
    authors = ["--authors_repo", args.authors_repo] if args.authors_repo else []
    extra = {
        "inference": ["--quick"] if args.quick else [],
        "train_step": ["--device", args.device, *(["--quick"] if args.quick else []), *authors],
        "propagation": ["--device", args.device, *(["--repeats", "1"] if args.quick else [])],
    }
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only:
            data, peak = run_benchmark(name, extra[name], Path(tmp))
            rows += ROW_MAKERS[name](data, peak)
    print_table(rows)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
