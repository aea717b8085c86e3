"""The training loop: torchrun DDP, accumulation, mixed precision, schedule, logging, checkpoints.

:func:`train` builds a :class:`Trainer` and runs it: set up the process group from torchrun's
environment, index the videos, build the model and AdamW, resume if asked, then loop over passes
(:meth:`Trainer.train_pass`) of micro-batches (:meth:`Trainer.micro_step`), every ``accum_iter`` of
them one optimizer step (:meth:`Trainer.optimizer_step`), which reads top to bottom: reduce the
step's sums over processes, check they are finite, clip, step, log, save, stop.

Names: an *epoch* is an effective epoch, as the paper's and ``--epochs`` count them (``log.jsonl``'s
and the checkpoint's ``epoch``); a *pass* is one pass of the sampler over the video list, which
draws ``repeated_sampling`` pairs per video and so counts that many epochs.
Rank 0 alone writes files. Ctrl-C or SIGTERM finishes the current step, writes a checkpoint and stops.
"""

from __future__ import annotations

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

from .checkpoint import (
    FORMAT,
    Position,
    check_resume,
    checkpoint_path,
    load_checkpoint,
    newest_loadable_on_every_rank,
    prune_checkpoints,
    remove_partials,
    resume_batch,
    rng_state,
    save_checkpoint,
    saved_config,
    saved_position,
    saved_rng_states,
    set_rng_state,
)
from .config import TrainConfig
from .data import build_loader, default_workers
from .distributed import DistInfo, gather_objects, param_checksum, setup_cpu_process, setup_distributed
from .errors import Interrupted, NonFiniteLossError, TrainingError
from .init_from import init_model
from .model import RSP, adamw, from_release_state_dict, fused_attention_pays, release_state_dict
from .objectives import copy_frame_mse
from .precision import autocast, training_precision
from .reporting import Reporter
from .schedule import lr_at, make_schedule
from .visualize import save_prediction_grid

log = logging.getLogger("rsp.train")

PARTS = ("loss", "loss_post", "kl_loss", "kl_value", "mae_loss")  # the fields of RSP's output that are logged


@dataclass
class StepSums:
    """What one optimizer step adds up over its micro-batches, on one process until :meth:`all_reduce`."""

    loss: float = 0.0  # the loss parts: means over the step's micro-batches
    loss_post: float = 0.0
    kl_loss: float = 0.0
    kl_value: float = 0.0
    mae_loss: float = 0.0
    loss_prior: float = 0.0  # monitoring, on logging steps: a prior sample's frame error (0: not measured)
    loss_copy: float = 0.0  # ... and that of copying the current frame
    nonfinite: float = 0.0  # micro-batches whose loss was NaN or infinite
    stop: float = 0.0  # processes asked to stop (Ctrl-C, SIGTERM)

    def all_reduce(self, info: DistInfo) -> StepSums:
        """The sums over every process: means of the losses, totals of the two counts.

        Packed into one float64 tensor for one all-reduce (on the process group's device: NCCL reduces CUDA tensors).
        """
        if not info.distributed:
            return self
        names = [f.name for f in fields(self)]
        packed = torch.tensor([getattr(self, n) for n in names], dtype=torch.float64, device=info.device)
        dist.all_reduce(packed)
        total = dict(zip(names, packed.tolist(), strict=True))
        counts = {"nonfinite", "stop"}
        return StepSums(**{n: v if n in counts else v / info.world_size for n, v in total.items()})

    def parts(self) -> dict[str, float]:
        return {n: getattr(self, n) for n in PARTS}


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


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
        found = self._checkpoint_to_resume()
        # --init_from: the source's weights, then a new optimiser, schedule and step count; a run that
        # has its own checkpoints (restarted with --resume auto, e.g. by torchrun) continues them instead.
        self.init = init_model(self.model, cfg.run.init_from, info.is_main) if cfg.run.init_from and not found else None
        self.fused_attn = cfg.model.fused_attn and fused_attention_pays(self.device, self.precision)  # speed only
        self.model.set_fused_attention(self.fused_attn)
        self.loader, self.sampler, self.loader_gen, self.index = build_loader(cfg, self.workers, info, self.out_dir)
        self.sched = make_schedule(cfg, self.sampler.num_samples, info, len(self.index["videos"]))
        self.optimizer = adamw(self.model, self.sched.base_lr, cfg.optim.weight_decay)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=self.precision == "fp16")
        self.pos = Position(pass_index=cfg.optim.start_pass)
        self.last_ckpt = self._resume(found)
        device_ids = [self.device.index] if self.device.type == "cuda" else None
        self.ddp = (
            DistributedDataParallel(self.model, device_ids=device_ids, broadcast_buffers=False)
            if info.distributed
            else self.model
        )
        self.reporter = Reporter(cfg.run, self.sched.total_steps, self.pos.step, info.is_main)
        self.sums = StepSums()
        self.stop_signal: str | None = None  # set by SIGINT (Ctrl-C) or SIGTERM (torchrun, schedulers)
        self.skipped_reads = 0
        self.record: dict[str, Any] = {}
        self.vis_batch: tuple[torch.Tensor, torch.Tensor] | None = None
        self.t_start = self.t_last = time.perf_counter()
        self.start_step = self.pos.step

    def _checkpoint_to_resume(self) -> tuple[Path, dict[str, Any]] | None:
        """``--resume``'s checkpoint, loaded (``auto``: the newest one that loads), or None."""
        resume = self.cfg.run.resume
        if resume == "auto":
            return newest_loadable_on_every_rank(self.out_dir, self.info)
        return (Path(resume), load_checkpoint(resume)) if resume else None

    def _resume(self, found: tuple[Path, dict[str, Any]] | None) -> Path | None:
        """Model, optimizer, scaler, position and RNG from the checkpoint found, if any."""
        seed, info = self.cfg.run.seed, self.info
        if found is None:
            torch.manual_seed(seed + info.rank)  # different noise, masks and samples per rank
            return None
        path, ckpt = found
        saved = saved_config(path, ckpt)
        check_resume(path, saved, self.cfg)
        # Every field read is checked first: a damaged one is one line naming it, not a traceback.
        step, pass_index, samples = saved_position(path, ckpt, saved)
        rngs = saved_rng_states(path, ckpt)
        optim = self.cfg.optim
        micro = resume_batch(path, samples, pass_index, optim.batch_size, optim.accum_iter, info.world_size)
        self.model.load_state_dict(from_release_state_dict(self.model, ckpt["model"]))
        if "optimizer" in ckpt:
            self.optimizer.load_state_dict(ckpt["optimizer"])
        if ckpt.get("scaler"):
            self.scaler.load_state_dict(ckpt["scaler"])
        self.pos = Position(step, pass_index, micro)
        self.init = ckpt.get("init")  # what the run started from, for its later checkpoints' stage log
        if len(rngs) == info.world_size:
            set_rng_state(rngs[info.rank])
        else:
            log.warning("checkpoint RNG states are for %d process(es), not %d: reseeding", len(rngs), info.world_size)
            _seed_everything(seed + info.rank + 1000 * step)
        if info.is_main:
            log.info("resumed from %s at step %d (pass %d, micro-batch %d)", path, step, pass_index, micro)
            if self.cfg.run.init_from:  # a restarted continuation: its start was the source's
                log.info("--init_from %s applies to a run's start only: this run goes on", self.cfg.run.init_from)
        return path

    @property
    def resume_hint(self) -> str:
        """How to go on from this run's checkpoints (with --init_from too: a run's own checkpoints win)."""
        return "the same command plus --resume auto"

    def save(self) -> Path | None:
        """Checkpoint the current position (every rank calls it: the RNG states are gathered)."""
        pos, sched, cfg = copy.copy(self.pos), self.sched, self.cfg
        if pos.micro >= sched.micro_per_pass:  # a finished pass: the start of the next
            pos.pass_index, pos.micro = pos.pass_index + 1, 0
        rngs = gather_objects(rng_state(), self.info)
        if not self.info.is_main:
            return None
        state = {
            # The release's keys, then the run's config and position (training/checkpoint.py).
            "model": release_state_dict(self.model),
            "optimizer": self.optimizer.state_dict(),
            "epoch": pos.epoch(sched.micro_per_pass, cfg.data.repeated_sampling),
            "scaler": self.scaler.state_dict(),
            "args": {"model": cfg.model.arch},
            "config": cfg.to_dict(),
            "model_config": cfg.model.to_dict(),
            "precision": self.precision,
            "step": pos.step,
            "pass": pos.pass_index,
            "samples_in_pass": pos.micro * cfg.optim.batch_size * self.info.world_size,
            "total_steps": sched.total_steps,
            "world_size": self.info.world_size,
            "rng": rngs,
            "format": FORMAT,
        }
        if self.init:
            state["init"] = self.init
        try:
            path = save_checkpoint(checkpoint_path(self.out_dir, pos.step), state)
        except (OSError, RuntimeError) as err:  # torch.save reports a failed write as RuntimeError
            reason = getattr(err, "strerror", None) or str(err).strip().splitlines()[0]
            previous = f"the previous checkpoint {self.last_ckpt} is intact" if self.last_ckpt else "none was saved yet"
            raise TrainingError(
                f"cannot write the step-{pos.step} checkpoint in {self.out_dir.resolve()}: {reason}; {previous}. "
                f"Free space there (or lower --keep_last), then rerun {self.resume_hint}"
            ) from err
        prune_checkpoints(self.out_dir, cfg.run.keep_last)
        self.last_ckpt = path
        return path

    def micro_step(self, src: torch.Tensor, tgt: torch.Tensor, log_step: bool) -> None:
        """Forward and backward of one micro-batch, added to the step's sums; the gradient is synchronised on the
        step's last micro-batch only."""
        # (B, R, C, H, W) -> (B * R, C, H, W): the repeated samples are independent pairs.
        x_t = src.flatten(0, 1).to(self.device, non_blocking=True)
        x_tk = tgt.flatten(0, 1).to(self.device, non_blocking=True)
        accum, sums = self.cfg.optim.accum_iter, self.sums
        last_micro = self.pos.micro % accum == accum - 1
        sync = contextlib.nullcontext() if last_micro or not self.info.distributed else self.ddp.no_sync()
        with sync:
            with autocast(self.precision, self.device):
                out = self.ddp(x_t, x_tk)
            self.scaler.scale(out.loss / accum).backward()
        self.pos.micro += 1
        parts = torch.stack([getattr(out, n).detach().float() for n in PARTS]).double().cpu()  # (len(PARTS),)
        for name, value in zip(PARTS, (parts / accum).tolist(), strict=True):
            setattr(sums, name, getattr(sums, name) + value)
        sums.nonfinite += float(not torch.isfinite(parts).all())
        if log_step and last_micro:
            with autocast(self.precision, self.device):
                prior = self.model.decode_prior(out)  # monitoring only, on logging steps
            if prior is not None:
                sums.loss_prior += float(prior[1])
            patch, norm_pix = self.cfg.model.patch_size, self.cfg.model.norm_pix_loss
            sums.loss_copy += float(copy_frame_mse(x_t, out.target, patch, norm_pix))
        self.vis_batch = (x_t, x_tk)

    def optimizer_step(self, lr: float, log_step: bool) -> None:
        """One optimizer step, after its micro-batches: reduce, check, clip, step, log, save, stop."""
        optim, run = self.cfg.optim, self.cfg.run
        # Reduce: every rank sees the same losses and the same stop request (so all stop at this step).
        self.sums.stop = float(self.stop_signal is not None)
        sums, self.sums = self.sums.all_reduce(self.info), StepSums()
        # Check: a non-finite loss stops the run before the update is applied.
        if sums.nonfinite > 0:
            raise NonFiniteLossError(
                f"the loss is not finite at step {self.pos.step} ({sums.parts()}); stopped before applying it. "
                f"The last good checkpoint is {self.last_ckpt or 'none (none saved yet)'}. "
                "Try a lower --blr, --clip_grad 1.0, or --precision fp32, then --resume it."
            )
        # Clip and step (the scaler unscales fp16 gradients first; a no-op otherwise).
        if optim.clip_grad is not None:
            self.scaler.unscale_(self.optimizer)
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), optim.clip_grad)
        self.scaler.step(self.optimizer)
        self.scaler.update()
        self.optimizer.zero_grad(set_to_none=True)
        self.pos.step += 1
        step = self.pos.step
        # Log: log.jsonl every step, the console on logging steps; the picture every --vis_every.
        self.log(sums, lr, log_step)
        if self.info.is_main and run.vis_every and step % run.vis_every == 0:
            self._save_vis()
        # Save: every --save_every, at the end, and before stopping.
        if (run.save_every and step % run.save_every == 0) or step == self.sched.total_steps or sums.stop:
            self.save()
        # Stop when any process was asked to.
        if sums.stop:
            raise Interrupted(
                f"stopped by {self.stop_signal or 'a peer'} at step {step}; checkpoint {self.last_ckpt} written. "
                f"Resume with {self.resume_hint}"
            )

    def log(self, sums: StepSums, lr: float, log_step: bool) -> None:
        """The step's record: to log.jsonl (and TensorBoard), and to the console on logging steps."""
        now, step, sched = time.perf_counter(), self.pos.step, self.sched
        rate = (step - self.start_step) * sched.pairs_per_step / max(now - self.t_start, 1e-9)
        self.record = {
            "step": step,
            "epoch": self.pos.epoch(sched.micro_per_pass, self.cfg.data.repeated_sampling),
            **sums.parts(),
            "lr": lr,
            "pairs_per_s": round(rate, 3),
            "step_s": round(now - self.t_last, 4),
            "eta_s": round((sched.total_steps - step) * sched.pairs_per_step / max(rate, 1e-9), 1),
            "skipped_reads": self.skipped_reads,
        }
        if log_step and sums.loss_prior > 0:
            self.record["loss_prior"] = sums.loss_prior
        if log_step and sums.loss_copy > 0:
            self.record["loss_copy"] = sums.loss_copy
        self.t_last = now
        self.reporter.write(self.record, console=log_step)

    def train_pass(self) -> None:
        """The rest of the pass in progress over the videos (from the position a checkpoint recorded)."""
        optim, sched, pos = self.cfg.optim, self.sched, self.pos
        accum, log_every = optim.accum_iter, self.cfg.run.log_every
        self.sampler.set_epoch(pos.pass_index)  # torch's sampler calls a pass an epoch
        self.sampler.skip = pos.micro * optim.batch_size
        self.loader_gen.manual_seed(self.cfg.run.seed + pos.pass_index)
        lr = 0.0
        for src, tgt, failed in self.loader:
            if pos.micro >= sched.micro_per_pass or pos.step >= sched.total_steps:
                break
            log_step = (pos.step + 1) % log_every == 0 or pos.step + 1 == sched.total_steps or pos.step == 0
            if pos.micro % accum == 0:  # a step's first micro-batch
                lr = lr_at(pos.step, sched.total_steps, sched.warmup_steps, sched.base_lr, optim.min_lr)
                for group in self.optimizer.param_groups:
                    group["lr"] = lr
            self.skipped_reads += int(failed.sum())
            self.micro_step(src, tgt, log_step)
            if pos.micro % accum == 0:  # ... and its last
                self.optimizer_step(lr, log_step)
        if pos.micro >= sched.micro_per_pass:
            pos.pass_index, pos.micro = pos.pass_index + 1, 0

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
            **({"init_from": {k: self.init[k] for k in ("spec", "sha256", "parts")}} if self.init else {}),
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
        vis_every = self.cfg.run.vis_every
        if self.info.is_main and self.vis_batch is not None and vis_every and self.pos.step % vis_every:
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
