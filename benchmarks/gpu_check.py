"""The Python half of ``benchmarks/gpu_check.sh``: the inference paths, and the one JSON of results.

    python benchmarks/gpu_check.py inference --device cuda --json OUT       # images/s per path and batch
    python benchmarks/gpu_check.py report WORK OUT [--overwrite]            # WORK's step records -> OUT

``report`` reads what the shell script's steps left in WORK (``steps.jsonl``: name, exit status,
seconds; each step's log and JSON) and writes one file: the device, each step's outcome, the
training step's pairs/s and MFU (its counted FLOPs over the step time, against the H100's dense
bf16 peak), the torchrun smoke's steps before and after the resume, the loader's rate beside the
step's, and the inference paths.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "benchmarks")]

from rsp_zoo.data import atomic_write, check_new_output  # noqa: E402

H100_BF16_DENSE = 989e12


def inference(device: str, model_name: str, size: int, batches: list[int], compile_: bool) -> list[dict[str, Any]]:
    """Images/s of the encoder's torch paths on ``device`` (random init: speed does not depend on the weights)."""
    import rsp_zoo
    from rsp_zoo.runtime import Engine

    model = rsp_zoo.load(model_name, pretrained=False).to(device).eval()
    paths: dict[str, Any] = {"eager fp32": Engine(model, "torch", "fp32")}
    if device.startswith("cuda") or torch.backends.mkldnn.is_available():
        paths["bf16 weights"] = Engine(model, "torch", "bf16")

    def autocast(x: torch.Tensor) -> Any:
        with torch.inference_mode(), torch.autocast(torch.device(device).type, dtype=torch.bfloat16):
            return model(x)

    paths["bf16 autocast"] = autocast
    if compile_:
        compiled = torch.compile(model)

        def compiled_autocast(x: torch.Tensor) -> Any:
            with torch.inference_mode(), torch.autocast(torch.device(device).type, dtype=torch.bfloat16):
                return compiled(x)

        paths["bf16 autocast + torch.compile"] = compiled_autocast
    rows = []
    for batch in batches:
        x = torch.randn(batch, 3, size, size, device=device)
        for name, run in paths.items():
            run(x)  # warm-up (and compile)
            _sync(device)
            start, calls = time.perf_counter(), 0
            while calls < 3 or time.perf_counter() - start < 1.0:
                run(x)
                calls += 1
            _sync(device)
            rows.append({"path": name, "batch": batch, "images_per_s": batch * calls / (time.perf_counter() - start)})
            print(f"  {name:<32} batch {batch:>3}: {rows[-1]['images_per_s']:.1f} images/s", flush=True)
    return rows


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _logged_steps(run_dir: Path) -> list[int]:
    log = run_dir / "log.jsonl"
    lines = log.read_text().splitlines() if log.is_file() else []
    return [json.loads(line)["step"] for line in lines if line.strip() and "step" in json.loads(line)]


def report(work: Path, dry_run: bool) -> dict[str, Any]:
    """One record of everything the check's steps left in ``work``."""
    steps = [json.loads(line) for line in (work / "steps.jsonl").read_text().splitlines() if line.strip()]
    for step in steps:
        log = work / f"{step['name']}.log"
        step["log_tail"] = log.read_text(errors="replace")[-1500:] if log.is_file() else ""
    cuda = torch.cuda.is_available()
    out: dict[str, Any] = {
        "dry_run": dry_run,
        "device": torch.cuda.get_device_name(0) if cuda else "cpu",
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "ok": all(s["rc"] == 0 for s in steps),
        "steps": steps,
    }
    train = _read_json(work / "train_step.json")
    if train:
        out["train_step"] = [
            {"row": r["row"], "pairs_per_s": r["pairs_per_s"], "step_s": r["step_s"], "peak_gib": r["peak_gib"],
             "flops": r["flops"], "mfu_h100_bf16": r["flops"] / r["step_s"] / H100_BF16_DENSE if r["flops"] else None}
            for r in train["results"]
        ]  # fmt: skip
    # The smoke trains, checkpoints, then resumes to more steps: the second run's steps go on from the first's.
    first, both = _logged_steps(work / "first"), _logged_steps(work / "run")
    later = both[len(first) :] if both[: len(first)] == first else both
    out["torchrun"] = {
        "first_run_steps": first,
        "resumed_run_steps": later,
        # None of the steps already done is trained again, and the run gets past the checkpoint.
        "resumed": bool(first and later and min(later) >= max(first) and max(later) > max(first)),
        "checkpoints": sorted(p.name for p in (work / "run").glob("checkpoint-*.pth")),
    }
    loader = _read_json(work / "loader.json")
    if loader:
        out["loader"] = {k: loader[k] for k in ("need_pairs_s", "need_per_core", "rows")}
        best_step = max((r["pairs_per_s"] for r in out.get("train_step", [])), default=None)
        fed = max(r["pairs_s"] for r in loader["rows"])
        out["loader"]["pairs_s_over_step_pairs_s"] = fed / best_step if best_step else None
    out["inference"] = _read_json(work / "inference.json")
    return out


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description="benchmarks/gpu_check.sh's inference step and report.")
    sub = p.add_subparsers(dest="command", required=True)
    inf = sub.add_parser("inference", help="images/s of the encoder's torch paths")
    inf.add_argument("--device", default="cuda")
    inf.add_argument("--model", default="vit_s16_k400")
    inf.add_argument("--size", type=int, default=224)
    inf.add_argument("--batches", type=int, nargs="+", default=[1, 32])
    inf.add_argument("--no_compile", action="store_true")
    inf.add_argument("--json", type=Path, required=True)
    rep = sub.add_parser("report", help="the one JSON of results")
    rep.add_argument("work", type=Path)
    rep.add_argument("out", type=Path)
    rep.add_argument("--dry_run", action="store_true")
    rep.add_argument("--overwrite", action="store_true")
    args = p.parse_args(argv)
    if args.command == "inference":
        rows = inference(args.device, args.model, args.size, args.batches, not args.no_compile)
        atomic_write(args.json, json.dumps(rows, indent=1))
        return
    check_new_output(args.out, overwrite=args.overwrite)
    result = report(args.work, args.dry_run)
    atomic_write(args.out, json.dumps(result, indent=1))
    print(f"wrote {args.out}: {'all steps passed' if result['ok'] else 'some steps failed'} on {result['device']}")


if __name__ == "__main__":
    main()
