"""The trainer's processes: torchrun's group (which rank, which device, the few collectives used) and CPU set-up."""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist

from .memory import reuse_freed_memory


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: str, timeout_s: float = 600.0) -> DistInfo:
    """Join torchrun's process group when launched by it (NCCL on GPU, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local_rank = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {device} was asked for but CUDA is not available; use --device cpu")
        dev = torch.device("cuda", local_rank if world > 1 or device == "cuda" else torch.device(device).index)
        torch.cuda.set_device(dev)
    elif device == "cpu":
        dev = torch.device("cpu")
    else:
        raise ValueError(f"--device must be cpu, cuda, cuda:N or auto; got {device!r}")
    if world > 1 and not dist.is_initialized():
        # A finite timeout: a peer that died mid-collective ends the others instead of hanging them.
        backend = "nccl" if dev.type == "cuda" else "gloo"
        timeout = datetime.timedelta(seconds=timeout_s)
        store = restart_store(timeout)
        ranks = {"rank": rank, "world_size": world} if store is not None else {}
        dist.init_process_group(backend=backend, timeout=timeout, store=store, **ranks)
    return DistInfo(rank=rank, world_size=world, local_rank=local_rank, device=dev)


def setup_cpu_process(num_workers: int) -> None:
    """A CPU trainer's threads and memory: cores left for the loader, freed activations kept for reuse."""
    if "OMP_NUM_THREADS" not in os.environ:
        # The loader processes need cores too: OpenMP threads on every core would contend with them.
        torch.set_num_threads(min(torch.get_num_threads(), max(1, (os.cpu_count() or 1) - num_workers)))
    reuse_freed_memory()  # the next step reuses them instead of faulting them in again (training/memory.py)


def restart_store(timeout: datetime.timedelta) -> dist.Store | None:
    """torchrun's agent store under a prefix of its own per restart, or None outside torchrun's shared store.

    The agent serves one store for all of a run's restarts and ``env://`` adds no per-restart prefix, so
    a restarted group reads the dead group's addresses: gloo then fails with "connection refused" or
    waits in ``init_process_group`` past its timeout (torch 2.14, ``--max-restarts`` >= 1).
    """
    if os.environ.get("TORCHELASTIC_USE_AGENT_STORE") != "True":
        return None
    client = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), is_master=False, timeout=timeout)
    return dist.PrefixStore(f"rsp_zoo/restart_{os.environ.get('TORCHELASTIC_RESTART_COUNT', '0')}", client)


def param_checksum(model: torch.nn.Module) -> float:
    """A float64 sum of all weights: equal on every rank when DDP kept them in sync."""
    with torch.no_grad():
        return float(sum(p.detach().double().sum() for p in model.parameters()))


def gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    if not info.distributed:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def broadcast_from_main(obj: Any, info: DistInfo) -> Any:
    """The main rank's ``obj`` on every rank (a picklable value)."""
    if not info.distributed:
        return obj
    box = [obj]
    dist.broadcast_object_list(box, src=0)
    return box[0]
