"""Encoder inference speed and accuracy on this CPU, per path, against eager fp32 in the same run.

Paths (benchmarks/inference_paths.py): eager fp32, bf16 autocast, bf16 weights (the model cast
to bfloat16), bf16 weights + torch.compile (inductor, freezing), ONNX Runtime fp32 and int8
(dynamic quantisation). For each path and batch size: images/s, the ratio to eager fp32, ms per
batch (at batch 1: the latency per frame) and the setup time (export, quantisation, compile).
Accuracy per path: the lowest [CLS] cosine to eager fp32 over real frames and the change of J&F
on generated label-propagation videos. Beside them, the physical limit: this machine's measured
matmul FLOP/s over the model's FLOPs per image.

    python benchmarks/inference.py            # ViT-S/16 at 224, batch 1 and 32 (about 15 minutes)
    python benchmarks/inference.py --quick    # fewer iterations, batch 1 and 8 (a smoke run)
    python benchmarks/inference.py --json out/bench_inference.json

Speed does not depend on the weights: the architecture is built with random weights, so the
benchmark runs offline; accuracy is measured on it and on vit_t16_metaworld with its weights. Run
it on an idle machine; numbers on a shared CPU are noisy (the load average is printed).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import rsp_zoo

sys.path.insert(0, str(Path(__file__).resolve().parent))
from inference_paths import (  # noqa: E402 (a sibling script, found through the path set above)
    COMPILED,
    ENGINE_PATHS,
    PATH_NAMES,
    build_path,
    jf_mean,
    make_sequences,
    min_cls_cosine,
    real_frames,
)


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


def cpu_name() -> str:
    """The CPU's model name and the class that decides the inference path (bf16 units or not)."""
    from rsp_zoo import runtime

    model = platform.processor() or platform.machine()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    kind = "AMX/AVX512-BF16" if runtime.cpu_has_native_bf16() else "no bf16 units (AVX2)"
    return f"{model}, {os.cpu_count()} cores, {kind}"


def measure_speed(
    model: torch.nn.Module, names: list[str], batch_sizes: list[int], size: int, timing: dict[str, float]
) -> list[dict]:
    """images/s, ms per batch, setup seconds (export, quantisation, compile: the first call) per path and batch."""
    results = []
    for batch in batch_sizes:
        x = torch.randn(batch, 3, size, size)
        base = None
        for name in names:
            start = time.perf_counter()
            try:
                run = build_path(name, model)
                run(x)
            except Exception as err:  # inductor needs a C++ compiler, ORT may be missing: "unavailable"
                results.append({"path": name, "batch": batch, "note": f"unavailable ({type(err).__name__}: {err})"})
                continue
            setup = time.perf_counter() - start
            rate = time_path(run, x, int(timing["iters"]), int(timing["warmup"]), timing["max_seconds"])
            base = rate if base is None else base
            row = {"path": name, "batch": batch, "images_per_s": rate, "ratio": rate / base}
            results.append({**row, "ms_per_batch": 1e3 * batch / rate, "setup_s": setup})
            print(f"  {name:30s} batch {batch:3d}: {rate:7.1f} img/s, {rate / base:5.2f}x", flush=True)
    return results


def measure_accuracy(model: torch.nn.Module, names: list[str], frames: int, sequences: int) -> dict[str, dict]:
    """Per path: lowest [CLS] cosine to eager fp32 on real frames; J&F (points) and its change on generated videos."""
    size = tuple(model.pretrained_cfg["input_size"][1:])
    patch = model.patch_embed.patch_size[0]
    x = real_frames(frames, size, model)  # type: ignore[arg-type]
    reference = build_path("eager fp32", model)
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="rsp_bench_seq_") as root:
        data = make_sequences(Path(root), sequences, num_frames=8)
        for name in names:
            run = build_path(name, model)
            entry = out[name] = {"min_cosine": min_cls_cosine(reference, run, x)}
            entry["jf"] = jf_mean(run, patch, Path(data), short_side=224)
            print(f"  {name:30s} [CLS] cosine {entry['min_cosine']:.5f}, J&F {entry['jf']:.2f}", flush=True)
    base = out["eager fp32"]["jf"]
    for entry in out.values():
        if "jf" in entry:
            entry["jf_change"] = entry["jf"] - base
    return out


def default_path() -> str:
    """The path rsp_zoo.engine picks on this CPU, by its benchmark name."""
    from rsp_zoo.engine import fastest_engine

    picked = fastest_engine(torch.device("cpu"))
    return next(name for name, engine in ENGINE_PATHS.items() if engine == picked)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="vit_s16_k400", help="a registry name (default ViT-S/16, random init)")
    parser.add_argument("--img-size", type=int, default=224)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=None, help="default 1 32 (--quick: 1 8)")
    parser.add_argument("--iters", type=int, default=None, help="timed calls per path (default 5; --quick: 2)")
    parser.add_argument("--max-seconds", type=float, default=None, help="timing budget per path (default 30; quick 8)")
    parser.add_argument("--quick", action="store_true", help="a short smoke run")
    parser.add_argument("--skip-compile", action="store_true", help="leave out torch.compile (its compile is slow)")
    parser.add_argument(
        "--accuracy-models",
        nargs="*",
        default=None,
        help="registry names for the accuracy check (default: the random-init --model and vit_t16_metaworld "
        "with its weights; --quick: vit_t16_metaworld); none to skip",
    )
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--json", help="also write the results to this JSON file")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    batch_sizes = args.batch_sizes or ([1, 8] if args.quick else [1, 32])
    timing = {
        "iters": args.iters or (2 if args.quick else 5),
        "warmup": 1 if args.quick else 3,
        "max_seconds": args.max_seconds or (8.0 if args.quick else 30.0),
    }
    names = [n for n in PATH_NAMES if not (args.skip_compile and n == COMPILED)]
    accuracy_models = args.accuracy_models
    if accuracy_models is None:
        accuracy_models = ["vit_t16_metaworld"] if args.quick else [args.model, "vit_t16_metaworld"]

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
    cpu = cpu_name()
    threads = torch.get_num_threads()
    print(f"{args.model} (random init) at {args.img_size}: {flops / 1e9:.2f} GFLOP/image; threads {threads}")
    print(f"CPU: {cpu}; load average {os.getloadavg()[0]:.2f}; default path here: {default_path()}")
    for kind, rate in ceiling.items():
        if rate is not None:
            print(f"matmul {kind}: {rate / 1e9:.0f} GFLOP/s -> ceiling {rate / flops:.1f} images/s")
    results = measure_speed(model, names, batch_sizes, args.img_size, timing)
    accuracy = {}
    for name in accuracy_models:
        print(f"accuracy of {name}:", flush=True)
        torch.manual_seed(0)
        acc_model = rsp_zoo.load(name, pretrained=name != args.model)
        frames, sequences = (8, 2) if args.quick else (32, 4)
        accuracy[f"{name} ({'random init' if name == args.model else 'weights'})"] = measure_accuracy(
            acc_model, names, frames, sequences
        )
    load = os.getloadavg()
    print_tables(results, accuracy, cpu)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "model": args.model,
            "img_size": args.img_size,
            "cpu": cpu,
            "default_path": default_path(),
            "load_average": load,
            "flops_per_image": flops,
            "matmul_flops_per_s": ceiling,
            "threads": torch.get_num_threads(),
            "results": results,
            "accuracy": accuracy,
        }
        Path(args.json).write_text(json.dumps(payload, indent=1) + "\n")
        print(f"wrote {args.json}")


def print_tables(results: list[dict], accuracy: dict[str, dict], cpu: str) -> None:
    print(f"\nspeed on {cpu}")
    print(f"{'path':30s} {'batch':>5s} {'img/s':>8s} {'x fp32':>7s} {'ms/batch':>9s} {'setup s':>8s}")
    for row in results:
        if "note" in row:
            print(f"{row['path']:30s} {row['batch']:5d}  {row['note']}")
            continue
        print(
            f"{row['path']:30s} {row['batch']:5d} {row['images_per_s']:8.1f} {row['ratio']:7.2f} "
            f"{row['ms_per_batch']:9.1f} {row['setup_s']:8.1f}"
        )
    for model, paths in accuracy.items():
        print(f"\naccuracy against eager fp32, {model}")
        print(f"{'path':30s} {'min [CLS] cos':>13s} {'J&F':>7s} {'change':>7s}")
        for name, entry in paths.items():
            print(f"{name:30s} {entry['min_cosine']:13.5f} {entry['jf']:7.2f} {entry['jf_change']:+7.2f}")


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
