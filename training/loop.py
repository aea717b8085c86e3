"""The training loop: torchrun DDP, accumulation, mixed precision, schedule, logging, checkpoints.

:func:`train` builds a :class:`Trainer` and runs it: set up the process group from torchrun's
environment, index the videos, build the model and AdamW, resume if asked, then loop over
optimizer steps (:meth:`Trainer.run`, nanoGPT's loop split into one pass and one step).
Rank 0 alone writes files. Ctrl-C or SIGTERM finishes the current step, writes a checkpoint and stops.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import os
import random
import signal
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

from .checkpoint import (
    FORMAT,
    checkpoint_path,
    load_checkpoint,
    newest_loadable_on_every_rank,
    prune_checkpoints,
    remove_partials,
    rng_state,
    save_checkpoint,
    saved_config,
    set_rng_state,
)
from .config import FIXED, WARN, TrainConfig, resume_differences
from .data import FramePairDataset, ResumableDistributedSampler, build_index
from .distributed import DistInfo, gather_objects, param_checksum, setup_cpu_process, setup_distributed
from .errors import Interrupted, NonFiniteLossError, TrainingError
from .model import RSP, adamw, from_release_state_dict, fused_attention_pays, release_state_dict
from .objectives import copy_frame_mse
from .reporting import Reporter
from .schedule import lr_at, make_schedule
from .visualize import save_prediction_grid
from .zoo import autocast, training_precision

log = logging.getLogger("rsp.train")

PARTS = ("loss", "loss_post", "kl_loss", "kl_value", "mae_loss")
# Per-step sums all ranks reduce: the parts, the prior sample's and the copied frame's errors, two flags.
PRIOR, COPY, NONFINITE, STOP = range(len(PARTS), len(PARTS) + 4)


# ----------------------------------------------------------------------------------------------
# Set-up helpers


def default_workers() -> int:
    """Loader processes: the authors' 6, but never more than the cores left beside the training process."""
    return max(0, min(6, (os.cpu_count() or 1) - 1))


def check_resume(path: Path, saved: TrainConfig, cfg: TrainConfig) -> None:
    """Refuse a checkpoint of another run (other shapes, data stream or seed), naming every differing flag;
    warn about the loss weights and optimiser settings a resumed run takes from the flags."""
    found = resume_differences(saved, cfg)
    if found[FIXED]:
        raise TrainingError(
            f"{path} was trained with {', '.join(found[FIXED])}: pass the checkpoint's values to resume it, "
            "or start a new --output_dir"
        )
    for item in found[WARN]:
        log.warning("resuming with another setting than the checkpoint's: %s", item)


def resume_batch(path: Path, samples: int, epoch: int, batch_size: int, accum_iter: int, world_size: int) -> int:
    """The micro-batches of this pass already consumed, from the checkpoint's count of samples.

    The sampler deals one shuffled order of the pass to the processes in turn, so its first
    ``samples`` are the consumed ones whatever the batch size and world size were; the run goes on
    from there when that is a whole number of optimizer steps under the new ones.
    """
    per_micro = batch_size * world_size
    micro = samples // per_micro
    if samples % per_micro or micro % accum_iter:
        raise TrainingError(
            f"{path} stopped {samples} samples into pass {epoch}, not a whole number of optimizer steps of "
            f"--batch_size {batch_size} x --accum_iter {accum_iter} x {world_size} process(es): resume with a "
            "batch size, accumulation and process count whose product divides it (the checkpoint's do)"
        )
    return micro


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _worker_init(_: int) -> None:
    # Ctrl-C reaches the whole process group: the main process handles it, the loader workers must not die.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def build_loader(
    cfg: TrainConfig, workers: int, info: DistInfo, out_dir: Path
) -> tuple[DataLoader, ResumableDistributedSampler, torch.Generator, dict[str, Any]]:
    """The frame-pair loader; rank 0 indexes the videos (and writes the JSON index), the others then read it."""
    data, seed = cfg.data, cfg.run.seed
    index_path = Path(data.index_file) if data.index_file else out_dir / "video_index.json"
    if info.is_main:
        progress = sys.stderr.isatty() and not cfg.run.no_progress
        index = build_index(data.data_path, index_path, progress=progress, cameras=data.cameras)
    if info.distributed:
        dist.barrier()
    if not info.is_main:
        index = build_index(data.data_path, index_path, cameras=data.cameras)
    dataset = FramePairDataset(
        data.data_path,
        index["videos"],
        input_size=cfg.model.img_size,
        repeated_sampling=data.repeated_sampling,
        gap=(data.min_distance, data.max_distance),
        scale=(data.min_crop_scale, 1.0),
        independent_aug=data.independent_aug,
        seed=seed,
    )
    sampler = ResumableDistributedSampler(
        dataset, num_replicas=info.world_size, rank=info.rank, shuffle=True, seed=seed
    )
    generator = torch.Generator()  # worker seeds come from here, never from the global generator
    loader = DataLoader(
        dataset,
        batch_size=cfg.optim.batch_size,
        sampler=sampler,
        num_workers=workers,
        pin_memory=data.pin_mem and info.device.type == "cuda",
        drop_last=True,
        persistent_workers=workers > 0,
        prefetch_factor=data.prefetch_factor if workers > 0 else None,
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
    """One run: everything :func:`train` needs, built from ``cfg`` and ``info``."""

    def __init__(self, cfg: TrainConfig, info: DistInfo) -> None:
        if not cfg.data.data_path:
            raise ValueError("--data_path is required (or data.data_path in the --config file)")
        # The resolved path, so a checkpoint names the data wherever the run was started from.
        self.cfg = cfg = cfg.replace("data", data_path=str(Path(cfg.data.data_path).resolve()))
        self.info, self.device = info, info.device
        self.precision = training_precision(cfg.run.precision, self.device)
        self.out_dir = Path(cfg.run.output_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise TrainingError(f"--output_dir {self.out_dir} is a file, not a folder: name a folder (new or a run's)")
        if info.is_main:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            for stale in remove_partials(self.out_dir):
                log.info("removed %s, left by a checkpoint write that was killed", stale.name)
        self.workers = default_workers() if cfg.data.num_workers is None else cfg.data.num_workers
        if self.device.type == "cpu":
            setup_cpu_process(self.workers)
        _seed_everything(cfg.run.seed)  # the same initial weights on every rank
        self.model = RSP(cfg.model).to(self.device)
        self.fused_attn = cfg.model.fused_attn and fused_attention_pays(self.device, self.precision)  # speed only
        self.model.set_fused_attention(self.fused_attn)
        self.loader, self.sampler, self.loader_gen, self.index = build_loader(cfg, self.workers, info, self.out_dir)
        self.sched = make_schedule(cfg, self.sampler.num_samples, info, len(self.index["videos"]))
        self.optimizer = adamw(self.model, self.sched.base_lr, cfg.optim.weight_decay)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.precision == "fp16")
        self.pos = Position(epoch=cfg.optim.start_epoch)
        self.last_ckpt = self._resume()
        device_ids = [self.device.index] if self.device.type == "cuda" else None
        self.ddp = (
            DistributedDataParallel(self.model, device_ids=device_ids, broadcast_buffers=False)
            if info.distributed
            else self.model
        )
        self.reporter = Reporter(cfg.run, self.sched.total_steps, self.pos.step, info.is_main)
        self.sums = torch.zeros(STOP + 1, dtype=torch.float64)
        self.stop_signal: str | None = None  # set by SIGINT (Ctrl-C) or SIGTERM (torchrun, schedulers)
        self.skipped_reads = 0
        self.record: dict[str, Any] = {}
        self.vis_batch: tuple[torch.Tensor, torch.Tensor] | None = None
        self.t_start = self.t_last = time.perf_counter()
        self.start_step = self.pos.step

    def _resume(self) -> Path | None:
        """Model, optimizer, scaler, position and RNG from ``--resume`` (``auto``: the newest checkpoint that loads)."""
        resume, seed, info = self.cfg.run.resume, self.cfg.run.seed, self.info
        if resume == "auto":
            found = newest_loadable_on_every_rank(self.out_dir, info)
        else:
            found = (Path(resume), load_checkpoint(resume)) if resume else None
        if found is None:
            torch.manual_seed(seed + info.rank)  # different noise, masks and samples per rank
            return None
        path, ckpt = found
        saved = saved_config(path, ckpt)
        check_resume(path, saved, self.cfg)
        epoch, optim = int(ckpt["epoch"]), self.cfg.optim
        # Older checkpoints count micro-batches of their own batch size and world size.
        old_per_micro = saved.optim.batch_size * int(ckpt.get("world_size", 1))
        samples = int(ckpt.get("samples_in_pass", int(ckpt.get("batch_in_epoch", 0)) * old_per_micro))
        batch = resume_batch(path, samples, epoch, optim.batch_size, optim.accum_iter, info.world_size)
        self.model.load_state_dict(from_release_state_dict(self.model, ckpt["model"]))
        if "optimizer" in ckpt:
            self.optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        self.pos = Position(int(ckpt.get("step", 0)), epoch, batch)
        rngs = ckpt.get("rng") or []
        if len(rngs) == info.world_size:
            set_rng_state(rngs[info.rank])
        else:
            log.warning("checkpoint RNG states are for %d process(es), not %d: reseeding", len(rngs), info.world_size)
            _seed_everything(seed + info.rank + 1000 * self.pos.step)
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
        state = {
            "model": release_state_dict(self.model),
            "optimizer": self.optimizer.state_dict(),
            "epoch": pos.epoch,
            "scaler": self.scaler.state_dict(),
            "args": {"model": self.cfg.model.arch},
            "config": self.cfg.to_dict(),
            "model_config": self.cfg.model.to_dict(),
            "precision": self.precision,
            "step": pos.step,
            "batch_in_epoch": pos.batch,
            "samples_in_pass": pos.batch * self.cfg.optim.batch_size * self.info.world_size,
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
        prune_checkpoints(self.out_dir, self.cfg.run.keep_last)
        self.last_ckpt = path
        return path

    def micro_step(self, src: torch.Tensor, tgt: torch.Tensor, log_step: bool) -> torch.Tensor:
        """Forward and backward of one micro-batch; the gradient is synchronised on the last of a step only."""
        # (B, R, C, H, W) -> (B * R, C, H, W): the repeated samples are independent pairs.
        x_t = src.flatten(0, 1).to(self.device, non_blocking=True)
        x_tk = tgt.flatten(0, 1).to(self.device, non_blocking=True)
        accum = self.cfg.optim.accum_iter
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
            self.sums[COPY] += float(
                copy_frame_mse(x_t, out.target, self.cfg.model.patch_size, self.cfg.model.norm_pix_loss)
            )
        self.vis_batch = (x_t, x_tk)
        return parts

    def optimizer_step(self, lr: float, log_step: bool) -> None:
        """Reduce the step's sums over ranks, stop on a non-finite loss, apply the update, log, save."""
        optim, run, sums = self.cfg.optim, self.cfg.run, self.sums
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
        if optim.clip_grad is not None:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), optim.clip_grad)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        self.pos.step += 1
        step, sched = self.pos.step, self.sched

        now = time.perf_counter()
        rate = (step - self.start_step) * sched.pairs_per_step / max(now - self.t_start, 1e-9)
        self.record = {
            "step": step,
            "epoch": round(
                (self.pos.epoch + self.pos.batch / sched.micro_per_pass) * self.cfg.data.repeated_sampling, 4
            ),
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
        if self.info.is_main and run.vis_every and step % run.vis_every == 0:
            self._save_vis()
        if (run.save_every and step % run.save_every == 0) or step == sched.total_steps or stop:
            self.save()
        if stop:
            raise Interrupted(
                f"stopped by {self.stop_signal or 'a peer'} at step {step}; checkpoint {self.last_ckpt} written. "
                "Resume with the same command plus --resume auto"
            )

    def train_pass(self) -> None:
        """The rest of the current pass over the videos (from the position a checkpoint recorded)."""
        optim, sched, pos = self.cfg.optim, self.sched, self.pos
        accum, log_every = optim.accum_iter, self.cfg.run.log_every
        self.sampler.set_epoch(pos.epoch)
        self.sampler.skip = pos.batch * optim.batch_size
        self.loader_gen.manual_seed(self.cfg.run.seed + pos.epoch)
        lr = 0.0
        for src, tgt, failed in self.loader:
            if pos.batch >= sched.micro_per_pass or pos.step >= sched.total_steps:
                break
            first_micro = pos.batch % accum == 0
            log_step = (pos.step + 1) % log_every == 0 or pos.step + 1 == sched.total_steps or pos.step == 0
            if first_micro:
                lr = lr_at(pos.step, sched.total_steps, sched.warmup_steps, sched.base_lr, optim.min_lr)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
            self.skipped_reads += int(failed.sum())
            self.micro_step(src, tgt, log_step)
            if pos.batch % accum == 0:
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
            "num_workers": self.workers,
            "videos": len(self.index["videos"]),
            "skipped_in_index": len(self.index["skipped"]),
            "model_config": self.cfg.model.to_dict(),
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
            and self.cfg.run.vis_every
            and self.pos.step % self.cfg.run.vis_every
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


def train(cfg: TrainConfig) -> dict[str, Any]:
    """Pre-train RSP as ``cfg`` describes; returns the final record."""
    info = setup_distributed(cfg.run.device, cfg.run.dist_timeout)
    try:
        return Trainer(cfg, info).run()
    finally:
        if info.distributed and dist.is_initialized():
            dist.destroy_process_group()
