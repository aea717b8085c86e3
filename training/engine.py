"""The training loop: torchrun DDP, accumulation, mixed precision, schedule, logging, checkpoints.

One function, :func:`train`, read in one sitting (nanoGPT's ``train.py`` is the model):
set up the process group from torchrun's environment, index the videos, build the model and
AdamW, resume if asked, then loop over optimizer steps. Rank 0 alone writes files.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import random
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader

from rsp_zoo.runtime import autocast, training_precision

from .checkpoint import (
    FORMAT,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from .config import ModelConfig, model_config
from .data import FramePairDataset, ResumableDistributedSampler, build_index
from .model import RSP, from_release_state_dict, param_groups, release_state_dict
from .visualize import save_prediction_grid

log = logging.getLogger("rsp.train")

PARTS = ("loss", "loss_post", "kl_loss", "kl_value", "mae_loss")


class NonFiniteLossError(RuntimeError):
    """The loss became NaN or infinite; the run stopped before the optimizer applied it."""


# ----------------------------------------------------------------------------------------------
# Set-up helpers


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


def setup_distributed(device: str) -> DistInfo:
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
        dist.init_process_group(backend="nccl" if dev.type == "cuda" else "gloo")
    return DistInfo(rank=rank, world_size=world, local_rank=local_rank, device=dev)


def lr_at(step: int, total_steps: int, warmup_steps: int, lr: float, min_lr: float = 0.0) -> float:
    """Per-iteration linear warmup, then half-cycle cosine to ``min_lr`` (MAE's schedule, per step)."""
    if step < warmup_steps:
        return lr * step / warmup_steps
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return min_lr + (lr - min_lr) * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))


def config_from_args(args: argparse.Namespace) -> ModelConfig:
    """The model config the command line describes (architecture defaults, then the flags)."""
    return model_config(
        args.model,
        img_size=args.input_size,
        patch_size=args.patch_size,
        embed_dim=args.embed_dim,
        depth=args.depth,
        num_heads=args.num_heads,
        decoder_embed_dim=args.decoder_embed_dim,
        decoder_depth=args.decoder_depth,
        decoder_num_heads=args.decoder_num_heads,
        latent=args.latent,
        stoch=args.stoch,
        discrete=args.discrete,
        kl_scale=args.kl_scale,
        kl_balance=args.kl_balance,
        kl_freebit=args.kl_freebit,
        noise_scale=args.noise_scale,
        future_mask_ratio=args.future_mask_ratio,
        mae=args.mae,
        mask_ratio=args.mask_ratio,
        mae_decoder=args.mae_decoder,
        mae_projection=args.mae_projection,
        latent_concat=args.latent_concat,
        norm_pix_loss=args.norm_pix_loss,
        fused_attn=args.fused_attn,
        batched_encoder=args.batched_encoder,
    )


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def param_checksum(model: torch.nn.Module) -> float:
    """A float64 sum of all weights: equal on every rank when DDP kept them in sync."""
    with torch.no_grad():
        return float(sum(p.detach().double().sum() for p in model.parameters()))


class Reporter:
    """Rank 0's outputs: JSONL (always), TensorBoard (when installed and --log_dir is set), a bar or lines."""

    def __init__(self, args: argparse.Namespace, total_steps: int, start_step: int, enabled: bool) -> None:
        self.enabled = enabled
        self.file = None
        self.tb = None
        self.bar = None
        if not enabled:
            return
        out = Path(args.output_dir)
        self.file = open(out / "log.jsonl", "a")  # noqa: SIM115 - closed in close()
        if args.log_dir:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.tb = SummaryWriter(log_dir=args.log_dir)
            except ImportError:  # TensorBoard is optional
                log.info("tensorboard is not installed; logging to %s only", out / "log.jsonl")
        if sys.stderr.isatty() and not args.no_progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total_steps, initial=start_step, unit="step", dynamic_ncols=True)

    def write(self, record: dict[str, Any], console: bool = False) -> None:
        if not self.enabled:
            return
        self.file.write(json.dumps(record) + "\n")
        self.file.flush()
        step = record.get("step", 0)
        if self.tb is not None:
            for key, value in record.items():
                if isinstance(value, (int, float)) and key != "step":
                    self.tb.add_scalar(f"train/{key}", value, step)
        if self.bar is not None and "loss" in record:
            self.bar.n = step
            self.bar.set_postfix(
                loss=f"{record['loss']:.4f}", kl=f"{record['kl_value']:.3f}", lr=f"{record['lr']:.2e}", refresh=False
            )
            self.bar.refresh()
        elif console:
            shown = {k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in record.items()}
            print(" ".join(f"{k}={v}" for k, v in shown.items()), flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        if self.tb is not None:
            self.tb.close()
        if self.file is not None:
            self.file.close()


def _gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    if not info.distributed:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


# ----------------------------------------------------------------------------------------------
# The loop


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Pre-train RSP as ``args`` (from ``pretrain.py``'s parser) describes; returns the final record."""
    info = setup_distributed(args.device)
    device = info.device
    precision = training_precision(args.precision, device)
    out_dir = Path(args.output_dir)
    if info.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    _seed_everything(args.seed)  # the same initial weights on every rank

    cfg = config_from_args(args)
    model = RSP(cfg).to(device)

    # Data: rank 0 indexes (and writes the JSON index), the others then read it.
    index_path = Path(args.index_file) if args.index_file else out_dir / "video_index.json"
    if info.is_main:
        index = build_index(args.data_path, index_path, progress=sys.stderr.isatty() and not args.no_progress)
    if info.distributed:
        dist.barrier()
    if not info.is_main:
        index = build_index(args.data_path, index_path)
    dataset = FramePairDataset(
        args.data_path,
        index["videos"],
        input_size=cfg.img_size,
        repeated_sampling=args.repeated_sampling,
        gap=(args.min_distance, args.max_distance),
        scale=(args.min_crop_scale, 1.0),
        independent_aug=args.independent_aug,
        seed=args.seed,
    )
    sampler = ResumableDistributedSampler(
        dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=args.seed
    )
    loader_gen = torch.Generator()  # worker seeds come from here, never from the global generator
    loader = DataLoader(
        dataset,
        batch_size=args.batch_size,
        sampler=sampler,
        num_workers=args.num_workers,
        pin_memory=args.pin_mem and device.type == "cuda",
        drop_last=True,
        persistent_workers=args.num_workers > 0,
        generator=loader_gen,
    )
    micro_per_pass = sampler.num_samples // args.batch_size
    steps_per_pass = micro_per_pass // args.accum_iter
    if steps_per_pass == 0:
        raise ValueError(
            f"{len(dataset)} usable videos over {info.world_size} process(es) give {micro_per_pass} batches of "
            f"--batch_size {args.batch_size} per pass, fewer than --accum_iter {args.accum_iter}: "
            "lower --batch_size or --accum_iter, or add videos"
        )
    micro_per_pass = steps_per_pass * args.accum_iter  # accumulation never spans two passes

    # Schedule. Epochs are effective epochs: each pass over the videos gives repeated_sampling pairs each.
    eff_batch = args.batch_size * args.accum_iter * info.world_size
    base_lr = args.lr if args.lr is not None else args.blr * eff_batch / 256
    passes = max(1, round(args.epochs / args.repeated_sampling))
    total_steps = args.max_steps if args.max_steps else passes * steps_per_pass
    if args.warmup_steps is not None:
        warmup_steps = args.warmup_steps
    else:
        warmup_steps = round(total_steps * min(1.0, args.warmup_epochs / max(args.epochs, 1e-9)))

    optimizer = torch.optim.AdamW(param_groups(model, args.weight_decay), lr=base_lr, betas=(0.9, 0.95))
    scaler = torch.amp.GradScaler(device.type, enabled=precision == "fp16")

    # Resume: model, optimizer, scaler, schedule position, epoch and sampler position, RNG.
    step, epoch, batch_in_epoch = 0, args.start_epoch, 0
    resume = latest_checkpoint(out_dir) if args.resume == "auto" else (Path(args.resume) if args.resume else None)
    if resume is not None:
        ckpt = load_checkpoint(resume)
        if "model_config" in ckpt and ModelConfig.from_dict(ckpt["model_config"]) != cfg:
            log.warning("the checkpoint's model config differs from the flags; the flags' shapes are used")
        model.load_state_dict(from_release_state_dict(model, ckpt["model"]))
        if "optimizer" in ckpt:
            optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        step, epoch, batch_in_epoch = int(ckpt.get("step", 0)), int(ckpt["epoch"]), int(ckpt.get("batch_in_epoch", 0))
        rngs = ckpt.get("rng") or []
        if len(rngs) == info.world_size:
            set_rng_state(rngs[info.rank])
        else:
            log.warning("checkpoint RNG states are for %d process(es), not %d: reseeding", len(rngs), info.world_size)
            _seed_everything(args.seed + info.rank + 1000 * step)
        if info.is_main:
            log.info("resumed from %s at step %d (pass %d, batch %d)", resume, step, epoch, batch_in_epoch)
    else:
        torch.manual_seed(args.seed + info.rank)  # different noise, masks and samples per rank

    ddp = (
        DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None, broadcast_buffers=False
        )
        if info.distributed
        else model
    )
    reporter = Reporter(args, total_steps, step, info.is_main)
    if info.is_main:
        reporter.write(
            {
                "event": "start",
                "step": step,
                "total_steps": total_steps,
                "warmup_steps": warmup_steps,
                "lr": base_lr,
                "effective_batch": eff_batch,
                "pairs_per_step": eff_batch * args.repeated_sampling,
                "world_size": info.world_size,
                "device": str(device),
                "precision": precision,
                "videos": len(index["videos"]),
                "skipped_in_index": len(index["skipped"]),
                "model_config": cfg.to_dict(),
            },
            console=True,
        )
    pairs_per_step = eff_batch * args.repeated_sampling
    last_ckpt: Path | None = resume
    skipped_reads = 0
    t_last, t_start, start_step = time.perf_counter(), time.perf_counter(), step
    record: dict[str, Any] = {}
    vis_batch: tuple[torch.Tensor, torch.Tensor] | None = None

    def save(step: int, epoch: int, batch_in_epoch: int) -> Path | None:
        if batch_in_epoch >= micro_per_pass:
            epoch, batch_in_epoch = epoch + 1, 0
        rngs = _gather_objects(rng_state(), info)
        if not info.is_main:
            return None
        state = {
            "model": release_state_dict(model),
            "optimizer": optimizer.state_dict(),
            "epoch": epoch,
            "scaler": scaler.state_dict(),
            "args": {k: v for k, v in vars(args).items()},
            "model_config": cfg.to_dict(),
            "step": step,
            "batch_in_epoch": batch_in_epoch,
            "total_steps": total_steps,
            "world_size": info.world_size,
            "rng": rngs,
            "format": FORMAT,
        }
        path = save_checkpoint(checkpoint_path(out_dir, step), state)
        prune_checkpoints(out_dir, args.keep_last)
        return path

    model.train()
    try:
        while step < total_steps:
            sampler.set_epoch(epoch)
            sampler.skip = batch_in_epoch * args.batch_size
            loader_gen.manual_seed(args.seed + epoch)
            sums = torch.zeros(len(PARTS) + 2, dtype=torch.float64)  # parts, loss_prior, non-finite count
            for src, tgt, failed in loader:
                if batch_in_epoch >= micro_per_pass:
                    break
                micro = batch_in_epoch % args.accum_iter
                last_micro = micro == args.accum_iter - 1
                log_step = last_micro and ((step + 1) % args.log_every == 0 or step + 1 == total_steps or step == 0)
                if micro == 0:
                    lr = lr_at(step, total_steps, warmup_steps, base_lr, args.min_lr)
                    for group in optimizer.param_groups:
                        group["lr"] = lr
                # (B, R, C, H, W) -> (B * R, C, H, W): the repeated samples are independent pairs.
                x_t = src.flatten(0, 1).to(device, non_blocking=True)
                x_tk = tgt.flatten(0, 1).to(device, non_blocking=True)
                skipped_reads += int(failed.sum())
                sync = contextlib.nullcontext() if last_micro or not info.distributed else ddp.no_sync()
                with sync:
                    with autocast(precision, device):
                        out = ddp(x_t, x_tk, decode_prior=log_step)
                    scaler.scale(out.loss / args.accum_iter).backward()
                batch_in_epoch += 1
                parts = torch.stack([getattr(out, n).detach().float() for n in PARTS]).double().cpu()
                sums[: len(PARTS)] += parts / args.accum_iter
                if out.loss_prior is not None:
                    sums[len(PARTS)] += float(out.loss_prior)
                sums[-1] += float(not torch.isfinite(parts).all())
                if not last_micro:
                    continue

                if info.distributed:
                    dist.all_reduce(sums)
                    sums[: len(PARTS) + 1] /= info.world_size
                if sums[-1] > 0:
                    values = dict(zip(PARTS, sums.tolist()[: len(PARTS)], strict=True))
                    raise NonFiniteLossError(
                        f"the loss is not finite at step {step} ({values}); stopped "
                        f"before applying it. The last good checkpoint is {last_ckpt or 'none (none saved yet)'}. "
                        "Try a lower --blr, --clip_grad 1.0, or --precision fp32, then --resume it."
                    )
                if args.clip_grad is not None:
                    scaler.unscale_(optimizer)
                    torch.nn.utils.clip_grad_norm_(model.parameters(), args.clip_grad)
                scaler.step(optimizer)
                scaler.update()
                optimizer.zero_grad(set_to_none=True)
                step += 1
                if args.debug_step_delay:
                    time.sleep(args.debug_step_delay)

                now = time.perf_counter()
                rate = (step - start_step) * pairs_per_step / max(now - t_start, 1e-9)
                record = {
                    "step": step,
                    "epoch": round((epoch + batch_in_epoch / micro_per_pass) * args.repeated_sampling, 4),
                    **{n: float(v) for n, v in zip(PARTS, sums[: len(PARTS)].tolist(), strict=True)},
                    "lr": lr,
                    "pairs_per_s": round(rate, 3),
                    "step_s": round(now - t_last, 4),
                    "eta_s": round((total_steps - step) * pairs_per_step / max(rate, 1e-9), 1),
                    "skipped_reads": skipped_reads,
                }
                if log_step and out.loss_prior is not None:
                    record["loss_prior"] = float(sums[len(PARTS)])
                t_last = now
                reporter.write(record, console=log_step)
                sums.zero_()
                vis_batch = (x_t, x_tk)
                if info.is_main and args.vis_every and step % args.vis_every == 0:
                    _save_vis(out_dir, step, model, vis_batch)
                if (args.save_every and step % args.save_every == 0) or step == total_steps:
                    last_ckpt = save(step, epoch, batch_in_epoch) or last_ckpt
                if step >= total_steps:
                    break
            else:
                epoch, batch_in_epoch = epoch + 1, 0
                continue
            if batch_in_epoch >= micro_per_pass:
                epoch, batch_in_epoch = epoch + 1, 0
    except BaseException:
        reporter.close()
        raise
    if info.is_main and vis_batch is not None and args.vis_every and step % args.vis_every:
        _save_vis(out_dir, step, model, vis_batch)  # the final grid (unless this step just drew one)
    checksums = _gather_objects(param_checksum(model), info)
    final = {
        "event": "end",
        "step": step,
        "checkpoint": str(last_ckpt) if last_ckpt else None,
        "param_checksums": checksums,
        "last": record,
    }
    reporter.write(final, console=True)
    reporter.close()
    if info.distributed:
        dist.barrier()
        dist.destroy_process_group()
    return final


def _save_vis(out_dir: Path, step: int, model: RSP, batch: tuple[torch.Tensor, torch.Tensor]) -> None:
    """The prediction grid, drawn with a forked generator so training's random stream is untouched."""
    devices = [batch[0].device.index or 0] if batch[0].device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        save_prediction_grid(out_dir / "vis" / f"step_{step:08d}.png", model, batch[0], batch[1])
