"""Training-step speed and peak memory of the RSP trainer, each row beside the release-style baseline.

A step is forward + backward + AdamW on ``--batch`` frame pairs (synthetic inputs: the data
loader is not timed). Rows, all measured in this run, each in a fresh process (so peak memory
is the row's own):

* ``release``: the trainer configured the way the authors' release computes a step: two
  encoder calls for x_t and the noisy x_t+k, the prior sample decoded every step, unfused
  attention, fp32, torch's default AdamW and glibc's default memory handling.
* ``ours fp32``: as the trainer runs: one batched encoder call, fused SDPA attention, the prior
  decoded only on logging steps (1 in ``--log_every``), fused AdamW (``training.model.adamw``) and,
  on a CPU, glibc keeping freed memory for reuse (``training.memory.reuse_freed_memory``); fp32.
* ``ours fp32 compiled blocks``: ``ours fp32`` with each encoder and decoder block compiled by
  inductor (``block.compile()``); the first, untimed step compiles.
* ``ours bf16``: the same under bf16 autocast, as the trainer runs it: on a CPU with the explicit
  softmax attention, since PyTorch's CPU flash-attention backward is slow in bf16.
* ``ours bf16 compiled blocks``: ``ours bf16`` with the blocks compiled (``benchmarks/gpu_check.sh``'s row).
* ``ours bf16 no fused`` / ``ours bf16 no reuse``: without one of the two levers each.
* ``ours bf16 sdpa``: the trainer's bf16 step of two rounds before: SDPA's kernel, neither lever.
* ``authors fp32`` / ``authors bf16`` (only with ``--authors_repo``): the authors' own ``models_rsp.RSP``
  from a checkout of github.com/huiwon-jang/RSP (with the timm 0.3.2 it vendors), its step as their
  ``engine_pretrain_repsamp.py`` runs it, in fp32 and under bf16 autocast. Its weights are its own
  random init, so its losses are not compared.

    python benchmarks/train_step.py              # rsp_vit_small_patch16, 224 px, batch 8, 5 timed steps
    python benchmarks/train_step.py --quick      # 2 timed steps (a smoke run on a shared CPU)
    python benchmarks/train_step.py --device cuda
    python benchmarks/train_step.py --steps 20   # a longer loss curve for the bf16 check
    python benchmarks/train_step.py --authors_repo ~/src/RSP   # + the authors' code, fp32 and bf16
    python benchmarks/train_step.py --profile "ours fp32"      # where one step's time goes (top ops)

Beside each row: the step's FLOPs (counted by torch on the first, untimed step) and the matmul
limit, the seconds those FLOPs take at this machine's measured square-matmul rate (fp32, or bf16
for the bf16 rows).

It prints the CPU's ISA (AVX2 / AVX-512 / AVX512-BF16 / AMX): bf16 is only fast where the
CPU has native bf16 matmul (AMX or AVX512-BF16); on AVX2 alone it is emulated and far slower,
so there the bf16 row runs only when asked for (``--rows release "ours bf16"``).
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
from torch.autograd.profiler import record_function
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry, sdpa_backward_flop_count, sdpa_flop_count

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from training.config import model_config  # noqa: E402
from training.memory import reuse_freed_memory  # noqa: E402
from training.model import RSP, CrossSelfBlock, Draws, adamw, fused_attention_pays  # noqa: E402
from training.precision import autocast  # noqa: E402

ROWS = {
    "release": {
        "fused_attn": False,
        "batched_encoder": False,
        "prior_every_step": True,
        "precision": "fp32",
        "reuse_memory": False,
        "fused_adamw": False,
    },
    # As the trainer runs: batched encoder, glibc reuse of freed memory, fused AdamW.
    "ours fp32": {"precision": "fp32"},
    # The trainer's bf16 step: on a CPU its attention is the explicit softmax (training.model.fused_attention_pays).
    "ours bf16": {"precision": "bf16"},
    # fp32 with the explicit softmax instead of SDPA's kernel (the lever the bf16 step uses).
    "ours fp32 explicit attention": {"precision": "fp32", "explicit_attention": True},
    # fp32 with every encoder and decoder block compiled by inductor (regional compilation): fused elementwise ops.
    "ours fp32 compiled blocks": {"precision": "fp32", "compile_blocks": True},
    # The GPU check's row: bf16 autocast, fused attention where it pays (on a GPU), compiled blocks.
    "ours bf16 compiled blocks": {"precision": "bf16", "compile_blocks": True},
    # The same without one lever each, and the trainer's bf16 step of two rounds before (SDPA, neither lever).
    "ours bf16 no fused": {"precision": "bf16", "fused_adamw": False},
    "ours bf16 no reuse": {"precision": "bf16", "reuse_memory": False},
    "ours bf16 sdpa": {"precision": "bf16", "force_sdpa": True, "fused_adamw": False, "reuse_memory": False},
    # The authors' models_rsp.RSP (needs --authors_repo).
    "authors fp32": {"authors": True, "precision": "fp32"},
    "authors bf16": {"authors": True, "precision": "bf16"},
}
# What a row of ours does unless it says otherwise.
OURS = {
    "fused_attn": True,
    "batched_encoder": True,
    "prior_every_step": False,
    "reuse_memory": True,
    "fused_adamw": True,
}
# Our model names -> the authors' constructors of the same encoder (their decoder: 512 wide, 8 deep).
AUTHORS_MODELS = {
    "rsp_vit_small_patch16": "rsp_vit_small_patch16_dec512d8b",
    "rsp_vit_base_patch16": "rsp_vit_base_patch16_dec512d8b",
    "rsp_vit_large_patch16": "rsp_vit_large_patch16_dec512d8b",
}


def cpu_isa() -> dict[str, object]:
    """What the matmul kernels can use on this CPU (oneDNN picks AMX / AVX512-BF16 for bf16 when present)."""
    lines = _cpuinfo_lines()
    flags = set(next((ln.split(":", 1)[1].split() for ln in lines if ln.startswith("flags")), []))
    cpu = getattr(torch._C, "_cpu", None)
    model = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")), "?")
    return {
        "cpu": model or platform.processor(),
        "cores": os.cpu_count(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "avx2": "avx2" in flags,
        "avx512f": "avx512f" in flags,
        "avx512_bf16": "avx512_bf16" in flags,
        "amx_bf16": "amx_bf16" in flags,
        "amx_tile_usable": bool(cpu._is_amx_tile_supported())
        if cpu and hasattr(cpu, "_is_amx_tile_supported")
        else None,
        "mkldnn": torch.backends.mkldnn.is_available(),
        "threads": torch.get_num_threads(),
    }


def _cpuinfo_lines() -> list[str]:
    try:
        return Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return []


class FlopCount(TorchDispatchMode):
    """FLOPs of every op torch counts (matmuls, convolutions, attention), forward and backward.

    torch's FlopCounterMode also tracks modules, which fails on the authors' model (a module called
    on tensors without a gradient function); this counts the same ops without the tracking, and
    SDPA's CPU kernels, which torch's table leaves out, with torch's own SDPA formulas.
    """

    def __init__(self) -> None:
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        packet = func._overloadpacket
        count = flop_registry.get(packet)
        if count is not None:
            self.total += count(*args, **kwargs, out_val=out)
        elif packet is torch.ops.aten._scaled_dot_product_flash_attention_for_cpu:
            self.total += sdpa_flop_count(*(t.shape for t in args[:3]))
        elif packet is torch.ops.aten._scaled_dot_product_flash_attention_for_cpu_backward:
            self.total += sdpa_backward_flop_count(*(t.shape for t in args[:4]))
        return out


def _time_steps(step, args: argparse.Namespace, device: torch.device) -> dict[str, object]:
    """Run ``step(i) -> loss`` ``args.warmup + args.steps`` times; time the last ``args.steps``.

    The first warm-up step also counts the step's FLOPs (forward and backward; the counter slows it).
    """
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    losses, times, flops = [], [], None
    for i in range(args.warmup + args.steps):
        start = time.perf_counter()
        if i == 0 and args.warmup:
            with FlopCount() as counter:
                losses.append(step(i))
            flops = float(counter.total)
        else:
            losses.append(step(i))
        if device.type == "cuda":
            torch.cuda.synchronize()
        if i >= args.warmup:
            times.append(time.perf_counter() - start)
    if device.type == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**30
    else:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB (Linux)
    mean = sum(times) / len(times)
    return {"pairs_per_s": args.batch / mean, "step_s": mean, "peak_gib": peak, "losses": losses, "flops": flops}


def _phased_step(forward, optimizer: torch.optim.Optimizer):
    """A step ``i -> loss`` of ``forward(i) -> loss``, backward and the optimizer, each a named profiler range."""

    def step(i: int) -> float:
        with record_function("step: forward"):
            loss = forward(i)
        with record_function("step: backward"):
            loss.backward()
        with record_function("step: optimizer"):
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
        return float(loss.detach())

    return step


def build_row(name: str, args: argparse.Namespace):  # a step function
    """The step of row ``name`` (ours or the authors'), built in this process."""
    return (build_authors_row if ROWS[name].get("authors") else build_our_row)(name, args)


def measure_row(name: str, args: argparse.Namespace) -> dict[str, object]:
    """Time ``args.steps`` training steps of row ``name`` (after ``args.warmup``), in this process."""
    return {"row": name, **_time_steps(build_row(name, args), args, torch.device(args.device))}


def build_our_row(name: str, args: argparse.Namespace):  # a step function
    """One of our rows: the trainer's model and optimizer as the row configures them."""
    row = {**OURS, **ROWS[name]}
    device = torch.device(args.device)
    if row["reuse_memory"] and device.type == "cpu":
        reuse_freed_memory()
    torch.manual_seed(0)
    # norm_pix_loss: the release's recipe (the authors' command sets it), which the recorded results measured.
    cfg = model_config(
        args.model,
        img_size=args.input_size,
        fused_attn=row["fused_attn"],
        batched_encoder=row["batched_encoder"],
        norm_pix_loss=True,
    )
    model = RSP(cfg).to(device).train()
    if row["fused_attn"] and not row.get("force_sdpa"):  # as the trainer decides
        model.set_fused_attention(fused_attention_pays(device, row["precision"]))
    if row.get("explicit_attention"):
        model.set_fused_attention(False)
    if row.get("compile_blocks"):  # the first (untimed) step compiles
        for block in [*model.encoder.blocks, *(m for m in model.modules() if isinstance(m, CrossSelfBlock))]:
            block.compile()
    opt = adamw(model, 1e-4, 0.05, fused=row["fused_adamw"])
    b, s = args.batch, cfg.img_size
    x_t, x_tk = torch.randn(b, 3, s, s, device=device), torch.randn(b, 3, s, s, device=device)
    draws = Draws(
        perturb_eps=torch.randn(b, 3, s, s, device=device),
        post_index=torch.randint(0, cfg.discrete, (b, cfg.stoch), device=device),
        prior_index=torch.randint(0, cfg.discrete, (b, cfg.stoch), device=device),
        mask_noise=torch.rand(b, cfg.num_patches, device=device),
    )

    def forward(i: int) -> torch.Tensor:
        with autocast(row["precision"], device):
            out = model(x_t, x_tk, draws)
            if row["prior_every_step"] or i % args.log_every == 0:
                model.decode_prior(out, draws.prior_index)
        return out.loss

    return _phased_step(forward, opt)


def build_authors_row(name: str, args: argparse.Namespace):  # a step function
    """The authors' ``models_rsp.RSP`` step (forward, backward, AdamW), imported from ``args.authors_repo``."""
    if args.model not in AUTHORS_MODELS:
        raise SystemExit(f"the authors' code has no {args.model}: use one of {sorted(AUTHORS_MODELS)}")
    # Their models_rsp imports the timm 0.3.2 they vendor (with their CrossAttention): drop the installed timm
    # that our imports loaded, so that `import timm` in their file finds theirs.
    for module in [m for m in sys.modules if m == "timm" or m.startswith("timm.")]:
        del sys.modules[module]
    sys.path.insert(0, str(Path(args.authors_repo).resolve()))
    import models_rsp  # type: ignore[import-not-found]

    precision = ROWS[name]["precision"]
    device = torch.device(args.device)
    torch.manual_seed(0)
    model = getattr(models_rsp, AUTHORS_MODELS[args.model])(img_size=args.input_size).to(device).train()
    opt = adamw(model, 1e-4, 0.05, fused=False)  # the authors' optimizer: torch's default AdamW
    s = args.input_size
    x_t, x_tk = torch.randn(args.batch, 3, s, s, device=device), torch.randn(args.batch, 3, s, s, device=device)

    def forward(_i: int) -> torch.Tensor:
        with autocast(precision, device):
            loss, _pred, _parts = model(x_t, x_tk, 0)
        return loss

    return _phased_step(forward, opt)


def profile_row(name: str, args: argparse.Namespace, top: int = 15) -> None:
    """One step of row ``name`` under the profiler, after ``args.warmup`` steps: time per phase and the top ops."""
    from torch.profiler import ProfilerActivity, profile

    step = build_row(name, args)
    for i in range(max(1, args.warmup)):
        step(i)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        start = time.perf_counter()
        step(args.warmup)
        wall = time.perf_counter() - start
    events = prof.key_averages()
    print(f"{name}: one step {wall:.2f} s under the profiler")
    for event in events:
        if event.key.startswith("step: "):
            seconds = event.cpu_time_total / 1e6
            print(f"  {event.key[6:]:<10} {seconds:7.2f} s ({seconds / wall:.0%})")
    print(events.table(sort_by="self_cpu_time_total", row_limit=top))


def add_limits(results: list[dict[str, object]], device: str) -> dict[str, float]:
    """Each row's matmul limit (``limit_s``): its FLOPs at the measured square-matmul rate of its precision."""
    from inference import matmul_flops_per_s  # a sibling script (this folder is on sys.path)

    if device != "cpu":
        return {}
    precisions = {str(ROWS[r["row"]]["precision"]) for r in results}
    matmul = {p: matmul_flops_per_s(torch.float32 if p == "fp32" else torch.bfloat16, 2048, 2.0) for p in precisions}
    for r in results:
        flops = r.get("flops")
        r["limit_s"] = flops / matmul[str(ROWS[r["row"]]["precision"])] if flops else None
    return matmul


def main(argv: list[str] | None = None) -> list[dict[str, object]]:
    p = argparse.ArgumentParser(description="RSP training-step benchmark (see the module docstring).")
    p.add_argument("--model", default="rsp_vit_small_patch16")
    p.add_argument("--input_size", type=int, default=224)
    p.add_argument("--batch", type=int, default=8, help="frame pairs per step")
    p.add_argument("--steps", type=int, default=5, help="timed steps per row")
    p.add_argument("--warmup", type=int, default=1, help="untimed steps per row")
    p.add_argument("--log_every", type=int, default=20, help="the trainer decodes the prior 1 step in this many")
    p.add_argument("--quick", action="store_true", help="2 timed steps per row")
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--rows", nargs="*", default=None, choices=list(ROWS), help="default: all (no bf16 on CPUs that emulate it)"
    )
    p.add_argument(
        "--authors_repo", default=None, help="a checkout of github.com/huiwon-jang/RSP: adds the authors' rows"
    )
    p.add_argument("--json", default=None, help="also write the results here")
    p.add_argument("--profile", default=None, choices=list(ROWS), help="profile one step of this row instead")
    p.add_argument("--_one_row", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.steps = 2
    if args.profile:
        if ROWS[args.profile].get("authors") and not args.authors_repo:
            raise SystemExit("profiling the authors' rows needs --authors_repo PATH")
        profile_row(args.profile, args)
        return []
    if args._one_row:  # child process: one row, JSON on stdout
        print(json.dumps(measure_row(args._one_row, args)))
        return []

    isa = cpu_isa()
    print("CPU:", json.dumps(isa))
    rows = args.rows or [r for r in ROWS if args.authors_repo or not ROWS[r].get("authors")]
    if args.authors_repo is None and any(ROWS[r].get("authors") for r in rows):
        raise SystemExit("the authors' rows need --authors_repo PATH (a checkout of github.com/huiwon-jang/RSP)")
    if args.device == "cpu" and not (isa["amx_bf16"] or isa["avx512_bf16"]):
        print("note: no AMX / AVX512-BF16 here: bf16 matmuls are emulated, far slower than fp32", end="")
        if args.rows is None:  # an emulated ViT-S bf16 step takes minutes: only on request
            rows = [r for r in rows if ROWS[r]["precision"] != "bf16"]
            print("; the bf16 row is left out (ask for it with --rows release 'ours bf16')", end="")
        print()
    results = []
    for name in rows:
        cmd = [sys.executable, __file__, "--_one_row", name, "--model", args.model, "--input_size",
               str(args.input_size), "--batch", str(args.batch), "--steps", str(args.steps), "--warmup",
               str(args.warmup), "--log_every", str(args.log_every), "--device", args.device,
               *(["--authors_repo", args.authors_repo] if args.authors_repo else [])]  # fmt: skip
        done = subprocess.run(cmd, capture_output=True, text=True, check=True)
        results.append(json.loads(done.stdout.strip().splitlines()[-1]))
        r = results[-1]  # shown at once: a slow later row (emulated bf16) must not hide the finished ones
        print(f"  measured {name}: {r['pairs_per_s']:.3f} pairs/s, peak {r['peak_gib']:.2f} GiB", flush=True)
    matmul = add_limits(results, args.device)
    base = next((r for r in results if r["row"] == "release"), None)
    authors = next((r for r in results if r["row"] == "authors fp32"), None)
    print(f"\n{args.model}, {args.input_size} px, batch {args.batch} pairs, {args.device}, {args.steps} timed steps")
    print("matmul limit: " + ", ".join(f"{k} {v / 1e9:.0f} GFLOP/s" for k, v in matmul.items()))
    head = f"{'row':<28} {'pairs/s':>9} {'step s':>8} {'peak GiB':>9} {'x release':>10} {'mem vs release':>15}"
    print(f"{head} {'GFLOP':>7} {'limit s':>8} {'of limit':>8}" + (f" {'x authors fp32':>15}" if authors else ""))
    for r in results:
        # Ratios to the release row only when it ran (else "-").
        speed = f"{r['pairs_per_s'] / base['pairs_per_s']:>9.2f}x" if base else f"{'-':>10}"
        mem = f"{r['peak_gib'] / base['peak_gib']:>14.2f}x" if base else f"{'-':>15}"
        vs_authors = f" {r['pairs_per_s'] / authors['pairs_per_s']:>14.2f}x" if authors else ""
        limit = r.get("limit_s") or float("nan")
        print(f"{r['row']:<28} {r['pairs_per_s']:>9.3f} {r['step_s']:>8.2f} {r['peak_gib']:>9.2f} {speed} "
              f"{mem} {(r['flops'] or float('nan')) / 1e9:>7.0f} {limit:>8.2f} {limit / r['step_s']:>8.0%}"
              f"{vs_authors}")  # fmt: skip
    # Same weights, inputs and draws in every row: the loss curves must agree (bf16 within rounding).
    print("loss per step (same weights, inputs and draws):")
    for r in results:
        values = " ".join(f"{v:.4f}" for v in r["losses"])
        if ROWS[r["row"]].get("authors") or base is None:  # other weights: nothing to compare
            print(f"  {r['row']:<18} {values}")
            continue
        worst = max(abs(a - b) / abs(b) for a, b in zip(r["losses"], base["losses"], strict=True))
        print(f"  {r['row']:<18} {values}   max rel. diff vs release {worst:.1e}")
    if args.json:
        Path(args.json).write_text(json.dumps({"isa": isa, "matmul_flops_per_s": matmul, "results": results}, indent=1))
    return results


if __name__ == "__main__":
    main()
