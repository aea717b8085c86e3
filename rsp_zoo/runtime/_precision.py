"""Where and how fast the encoder runs: native-bf16 and int8 detection, the inference precision.

bf16 pays only on hardware with bf16 matrix units (CUDA with bf16, x86 CPUs with AMX or
AVX512-BF16); elsewhere torch emulates it on the CPU and it is several times slower than fp32
(docs/inference.md has the measurements). Tests fake :func:`cpu_has_native_bf16` both ways.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import torch

# CPU flags (Linux /proc/cpuinfo) of bf16 matrix hardware.
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")
# CPU flags of int8 dot-product units (ONNX Runtime's int8 GEMMs use them without saturation).
INT8_DOT_CPU_FLAGS = ("amx_int8", "avx512_vnni", "avx_vnni")


@lru_cache(maxsize=1)
def _cpuinfo() -> str:
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:  # not Linux: no cheap way to tell, stay with the paths that need nothing
        return ""


@lru_cache(maxsize=1)
def _cpu_flags() -> frozenset[str]:
    return frozenset(_cpuinfo().split())


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else :func:`platform.processor` or the machine type."""
    import platform

    for line in _cpuinfo().splitlines():
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return platform.processor() or platform.machine()


def cpu_has_native_bf16() -> bool:
    """Whether this CPU has bf16 matrix units (AMX or AVX512-BF16)."""
    return any(flag in _cpu_flags() for flag in BF16_CPU_FLAGS)


def cpu_has_int8_dot() -> bool:
    """Whether this CPU has int8 dot-product units (AMX-INT8, AVX512-VNNI or AVX-VNNI)."""
    return any(flag in _cpu_flags() for flag in INT8_DOT_CPU_FLAGS)


def torch_precision(device: torch.device) -> str:
    """What precision ``"auto"`` means for PyTorch inference on ``device``: bf16 with bf16 matrix units, else fp32.

    The precisions themselves are listed once, in :data:`rsp_zoo.runtime.PRECISIONS`."""
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    if device.type == "cpu":
        return "bf16" if cpu_has_native_bf16() else "fp32"
    return "fp32"
