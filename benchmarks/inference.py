"""Encoder inference speed and accuracy on this CPU, per path, against eager fp32 in the same run.

Paths (benchmarks/inference_paths.py): eager fp32 (and with channels-last, or the explicit
softmax instead of SDPA), fp32 torch.compile (inductor, freezing), ONNX Runtime fp32 (the
engine's settings: all graph rewrites, idle threads sleep; basic rewrites only; spinning
threads), OpenVINO fp32, ONNX Runtime int8 (dynamic, and static QDQ calibrated on real
frames), bf16 autocast / weights / compiled (only on CPUs with bf16 units unless --bf16),
and the engine's calibrated choice (``rsp_zoo.runtime._calibrate``, measured afresh, on real frames)
under precision "auto" (on a CPU without bf16 units: the task gate) and "exact". For each path
and batch size: images/s (the median of rounds in which every path runs once, interleaved),
the ratio to eager fp32, ms per batch (at batch 1: the latency per frame), the setup time
(export, quantisation, compile, calibration) and the matmul limit: this machine's measured
matmul FLOP/s (fp32, or bf16 for the bf16 paths) over the model's FLOPs per image. Accuracy per
path: the lowest [CLS] cosine to eager fp32 over real frames and the change of J&F on generated
label-propagation videos.

    python benchmarks/inference.py            # ViT-S/16 at 224, batch 1 and 32 (about 30 minutes on 2 cores)
    python benchmarks/inference.py --quick    # fewer iterations, batch 1 and 8 (a smoke run)
    python benchmarks/inference.py --paths "eager fp32" "openvino fp32" "engine auto (calibrated)"
    python benchmarks/inference.py --json out/bench_inference.json

Speed does not depend on the weights: the architecture is built with random weights, so the
benchmark runs offline; accuracy is measured on it and on vit_t16_metaworld with its weights. Run
it on an idle machine; numbers on a shared CPU are noisy (the load average is printed).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import os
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
    AUTO_PATH,
    BF16_PATHS,
    COMPILED_PATHS,
    EXACT_PATH,
    PATH_NAMES,
    build_path,
    jf_mean,
    make_sequences,
    min_cls_cosine,
    real_frames,
)

from rsp_zoo.runtime import _precision as runtime  # noqa: E402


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


def cpu_name() -> str:
    """The CPU's model name and the class that decides the unmeasured inference path (bf16 units or not)."""
    kind = "AMX/AVX512-BF16" if runtime.cpu_has_native_bf16() else "no bf16 units (AVX2)"
    return f"{runtime.cpu_model()}, {os.cpu_count()} cores, {kind}"


def measure_speed(
    names: list[str],
    batch_sizes: list[int],
    frames: torch.Tensor,
    timing: dict[str, float],
    build: Callable[[str], Callable],
) -> list[dict]:
    """images/s, ms per batch, setup seconds (export, quantisation, compile: the first call) per path and batch.

    ``frames``: real frames, as many as the largest batch (the calibrated path gates on them as on a
    job's first batch; the speed does not depend on them).

    Every path of a batch is built first; then each round times one call of every path in turn, so
    a burst of load on a shared CPU hits all paths alike. A path leaves the rounds once it has
    used ``max_seconds`` (after at least one timed call): emulated bf16 must not hold the run.
    """
    results = []
    for batch in batch_sizes:
        x = frames[:batch]
        built, setup, times = {}, {}, {}
        for name in names:
            start = time.perf_counter()
            try:
                run = build(name)
                run(x)
                for _ in range(int(timing["warmup"])):
                    run(x)
            except Exception as err:  # inductor needs a C++ compiler, a runtime may be missing: "unavailable"
                results.append({"path": name, "batch": batch, "note": f"unavailable ({type(err).__name__}: {err})"})
                continue
            built[name], setup[name], times[name] = run, time.perf_counter() - start, []
            print(f"  built {name:34s} batch {batch:3d} in {setup[name]:.1f} s", flush=True)
        for _ in range(int(timing["iters"])):
            for name, run in built.items():
                if times[name] and sum(times[name]) > timing["max_seconds"]:
                    continue
                start = time.perf_counter()
                run(x)
                times[name].append(time.perf_counter() - start)
        base = batch / float(np.median(times["eager fp32"]))
        for name in built:
            rate = batch / float(np.median(times[name]))
            row = {"path": name, "batch": batch, "images_per_s": rate, "ratio": rate / base, "calls": len(times[name])}
            row.update(ms_per_batch=1e3 * batch / rate, setup_s=setup[name])
            if name in (AUTO_PATH, EXACT_PATH):
                row["chosen"] = built[name].label
            results.append(row)
            print(f"  {name:34s} batch {batch:3d}: {rate:7.2f} img/s, {rate / base:5.2f}x", flush=True)
    return results


def add_limits(results: list[dict], ceiling: dict[str, float | None], flops: float) -> None:
    """Each row's matmul limit in images/s: fp32 matmul FLOP/s (bf16 for the bf16 paths) over FLOPs per image."""
    for row in results:
        bf16 = row["path"] in BF16_PATHS or "bf16" in row.get("chosen", "")
        kind = "bf16 torch" if bf16 else "fp32 torch"
        row["limit_kind"], row["limit_images_per_s"] = kind, ceiling[kind] / flops  # type: ignore[operator]


def measure_accuracy(
    model: torch.nn.Module, names: list[str], frames: int, sequences: int, build: Callable[..., Callable]
) -> dict[str, dict]:
    """Per path: lowest [CLS] cosine to eager fp32 on real frames; J&F (points) and its change on generated videos."""
    size = tuple(model.pretrained_cfg["input_size"][1:])
    patch = model.patch_embed.patch_size[0]
    x = real_frames(frames, size, model)  # type: ignore[arg-type]
    reference = build("eager fp32", model)
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory(prefix="rsp_bench_seq_") as root:
        data = make_sequences(Path(root), sequences, num_frames=8)
        for name in names:
            run = build(name, model)
            entry = out[name] = {"min_cosine": min_cls_cosine(reference, run, x)}
            entry["jf"] = jf_mean(run, patch, Path(data), short_side=224)
            print(f"  {name:30s} [CLS] cosine {entry['min_cosine']:.5f}, J&F {entry['jf']:.2f}", flush=True)
    base = out["eager fp32"]["jf"]
    for entry in out.values():
        if "jf" in entry:
            entry["jf_change"] = entry["jf"] - base
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="vit_s16_k400", help="a registry name (default ViT-S/16, random init)")
    parser.add_argument("--img-size", type=int, default=224)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=None, help="default 1 32 (--quick: 1 8)")
    parser.add_argument("--iters", type=int, default=None, help="timed calls per path (default 5; --quick: 2)")
    parser.add_argument("--max-seconds", type=float, default=None, help="timing budget per path (default 30; quick 8)")
    parser.add_argument("--quick", action="store_true", help="a short smoke run")
    parser.add_argument("--skip-compile", action="store_true", help="leave out torch.compile (its compile is slow)")
    parser.add_argument("--bf16", action="store_true", help="time the bf16 paths on a CPU without bf16 units too")
    parser.add_argument("--paths", nargs="+", choices=PATH_NAMES, default=None, help="only these paths (+ eager)")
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
    names = [n for n in (args.paths or PATH_NAMES) if not (args.skip_compile and n in COMPILED_PATHS)]
    if not (args.bf16 or args.paths or runtime.cpu_has_native_bf16()):  # emulated bf16: minutes, never picked
        names = [n for n in names if n not in BF16_PATHS]
    names = ["eager fp32", *(n for n in names if n != "eager fp32")]
    cache = Path(tempfile.mkdtemp(prefix="rsp_bench_calibration_"))  # the calibrated path measures afresh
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
    print(f"CPU: {cpu}; load average {os.getloadavg()[0]:.2f}; paths: {', '.join(names)}")
    for kind, rate in ceiling.items():
        if rate is not None:
            print(f"matmul {kind}: {rate / 1e9:.0f} GFLOP/s -> ceiling {rate / flops:.1f} images/s")
    frames = real_frames(max(batch_sizes), (args.img_size, args.img_size), model)
    results = measure_speed(names, batch_sizes, frames, timing, lambda name: build_path(name, model, cache))
    add_limits(results, ceiling, flops)
    accuracy = {}
    for name in accuracy_models:
        print(f"accuracy of {name}:", flush=True)
        torch.manual_seed(0)
        acc_model = rsp_zoo.load(name, pretrained=name != args.model)
        frames, sequences = (8, 2) if args.quick else (32, 4)
        accuracy[f"{name} ({'random init' if name == args.model else 'weights'})"] = measure_accuracy(
            acc_model, names, frames, sequences, functools.partial(build_path, cache_dir=cache)
        )
    load = os.getloadavg()
    print_tables(results, accuracy, cpu)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "model": args.model,
            "img_size": args.img_size,
            "cpu": cpu,
            "default_path": AUTO_PATH,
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
    header = f"{'path':34s} {'batch':>5s} {'img/s':>8s} {'x fp32':>7s} {'ms/batch':>9s} {'setup s':>8s}"
    print(f"{header} {'limit img/s':>12s} {'of limit':>8s}  chosen")
    for row in results:
        if "note" in row:
            print(f"{row['path']:34s} {row['batch']:5d}  {row['note']}")
            continue
        limit = row["limit_images_per_s"]
        print(
            f"{row['path']:34s} {row['batch']:5d} {row['images_per_s']:8.2f} {row['ratio']:7.2f} "
            f"{row['ms_per_batch']:9.1f} {row['setup_s']:8.1f} {limit:12.2f} {row['images_per_s'] / limit:8.0%}"
            f"  {row.get('chosen', '')}"
        )
    for model, paths in accuracy.items():
        print(f"\naccuracy against eager fp32, {model}")
        print(f"{'path':34s} {'min [CLS] cos':>13s} {'J&F':>7s} {'change':>7s}")
        for name, entry in paths.items():
            print(f"{name:34s} {entry['min_cosine']:13.6f} {entry['jf']:7.2f} {entry['jf_change']:+7.2f}")


if __name__ == "__main__":
    with contextlib.suppress(KeyboardInterrupt):
        main()
