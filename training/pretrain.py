"""Pre-train RSP on a folder tree of videos: ``python training/pretrain.py --data_path DIR ...``.

The authors' command line works unchanged, under torchrun too (their flags, spellings and
defaults; ``--norm_pix_loss`` is off unless given, as in their parser)::

    torchrun --nproc_per_node 8 training/pretrain.py --batch_size 48 --accum_iter 4 \\
        --model rsp_vit_small_patch16 --epochs 400 --warmup_epochs 40 --data_path K400/train \\
        --log_dir out --output_dir out --norm_pix_loss --repeated_sampling 2

and a short CPU run (README.md, Training, says how long it takes)::

    python training/preresize.py clips clips128 --short_side 128
    python training/pretrain.py --model rsp_vit_tiny_patch16 --data_path clips128 --input_size 112 \\
        --batch_size 4 --lr 5e-4 --max_steps 200 --norm_pix_loss --device cpu --output_dir out/tiny

``python -m training.pretrain`` runs the same. The model flags are generated from
:class:`training.config.ModelConfig`'s fields.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Any

if not __package__:  # `python training/pretrain.py`: the checkout is not on sys.path then
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rsp_zoo.errors import RspZooError
from rsp_zoo.runtime import TRAINING_PRECISIONS
from training.config import ARCHS, ModelConfig

# Where the authors' parser default differs from the paper's recipe (ModelConfig): their README
# command passes --norm_pix_loss, the bare flag default is off.
AUTHORS_DEFAULTS: dict[str, Any] = {"arch": "rsp_vit_small_patch16", "norm_pix_loss": False}
# Filled in by the architecture (``ARCHS``) when the flag is not given.
ARCH_FIELDS = frozenset(k for _, kwargs in ARCHS.values() for k in kwargs)


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows defaults, except ``None`` ones (those flags say in their help what they fall back to)."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        return action.help if action.default is None else super()._get_help_string(action)


def default_workers() -> int:
    """Loader processes: the authors' 6, but never more than the cores left beside the training process."""
    return max(0, min(6, (os.cpu_count() or 1) - 1))


def add_model_flags(group: argparse._ArgumentGroup) -> None:
    """One flag per :class:`ModelConfig` field, from its metadata (spellings, help, choices)."""
    for f in fields(ModelConfig):
        meta = f.metadata
        names = meta["flags"] or (f"--{f.name}",)
        default = AUTHORS_DEFAULTS.get(f.name)  # None: the architecture's, then the dataclass default
        fallback = "the architecture's" if f.name in ARCH_FIELDS else f.default
        help_text = meta["help"] if f.name in AUTHORS_DEFAULTS else f"{meta['help']} (default: {fallback})"
        if f.default is not MISSING and isinstance(f.default, bool):
            group.add_argument(
                *names, dest=f.name, action=argparse.BooleanOptionalAction, default=default, help=help_text
            )
        else:
            kind, metavar = type(f.default), None if meta["choices"] else names[0][2:].upper()
            group.add_argument(
                *names,
                dest=f.name,
                type=kind,
                default=default,
                choices=meta["choices"],
                metavar=metavar,
                help=help_text,
            )


def get_args_parser() -> argparse.ArgumentParser:
    """The authors' flags (same names, spellings and defaults) plus ours; ``--help`` explains each."""
    p = argparse.ArgumentParser(
        "pretrain.py",
        description="Pre-train RSP (stochastic frame prediction + MAE) on videos. Defaults are the authors'.",
        formatter_class=_HelpFormatter,
    )
    g = p.add_argument_group("batch and schedule")
    g.add_argument("--batch_size", type=int, default=64, help="videos per process per iteration")
    g.add_argument(
        "--accum_iter", type=int, default=1, help="gradient accumulation (total batch = batch x accum x GPUs)"
    )
    g.add_argument("--epochs", type=int, default=400, help="effective epochs (a pass counts repeated_sampling)")
    g.add_argument("--warmup_epochs", type=int, default=40, help="effective epochs of linear warmup")
    g.add_argument(
        "--max_steps",
        type=int,
        default=None,
        help="stop after this many optimizer steps; warmup and cosine schedule are fit to this length",
    )
    g.add_argument("--warmup_steps", type=int, default=None, help="warmup in optimizer steps (overrides epochs)")
    g.add_argument("--start_epoch", type=int, default=0, help="first pass when not resuming")

    add_model_flags(p.add_argument_group("model, objective and ablations (paper sections 3 and 4.4)"))
    g = p.add_argument_group("data")
    g.add_argument("--data_path", required=True, help="folder tree of videos (mp4, webm, avi, mkv, mov)")
    g.add_argument("--index_file", default=None, help="JSON video index (default: OUTPUT_DIR/video_index.json)")
    g.add_argument("--repeated_sampling", type=int, default=2, help="pairs drawn per video read")
    g.add_argument("--min_distance", type=int, default=4, help="smallest frame gap k")
    g.add_argument("--max_distance", type=int, default=48, help="largest frame gap k")
    g.add_argument("--min_crop_scale", type=float, default=0.5, help="random-resized-crop smallest area share")
    g.add_argument("--independent_aug", action="store_true", help="ablation: a different crop and flip per frame")
    g.add_argument(
        "--num_workers",
        type=int,
        default=default_workers(),
        help="loader processes per training process (cores - 1, at most 6)",
    )
    g.add_argument("--prefetch_factor", type=int, default=2, help="batches each loader process reads ahead")
    g.add_argument("--pin_mem", action="store_true", help="pin CPU memory for GPU copies")
    g.add_argument("--no_pin_mem", action="store_false", dest="pin_mem", help="do not pin CPU memory")
    p.set_defaults(pin_mem=True)

    g = p.add_argument_group("optimizer")
    g.add_argument("--weight_decay", type=float, default=0.05, help="AdamW weight decay (not on biases/norms)")
    g.add_argument("--lr", type=float, default=None, help="absolute learning rate (default: blr x total batch / 256)")
    g.add_argument("--blr", type=float, default=1.5e-4, help="base learning rate")
    g.add_argument("--min_lr", type=float, default=0.0, help="lower bound of the cosine schedule")
    g.add_argument("--clip_grad", type=float, default=None, help="clip the gradient norm to this value")

    g = p.add_argument_group("run, speed and outputs")
    g.add_argument("--device", default="cuda", help="cuda, cuda:N, cpu or auto")
    g.add_argument(
        "--precision",
        default="auto",
        choices=TRAINING_PRECISIONS,
        help="auto: bf16 (or fp16 + grad scaler) on GPU; on CPU bf16 with AMX / AVX512-BF16, else fp32",
    )
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--output_dir", default="./output_dir", help="checkpoints, log.jsonl, vis/ (rank 0 writes)")
    g.add_argument("--log_dir", default=None, help="TensorBoard folder (when tensorboard is installed)")
    g.add_argument(
        "--resume", default="", help="checkpoint to resume from, or 'auto' for OUTPUT_DIR's newest intact one"
    )
    g.add_argument(
        "--save_every", type=int, default=1000, help="checkpoint every N steps (and at the end and on Ctrl-C)"
    )
    g.add_argument("--keep_last", type=int, default=3, help="checkpoints to keep (0 = all)")
    g.add_argument("--log_every", type=int, default=20, help="decode a prior sample and print every N steps")
    g.add_argument("--vis_every", type=int, default=1000, help="PNG prediction grid every N steps and at the end")
    g.add_argument("--no_progress", action="store_true", help="no progress bar (lines at log steps instead)")
    g.add_argument(
        "--dist_timeout", type=float, default=600.0, help="seconds a process waits for its peers before it fails"
    )
    # Accepted for the authors' launch scripts; torchrun's environment is what is used.
    g.add_argument("--world_size", type=int, default=1, help=argparse.SUPPRESS)
    g.add_argument("--local_rank", "--local-rank", type=int, default=-1, help=argparse.SUPPRESS)
    g.add_argument("--dist_on_itp", action="store_true", help=argparse.SUPPRESS)
    g.add_argument("--dist_url", default="env://", help=argparse.SUPPRESS)
    g.add_argument("--ratio", default="1.0", help=argparse.SUPPRESS)  # their label-file subset; every video is used
    return p


def main(argv: list[str] | None = None) -> dict:
    """Parse ``argv`` and train; returns the final log record (errors propagate, see :func:`cli`)."""
    args = get_args_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from training.loop import train

    return train(args)


def cli(argv: list[str] | None = None) -> int:
    """:func:`main` for the command line: a failure is one ``pretrain.py: error:`` line, no traceback."""
    from training.loop import Interrupted, TrainingError

    try:
        main(argv)
    except Interrupted as err:
        print(f"pretrain.py: {err}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("pretrain.py: interrupted before the first step; nothing was saved", file=sys.stderr)
        return 130
    except (ValueError, RspZooError, TrainingError) as err:  # a bad flag, bad data, a full disk, a diverged run
        print(f"pretrain.py: error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(cli())
