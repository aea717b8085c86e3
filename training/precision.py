"""The trainer's numeric precision: what ``--precision auto`` resolves to, and the autocast it runs under.

bf16 pays only on hardware with bf16 matrix units (CUDA with bf16, x86 CPUs with AMX or
AVX512-BF16, ``rsp_zoo.runtime.cpu_has_native_bf16``); elsewhere torch emulates it on the CPU and it
is several times slower than fp32. fp16 needs the grad scaler, hence a GPU.
"""

from __future__ import annotations

import contextlib

import torch

from .zoo import cpu_has_native_bf16

TRAINING_PRECISIONS = ("auto", "fp32", "bf16", "fp16")


def training_precision(precision: str, device: torch.device) -> str:
    """``auto``: bf16 on a GPU that supports it, else fp16 on GPU; on CPU bf16 with bf16 matrix units, else fp32."""
    if precision not in TRAINING_PRECISIONS:
        raise ValueError(f"--precision must be one of {', '.join(TRAINING_PRECISIONS)}; got {precision!r}")
    if precision == "auto":
        if device.type == "cuda":
            return "bf16" if torch.cuda.is_bf16_supported() else "fp16"
        # Emulated bf16 (AVX2 only) is several times slower than fp32: never picked there.
        return "bf16" if device.type == "cpu" and cpu_has_native_bf16() else "fp32"
    if precision == "fp16" and device.type != "cuda":
        raise ValueError("--precision fp16 needs a GPU (it uses a grad scaler); use bf16 or fp32 on CPU")
    return precision


def autocast(precision: str, device: torch.device) -> contextlib.AbstractContextManager:
    """Autocast for a resolved precision: ``"bf16"`` or ``"fp16"``, nothing for ``"fp32"``."""
    dtypes = {"bf16": torch.bfloat16, "fp16": torch.float16}
    if precision in dtypes:
        return torch.autocast(device_type=device.type, dtype=dtypes[precision])
    if precision != "fp32":
        raise ValueError(f"precision must be fp32, bf16 or fp16 here (resolve 'auto' first), got {precision!r}")
    return contextlib.nullcontext()
