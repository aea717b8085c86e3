"""Process memory for CPU work: glibc keeps freed tensor memory for reuse.

The trainer calls :func:`reuse_freed_memory` at start-up (``training.distributed.setup_cpu_process``):
its step no longer faults its activations' pages in anew (benchmarks/train_step.py compares ``ours
bf16`` with ``ours bf16 no reuse``). The encoder's inference paths gain nothing measurable from it
(benchmarks/freed_memory.py; docs/inference.md), so only the trainer uses it. The module imports no torch.
"""

from __future__ import annotations

import ctypes

# glibc's mallopt parameters (malloc.h) and the values reuse_freed_memory sets.
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_MMAP_THRESHOLD = 32 * 2**20  # glibc's largest: blocks up to 32 MiB come from the heap
_TRIM_THRESHOLD = 2**30  # keep up to 1 GiB of freed heap instead of handing it back


def reuse_freed_memory() -> bool:
    """Make glibc keep freed tensor memory for the next allocation instead of handing it back to the kernel.

    By default glibc maps each large block afresh and unmaps it when freed (until its dynamic mmap
    threshold happens to rise past the block sizes, which varies from process to process), so a CPU
    training step touches all its activations' pages anew; with this setting the next step reuses them. It costs
    resident memory staying at the peak. Blocks over 32 MiB are still mapped afresh. Returns False
    where the C library has no ``mallopt`` (not glibc).
    """
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD) == 1 and mallopt(_M_TRIM_THRESHOLD, _TRIM_THRESHOLD) == 1
