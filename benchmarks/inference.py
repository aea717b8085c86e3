"""Encoder inference speed on this machine: eager fp32, bf16 autocast, torch.compile, ONNX Runtime.

For each path and batch size: images/s, the ratio to eager fp32, and the accuracy against eager
fp32 ([CLS] max abs difference and minimum cosine). Beside them, the physical limit: this
machine's measured matmul FLOP/s (fp32 and bf16) over the model's FLOPs per image.

    python benchmarks/inference.py            # ViT-S/16 at 224, batch 1 and 32
    python benchmarks/inference.py --quick    # fewer iterations, batch 1 and 8 (a smoke run)
    python benchmarks/inference.py --json out/bench_inference.json

The weights do not change the speed: the registry architecture is built with random weights,
so the benchmark runs offline. Run it on an idle machine; numbers on a shared CPU are noisy.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import rsp_zoo
from rsp_zoo.onnx_export import export_onnx


def matmul_flops_per_s(dtype: torch.dtype, size: int, seconds: float) -> float:
    """Sustained FLOP/s of a square matmul in ``dtype`` (the ceiling a ViT's GEMMs can reach)."""
    a, b = torch.randn(size, size, dtype=dtype), torch.randn(size, size, dtype=dtype)
    a @ b  # warm-up (allocations, kernel selection)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
    return 2 * size**3 * count / (time.perf_counter() - start)


def onnxruntime_matmul_flops_per_s(size: int, seconds: float) -> float | None:
    """The same square fp32 matmul in ONNX Runtime (its own GEMM kernels); None without onnxruntime."""
    try:
        import onnxruntime as ort
        from onnx import TensorProto, helper
    except ImportError:
        return None
    spec = [helper.make_tensor_value_info(n, TensorProto.FLOAT, [size, size]) for n in ("a", "b", "c")]
    graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "gemm", spec[:2], spec[2:])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = min(model.ir_version, 9)  # readable by older onnxruntime releases too
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    feeds = {"a": np.random.randn(size, size).astype(np.float32), "b": np.random.randn(size, size).astype(np.float32)}
    session.run(None, feeds)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        session.run(None, feeds)
        count += 1
    return 2 * size**3 * count / (time.perf_counter() - start)


def flops_per_image(model: torch.nn.Module, size: int) -> float:
    """FLOPs of one forward pass at ``size`` (2 per multiply-add, as counted by torch)."""
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model.forward_features(torch.randn(1, 3, size, size))
    return float(counter.get_total_flops())


def time_path(
    run: Callable[[torch.Tensor], torch.Tensor], x: torch.Tensor, iters: int, warmup: int, max_seconds: float
) -> float:
    """Images per second of ``run`` on batch ``x``: the median of up to ``iters`` timed calls.

    Timing stops early (after at least one call) once ``max_seconds`` have been spent, so a slow
    path (bf16 emulated on a CPU without bf16 units) does not hold the run for minutes.
    """
    for _ in range(warmup):
        run(x)
    times: list[float] = []
    while len(times) < iters and (not times or sum(times) < max_seconds):
        start = time.perf_counter()
        run(x)
        times.append(time.perf_counter() - start)
    return x.shape[0] / float(np.median(times))


def build_paths(model: torch.nn.Module, size: int, skip_compile: bool) -> dict[str, Callable | str]:
    """name -> callable(batch) -> [CLS] (B, D) float32, or a string saying why the path is unavailable."""

    def eager(x: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode():
            return model.forward_features(x)[:, 0]

    def bf16(x: torch.Tensor) -> torch.Tensor:
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16):
            return model.forward_features(x)[:, 0].float()

    paths: dict[str, Callable | str] = {"eager fp32": eager, "bf16 autocast": bf16}
    if skip_compile:
        paths["torch.compile"] = "skipped (--skip-compile)"
    else:
        try:
            compiled = torch.compile(model.forward_features)
            with torch.inference_mode():
                compiled(torch.randn(1, 3, size, size))  # compile now, so a failure shows here
            paths["torch.compile"] = lambda x: _no_grad(compiled, x)[:, 0]
        except Exception as err:  # inductor needs a C++ compiler; any failure means "not available"
            paths["torch.compile"] = f"unavailable ({type(err).__name__}: {str(err).splitlines()[0][:80]})"
    try:
        import onnxruntime as ort

        folder = Path(tempfile.mkdtemp(prefix="rsp_bench_"))
        report = export_onnx(model, folder / "encoder.onnx", img_size=size, verify=False)
        session = ort.InferenceSession(str(report.path), providers=["CPUExecutionProvider"])
        paths["onnxruntime fp32"] = lambda x: torch.from_numpy(session.run(["cls"], {"images": x.numpy()})[0])
    except Exception as err:  # missing onnxruntime, export failure
        paths["onnxruntime fp32"] = f"unavailable ({type(err).__name__}: {err})"
    return paths


def _no_grad(fn: Callable, x: torch.Tensor) -> torch.Tensor:
    with torch.inference_mode():
        return fn(x)


def accuracy(reference: torch.Tensor, got: torch.Tensor) -> dict[str, float]:
    """[CLS] max abs difference and minimum cosine similarity against the fp32 reference."""
    cosine = torch.nn.functional.cosine_similarity(reference.float(), got.float(), dim=1)
    return {"max_abs_diff": float((reference - got).abs().max()), "min_cosine": float(cosine.min())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="vit_s16_k400", help="a registry name (default ViT-S/16)")
    parser.add_argument("--img-size", type=int, default=224)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=None, help="default 1 32 (--quick: 1 8)")
    parser.add_argument("--iters", type=int, default=None, help="timed calls per path (default 5; --quick: 2)")
    parser.add_argument("--max-seconds", type=float, default=None, help="timing budget per path (default 30; quick 8)")
    parser.add_argument("--quick", action="store_true", help="a short smoke run")
    parser.add_argument("--skip-compile", action="store_true", help="leave out torch.compile (its compile is slow)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--json", help="also write the results to this JSON file")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    batch_sizes = args.batch_sizes or ([1, 8] if args.quick else [1, 32])
    iters = args.iters or (2 if args.quick else 5)
    warmup = 1 if args.quick else 2
    max_seconds = args.max_seconds or (8.0 if args.quick else 30.0)

    torch.manual_seed(0)
    model = rsp_zoo.load(args.model, pretrained=False)
    flops = flops_per_image(model, args.img_size)
    gemm = 1024 if args.quick else 2048
    seconds = 0.5 if args.quick else 2.0
    ceiling = {
        "fp32 torch": matmul_flops_per_s(torch.float32, gemm, seconds),
        "bf16 torch": matmul_flops_per_s(torch.bfloat16, gemm, seconds),
        "fp32 onnxruntime": onnxruntime_matmul_flops_per_s(gemm, seconds),
    }
    print(f"{args.model} at {args.img_size}: {flops / 1e9:.2f} GFLOP/image; torch threads {torch.get_num_threads()}")
    print(f"CPU: {platform.processor() or platform.machine()}, capability {torch.backends.cpu.get_cpu_capability()}")
    for kind, rate in ceiling.items():
        if rate is not None:
            print(f"matmul {kind}: {rate / 1e9:.0f} GFLOP/s -> ceiling {rate / flops:.1f} images/s")

    paths = build_paths(model, args.img_size, args.skip_compile)
    results = []
    for batch in batch_sizes:
        x = torch.randn(batch, 3, args.img_size, args.img_size)
        reference = None
        base = None
        for name, run in paths.items():
            if isinstance(run, str):
                results.append({"path": name, "batch": batch, "note": run})
                continue
            rate = time_path(run, x, iters, warmup, max_seconds)
            out = run(x)
            reference = out if reference is None else reference
            base = rate if base is None else base
            results.append(
                {"path": name, "batch": batch, "images_per_s": rate, "ratio": rate / base, **accuracy(reference, out)}
            )

    print(f"\n{'path':18s} {'batch':>5s} {'img/s':>8s} {'x fp32':>7s} {'max|diff|':>10s} {'min cos':>8s}")
    for row in results:
        if "note" in row:
            print(f"{row['path']:18s} {row['batch']:5d}  {row['note']}")
            continue
        print(
            f"{row['path']:18s} {row['batch']:5d} {row['images_per_s']:8.1f} {row['ratio']:7.2f} "
            f"{row['max_abs_diff']:10.2e} {row['min_cosine']:8.5f}"
        )
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "model": args.model,
            "img_size": args.img_size,
            "flops_per_image": flops,
            "matmul_flops_per_s": ceiling,
            "threads": torch.get_num_threads(),
            "results": results,
        }
        Path(args.json).write_text(json.dumps(payload, indent=1) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
