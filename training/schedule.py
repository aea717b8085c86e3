"""The optimisation schedule: steps per run, warmup, and MAE's per-step half-cycle cosine learning rate."""

from __future__ import annotations

import math
from dataclasses import dataclass

from .config import TrainConfig
from .distributed import DistInfo


def lr_at(step: int, total_steps: int, warmup_steps: int, lr: float, min_lr: float = 0.0) -> float:
    """Per-iteration linear warmup, then half-cycle cosine to ``min_lr`` (MAE's schedule, per step)."""
    if step < warmup_steps:
        return lr * step / warmup_steps
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


@dataclass(frozen=True)
class Schedule:
    """Steps and learning rate. Epochs are effective epochs: a pass over the videos counts ``repeated_sampling``."""

    base_lr: float
    total_steps: int
    warmup_steps: int
    micro_per_pass: int  # micro-batches per pass, a multiple of accum_iter (accumulation never spans passes)
    effective_batch: int
    pairs_per_step: int


def make_schedule(cfg: TrainConfig, samples_per_rank: int, info: DistInfo, videos: int) -> Schedule:
    optim = cfg.optim
    micro = samples_per_rank // optim.batch_size
    steps_per_pass = micro // optim.accum_iter
    if steps_per_pass == 0:
        raise ValueError(
            f"{videos} usable videos over {info.world_size} process(es) give {micro} batches of "
            f"--batch_size {optim.batch_size} per pass, fewer than --accum_iter {optim.accum_iter}: "
            "lower --batch_size or --accum_iter, or add videos"
        )
    eff_batch = optim.batch_size * optim.accum_iter * info.world_size
    passes = max(1, round(optim.epochs / cfg.data.repeated_sampling))
    total = optim.max_steps if optim.max_steps is not None else passes * steps_per_pass
    if optim.warmup_steps is not None:
        warmup = optim.warmup_steps
    else:
        warmup = round(total * min(1.0, optim.warmup_epochs / max(optim.epochs, 1e-9)))
    return Schedule(
        base_lr=optim.lr if optim.lr is not None else optim.blr * eff_batch / 256,
        total_steps=total,
        warmup_steps=warmup,
        micro_per_pass=steps_per_pass * optim.accum_iter,
        effective_batch=eff_batch,
        pairs_per_step=eff_batch * cfg.data.repeated_sampling,
    )
