"""The training loop: torchrun DDP, accumulation, mixed precision, schedule, logging, checkpoints.

:func:`train` builds a :class:`Trainer` and runs it: set up the process group from torchrun's
environment, index the videos, build the model and AdamW, resume if asked, then loop over
optimizer steps (:meth:`Trainer.run`, nanoGPT's loop split into one pass and one step).
Rank 0 alone writes files. Ctrl-C or SIGTERM finishes the current step, writes a checkpoint and stops.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import logging
import random
import signal
import sys
import time
from dataclasses import dataclass, fields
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
    load_checkpoint,
    newest_loadable_on_every_rank,
    prune_checkpoints,
    remove_partials,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from .config import LOSS_FIELDS, ModelConfig, flag_of, model_config
from .data import FramePairDataset, ResumableDistributedSampler, build_index
from .distributed import DistInfo, gather_objects, param_checksum, setup_cpu_process, setup_distributed
from .model import RSP, adamw, from_release_state_dict, fused_attention_pays, release_state_dict
from .objectives import copy_frame_mse
from .reporting import Reporter
from .schedule import lr_at, make_schedule
from .visualize import save_prediction_grid

log = logging.getLogger("rsp.train")

PARTS = ("loss", "loss_post", "kl_loss", "kl_value", "mae_loss")
# Per-step sums all ranks reduce: the parts, the prior sample's and the copied frame's errors, two flags.
PRIOR, COPY, NONFINITE, STOP = range(len(PARTS), len(PARTS) + 4)


class TrainingError(RuntimeError):
    """A run stopped for a reason the user can act on; the message says what and how."""


class NonFiniteLossError(TrainingError):
    """The loss became NaN or infinite; the run stopped before the optimizer applied it."""


class Interrupted(TrainingError):
    """Ctrl-C (SIGINT): the run stopped at a step boundary, with a checkpoint when a step was done."""


# ----------------------------------------------------------------------------------------------
# Set-up helpers


def config_from_args(args: argparse.Namespace) -> ModelConfig:
    """The model config the command line describes: the architecture's defaults, then the flags given."""
    return model_config(args.arch, **{f.name: getattr(args, f.name) for f in fields(ModelConfig) if f.name != "arch"})


def check_resume_config(path: Path, saved: dict[str, Any] | None, cfg: ModelConfig) -> None:
    """Refuse a checkpoint whose weights have other shapes than the flags describe; say which flags differ."""
    if not saved:
        return
    old = ModelConfig.from_dict(saved)
    shapes = old.shape_differences(cfg)
    if shapes:
        listed = ", ".join(f"{flag_of(k)} {theirs} (flags: {ours})" for k, (theirs, ours) in shapes.items())
        raise TrainingError(
            f"{path} was trained with {listed}: pass the checkpoint's values to resume it, or start a new --output_dir"
        )
    for name in LOSS_FIELDS:
        if getattr(old, name) != getattr(cfg, name):
            log.warning(
                "resuming with %s %s (the checkpoint had %s)", flag_of(name), getattr(cfg, name), getattr(old, name)
            )


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _worker_init(_: int) -> None:
    # Ctrl-C reaches the whole process group: the main process handles it, the loader workers must not die.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def build_loader(
    args: argparse.Namespace, cfg: ModelConfig, info: DistInfo, out_dir: Path
) -> tuple[DataLoader, ResumableDistributedSampler, torch.Generator, dict[str, Any]]:
    """The frame-pair loader; rank 0 indexes the videos (and writes the JSON index), the others then read it."""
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
    generator = torch.Generator()  # worker seeds come from here, never from the global generator
    workers = args.num_workers
    loader = DataLoader(
        dataset,
        batch_size=args.batch_size,
        sampler=sampler,
        num_workers=workers,
        pin_memory=args.pin_mem and info.device.type == "cuda",
        drop_last=True,
        persistent_workers=workers > 0,
        prefetch_factor=args.prefetch_factor if workers > 0 else None,
        worker_init_fn=_worker_init if workers > 0 else None,
        generator=generator,
    )
    return loader, sampler, generator, index


@dataclass
class Position:
    """Where the run is: optimizer steps done, the pass, and the micro-batches of that pass consumed."""

    step: int = 0
    epoch: int = 0
    batch: int = 0


# ----------------------------------------------------------------------------------------------
# The loop


class Trainer:
    """One run: everything :func:`train` needs, built from ``args`` and ``info``."""

    def __init__(self, args: argparse.Namespace, info: DistInfo) -> None:
        self.args, self.info, self.device = args, info, info.device
        self.precision = training_precision(args.precision, self.device)
        self.out_dir = Path(args.output_dir)
        if info.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            for stale in remove_partials(self.out_dir):
                log.info("removed %s, left by a checkpoint write that was killed", stale.name)
        if self.device.type == "cpu":
            setup_cpu_process(args.num_workers)
        _seed_everything(args.seed)  # the same initial weights on every rank
        self.cfg = config_from_args(args)
        self.model = RSP(self.cfg).to(self.device)
        self.fused_attn = self.cfg.fused_attn and fused_attention_pays(self.device, self.precision)  # speed only
        self.model.set_fused_attention(self.fused_attn)
        self.loader, self.sampler, self.loader_gen, self.index = build_loader(args, self.cfg, info, self.out_dir)
        self.sched = make_schedule(args, self.sampler.num_samples, info, len(self.index["videos"]))
        self.optimizer = adamw(self.model, self.sched.base_lr, args.weight_decay)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.precision == "fp16")
        self.pos = Position(epoch=args.start_epoch)
        self.last_ckpt = self._resume()
        device_ids = [self.device.index] if self.device.type == "cuda" else None
        self.ddp = (
            DistributedDataParallel(self.model, device_ids=device_ids, broadcast_buffers=False)
            if info.distributed
            else self.model
        )
        self.reporter = Reporter(args, self.sched.total_steps, self.pos.step, info.is_main)
        self.sums = torch.zeros(STOP + 1, dtype=torch.float64)
        self.stop_signal: str | None = None  # set by SIGINT (Ctrl-C) or SIGTERM (torchrun, schedulers)
        self.skipped_reads = 0
        self.record: dict[str, Any] = {}
        self.vis_batch: tuple[torch.Tensor, torch.Tensor] | None = None
        self.t_start = self.t_last = time.perf_counter()
        self.start_step = self.pos.step

    def _resume(self) -> Path | None:
        """Model, optimizer, scaler, position and RNG from ``--resume`` (``auto``: the newest checkpoint that loads)."""
        args, info = self.args, self.info
        if args.resume == "auto":
            found = newest_loadable_on_every_rank(self.out_dir, info)
        else:
            found = (Path(args.resume), load_checkpoint(args.resume)) if args.resume else None
        if found is None:
            torch.manual_seed(args.seed + info.rank)  # different noise, masks and samples per rank
            return None
        path, ckpt = found
        check_resume_config(path, ckpt.get("model_config"), self.cfg)
        self.model.load_state_dict(from_release_state_dict(self.model, ckpt["model"]))
        if "optimizer" in ckpt:
            self.optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        self.pos = Position(int(ckpt.get("step", 0)), int(ckpt["epoch"]), int(ckpt.get("batch_in_epoch", 0)))
        rngs = ckpt.get("rng") or []
        if len(rngs) == info.world_size:
            set_rng_state(rngs[info.rank])
        else:
            log.warning("checkpoint RNG states are for %d process(es), not %d: reseeding", len(rngs), info.world_size)
            _seed_everything(args.seed + info.rank + 1000 * self.pos.step)
        if info.is_main:
            log.info(
                "resumed from %s at step %d (pass %d, batch %d)", path, self.pos.step, self.pos.epoch, self.pos.batch
            )
        return path

    def save(self) -> Path | None:
        """Checkpoint the current position (every rank calls it: the RNG states are gathered)."""
        pos = copy.copy(self.pos)
        if pos.batch >= self.sched.micro_per_pass:
            pos.epoch, pos.batch = pos.epoch + 1, 0
        rngs = gather_objects(rng_state(), self.info)
        if not self.info.is_main:
            return None
        args = {**vars(self.args), "data_path": str(Path(self.args.data_path).resolve())}
        state = {
            "model": release_state_dict(self.model),
            "optimizer": self.optimizer.state_dict(),
            "epoch": pos.epoch,
            "scaler": self.scaler.state_dict(),
            "args": args,
            "model_config": self.cfg.to_dict(),
            "precision": self.precision,
            "step": pos.step,
            "batch_in_epoch": pos.batch,
            "total_steps": self.sched.total_steps,
            "world_size": self.info.world_size,
            "rng": rngs,
            "format": FORMAT,
        }
        try:
            path = save_checkpoint(checkpoint_path(self.out_dir, pos.step), state)
        except (OSError, RuntimeError) as err:  # torch.save reports a failed write as RuntimeError
            reason = getattr(err, "strerror", None) or str(err).strip().splitlines()[0]
            previous = f"the previous checkpoint {self.last_ckpt} is intact" if self.last_ckpt else "none was saved yet"
            raise TrainingError(
                f"cannot write the step-{pos.step} checkpoint in {self.out_dir.resolve()}: {reason}; {previous}. "
                "Free space there (or lower --keep_last), then rerun with --resume auto"
            ) from err
        prune_checkpoints(self.out_dir, self.args.keep_last)
        self.last_ckpt = path
        return path

    def micro_step(self, src: torch.Tensor, tgt: torch.Tensor, log_step: bool) -> torch.Tensor:
        """Forward and backward of one micro-batch; the gradient is synchronised on the last of a step only."""
        # (B, R, C, H, W) -> (B * R, C, H, W): the repeated samples are independent pairs.
        x_t = src.flatten(0, 1).to(self.device, non_blocking=True)
        x_tk = tgt.flatten(0, 1).to(self.device, non_blocking=True)
        accum = self.args.accum_iter
        last_micro = self.pos.batch % accum == accum - 1
        sync = contextlib.nullcontext() if last_micro or not self.info.distributed else self.ddp.no_sync()
        with sync:
            with autocast(self.precision, self.device):
                out = self.ddp(x_t, x_tk)
            self.scaler.scale(out.loss / accum).backward()
        self.pos.batch += 1
        parts = torch.stack([getattr(out, n).detach().float() for n in PARTS]).double().cpu()
        self.sums[: len(PARTS)] += parts / accum
        self.sums[NONFINITE] += float(not torch.isfinite(parts).all())
        if log_step and last_micro:
            with autocast(self.precision, self.device):
                prior = self.model.decode_prior(out)  # monitoring only, on logging steps
            if prior is not None:
                self.sums[PRIOR] += float(prior[1])
            self.sums[COPY] += float(copy_frame_mse(x_t, out.target, self.cfg.patch_size, self.cfg.norm_pix_loss))
        self.vis_batch = (x_t, x_tk)
        return parts

    def optimizer_step(self, lr: float, log_step: bool) -> None:
        """Reduce the step's sums over ranks, stop on a non-finite loss, apply the update, log, save."""
        args, sums = self.args, self.sums
        sums[STOP] = float(self.stop_signal is not None)
        if self.info.distributed:
            dist.all_reduce(sums)  # every rank sees the same losses and the same stop request
            sums[: COPY + 1] /= self.info.world_size
        if sums[NONFINITE] > 0:
            values = dict(zip(PARTS, sums.tolist()[: len(PARTS)], strict=True))
            raise NonFiniteLossError(
                f"the loss is not finite at step {self.pos.step} ({values}); stopped before applying it. "
                f"The last good checkpoint is {self.last_ckpt or 'none (none saved yet)'}. "
                "Try a lower --blr, --clip_grad 1.0, or --precision fp32, then --resume it."
            )
        if args.clip_grad is not None:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), args.clip_grad)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        self.pos.step += 1
        step, sched = self.pos.step, self.sched

        now = time.perf_counter()
        rate = (step - self.start_step) * sched.pairs_per_step / max(now - self.t_start, 1e-9)
        self.record = {
            "step": step,
            "epoch": round((self.pos.epoch + self.pos.batch / sched.micro_per_pass) * args.repeated_sampling, 4),
            **{n: float(v) for n, v in zip(PARTS, sums[: len(PARTS)].tolist(), strict=True)},
            "lr": lr,
            "pairs_per_s": round(rate, 3),
            "step_s": round(now - self.t_last, 4),
            "eta_s": round((sched.total_steps - step) * sched.pairs_per_step / max(rate, 1e-9), 1),
            "skipped_reads": self.skipped_reads,
        }
        if log_step and sums[PRIOR] > 0:
            self.record["loss_prior"] = float(sums[PRIOR])
        if log_step and sums[COPY] > 0:
            self.record["loss_copy"] = float(sums[COPY])
        self.t_last = now
        self.reporter.write(self.record, console=log_step)
        stop = sums[STOP] > 0
        sums.zero_()
        if self.info.is_main and args.vis_every and step % args.vis_every == 0:
            self._save_vis()
        if (args.save_every and step % args.save_every == 0) or step == sched.total_steps or stop:
            self.save()
        if stop:
            raise Interrupted(
                f"stopped by {self.stop_signal or 'a peer'} at step {step}; checkpoint {self.last_ckpt} written. "
                "Resume with the same command plus --resume auto"
            )

    def train_pass(self) -> None:
        """The rest of the current pass over the videos (from the position a checkpoint recorded)."""
        args, sched, pos = self.args, self.sched, self.pos
        self.sampler.set_epoch(pos.epoch)
        self.sampler.skip = pos.batch * args.batch_size
        self.loader_gen.manual_seed(args.seed + pos.epoch)
        lr = 0.0
        for src, tgt, failed in self.loader:
            if pos.batch >= sched.micro_per_pass or pos.step >= sched.total_steps:
                break
            first_micro = pos.batch % args.accum_iter == 0
            log_step = (pos.step + 1) % args.log_every == 0 or pos.step + 1 == sched.total_steps or pos.step == 0
            if first_micro:
                lr = lr_at(pos.step, sched.total_steps, sched.warmup_steps, sched.base_lr, args.min_lr)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
            self.skipped_reads += int(failed.sum())
            self.micro_step(src, tgt, log_step)
            if pos.batch % args.accum_iter == 0:
                self.optimizer_step(lr, log_step)
        if pos.batch >= sched.micro_per_pass:
            pos.epoch, pos.batch = pos.epoch + 1, 0

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.stop_signal = "Ctrl-C" if signum == signal.SIGINT else signal.Signals(signum).name
        signal.signal(signum, signal.SIG_DFL if signum != signal.SIGINT else signal.default_int_handler)
        print(
            f"rsp: {self.stop_signal}: stopping after this step and writing a checkpoint (again to abort)",
            file=sys.stderr,
        )

    def _save_vis(self) -> None:
        """The prediction grid, drawn with a forked generator so training's random stream is untouched."""
        x_t, x_tk = self.vis_batch
        devices = [x_t.device.index or 0] if x_t.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices):
            save_prediction_grid(self.out_dir / "vis" / f"step_{self.pos.step:08d}.png", self.model, x_t, x_tk)

    def start_record(self) -> dict[str, Any]:
        sched = self.sched
        return {
            "event": "start",
            "step": self.pos.step,
            "total_steps": sched.total_steps,
            "warmup_steps": sched.warmup_steps,
            "lr": sched.base_lr,
            "effective_batch": sched.effective_batch,
            "pairs_per_step": sched.pairs_per_step,
            "world_size": self.info.world_size,
            "device": str(self.device),
            "precision": self.precision,
            "attention": "sdpa" if self.fused_attn else "explicit softmax",
            "num_workers": self.args.num_workers,
            "videos": len(self.index["videos"]),
            "skipped_in_index": len(self.index["skipped"]),
            "model_config": self.cfg.to_dict(),
        }

    def run(self) -> dict[str, Any]:
        """Loop until the last step; returns the final record."""
        if self.info.is_main:
            self.reporter.write(self.start_record(), console=True)
        previous = {sig: signal.signal(sig, self._on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
        self.model.train()
        try:
            while self.pos.step < self.sched.total_steps:
                self.train_pass()
        except BaseException:
            self.reporter.close()
            raise
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if (
            self.info.is_main
            and self.vis_batch is not None
            and self.args.vis_every
            and self.pos.step % self.args.vis_every
        ):
            self._save_vis()  # the final grid (unless this step just drew one)
        final = {
            "event": "end",
            "step": self.pos.step,
            "checkpoint": str(self.last_ckpt) if self.last_ckpt else None,
            "param_checksums": gather_objects(param_checksum(self.model), self.info),
            "wall_s": round(time.perf_counter() - self.t_start, 1),  # this invocation's (a resumed run: since resuming)
            "last": self.record,
        }
        self.reporter.write(final, console=True)
        self.reporter.close()
        return final


def train(args: argparse.Namespace) -> dict[str, Any]:
    """Pre-train RSP as ``args`` (from ``pretrain.py``'s parser) describes; returns the final record."""
    info = setup_distributed(args.device, args.dist_timeout)
    try:
        return Trainer(args, info).run()
    finally:
        if info.distributed and dist.is_initialized():
            dist.destroy_process_group()
