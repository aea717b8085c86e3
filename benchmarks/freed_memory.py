"""What glibc's freed-memory reuse (``training.memory.reuse_freed_memory``) buys the encoder's CPU paths.

By default glibc maps each large block afresh and unmaps it when it is freed, so every batch
faults its activations' pages in again. The trainer turns reuse on (its gain is in
benchmarks/train_step.py's rows). This script measures each encoder path with glibc's defaults and with
reuse, each in a fresh process (the setting is process-wide and cannot be undone), as images/s and
page faults per call. docs/inference.md records what it found, and why the command line keeps
glibc's defaults.

    python benchmarks/freed_memory.py                     # ViT-S/16 at 224, batch 1 and 32
    python benchmarks/freed_memory.py --paths "eager fp32" --batch-sizes 8

Run it on an idle machine (the load average is printed). The training step's rows are in
benchmarks/train_step.py (``ours bf16`` against ``ours bf16 no-reuse``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import torch

import rsp_zoo

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "benchmarks")]  # the trainer's module, and a sibling script
from inference_paths import ENGINE_PATHS, build_path  # noqa: E402 (a sibling script, found through the path set above)

from training.memory import reuse_freed_memory  # noqa: E402 (the trainer's, found through the path set above)

TORCH_PATHS = [name for name, (backend, _, _) in ENGINE_PATHS.items() if backend == "torch"]


def measure(path: str, batch: int, reuse: bool, args: argparse.Namespace) -> dict[str, object]:
    """images/s and page faults per call of one engine path, in this process."""
    if reuse:
        assert reuse_freed_memory(), "this C library has no mallopt (not glibc)"
    model = rsp_zoo.load(args.model, pretrained=False, img_size=args.img_size)
    encoder = build_path(path, model)
    images = torch.randn(batch, 3, args.img_size, args.img_size)
    encoder(images)  # warm-up: first-call set-up is not timed
    times, faults = [], []
    for _ in range(args.iters):
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        start = time.perf_counter()
        encoder(images)
        times.append(time.perf_counter() - start)
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
    best = min(times)
    return {"images_per_s": batch / best, "ms_per_call": best * 1e3, "faults_per_call": sum(faults) / len(faults)}


def main(argv: list[str] | None = None) -> list[dict[str, object]]:
    p = argparse.ArgumentParser(description="glibc freed-memory reuse on the encoder paths (see the docstring).")
    p.add_argument("--model", default="vit_s16_k400", help="a registry name, built with random weights")
    p.add_argument("--img-size", type=int, default=224)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 32])
    p.add_argument("--paths", nargs="+", default=TORCH_PATHS, choices=TORCH_PATHS)
    p.add_argument("--iters", type=int, default=5, help="timed calls per row (the best is kept)")
    p.add_argument("--json", help="also write the results here")
    p.add_argument("--_one", nargs=3, metavar=("PATH", "BATCH", "REUSE"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args._one:  # child process: one row, JSON on stdout
        path, batch, reuse = args._one
        print(json.dumps(measure(path, int(batch), reuse == "reuse", args)))
        return []

    print(f"CPU: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"torch {torch.get_num_threads()} threads; load average {os.getloadavg()[0]:.2f}")  # fmt: skip
    rows = []
    for path in args.paths:
        for batch in args.batch_sizes:
            row: dict[str, object] = {"path": path, "batch": batch}
            for mode in ("default", "reuse"):
                cmd = [sys.executable, __file__, "--_one", path, str(batch), mode, "--model", args.model,
                       "--img-size", str(args.img_size), "--iters", str(args.iters)]  # fmt: skip
                done = subprocess.run(cmd, capture_output=True, text=True, check=True)
                row[mode] = json.loads(done.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(f"  measured {path}, batch {batch}", flush=True)
    print(f"\n{args.model} at {args.img_size} px; best of {args.iters} calls per row")
    print(f"{'path':<14} {'batch':>5} {'img/s default':>14} {'img/s reuse':>12} {'x default':>10} "
          f"{'faults/call default':>20} {'faults/call reuse':>18}")  # fmt: skip
    for r in rows:
        d, u = r["default"], r["reuse"]
        print(f"{r['path']:<14} {r['batch']:>5} {d['images_per_s']:>14.2f} {u['images_per_s']:>12.2f} "
              f"{u['images_per_s'] / d['images_per_s']:>9.2f}x {d['faults_per_call']:>20,.0f} "
              f"{u['faults_per_call']:>18,.0f}")  # fmt: skip
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
