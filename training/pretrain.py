"""Pre-train RSP on a folder tree of videos: ``python training/pretrain.py --data_path DIR ...``.

The authors' command line works unchanged, under torchrun too (their flags, spellings and
defaults; ``--norm_pix_loss`` is off unless given, as in their parser)::

    torchrun --nproc_per_node 8 training/pretrain.py --batch_size 48 --accum_iter 4 \\
        --model rsp_vit_small_patch16 --epochs 400 --warmup_epochs 40 --data_path K400/train \\
        --log_dir out --output_dir out --norm_pix_loss --repeated_sampling 2

and a short CPU run (docs/training.md says how long it takes)::

    python -m training.preresize clips clips128 --short_side 128
    python training/pretrain.py --model rsp_vit_tiny_patch16 --data_path clips128 --input_size 112 \\
        --batch_size 4 --lr 5e-4 --max_steps 200 --norm_pix_loss --device cpu --output_dir out/tiny

``python -m training.pretrain`` runs the same. Every flag is generated from a field of
:class:`training.config.TrainConfig`; ``--config FILE`` (YAML or JSON, the layout
``--print-config`` prints) sets any of them, and the flags given override the file.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import Field
from pathlib import Path
from typing import Any

if not __package__:  # `python training/pretrain.py`: the checkout is not on sys.path then
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from training.config import ARCH_FIELDS, SECTIONS, TrainConfig, config_fields
from training.fields import flags_of, load_config_file
from training.zoo import RspZooError

GROUPS = {
    "model": "model, objective and ablations (paper sections 3 and 4.4)",
    "data": "data",
    "optim": "batch, schedule and optimizer",
    "run": "run, speed and outputs",
}
# The authors' launcher flags, accepted so their scripts run; torchrun's environment is what is used
# (``--ratio`` is their label-file subset: every video is used).
LAUNCHER_FLAGS: tuple[tuple[tuple[str, ...], type | None], ...] = (
    (("--world_size",), int),
    (("--local_rank", "--local-rank"), int),
    (("--dist_on_itp",), None),
    (("--dist_url",), str),
    (("--ratio",), str),
)


def add_flag(group: argparse._ArgumentGroup, section: str, f: Field, default: Any) -> None:
    """The flag of one config field, from its metadata. Its parsed value is None unless given, so a
    ``--config`` file can fill what the command line leaves out."""
    meta, names, dest = f.metadata, flags_of(f), f"{section}.{f.name}"
    shown = "the architecture's" if section == "model" and f.name in ARCH_FIELDS else default
    help_text = meta["help"] if default in (None, "") else f"{meta['help']} (default: {shown})"
    if meta["kind"] is bool:
        # A flag already spelled as a negation (--no_progress) only switches on: no --no-no_progress.
        action = "store_true" if names[0].startswith("--no_") else argparse.BooleanOptionalAction
        group.add_argument(*names, dest=dest, action=action, default=None, help=help_text)
        for negative in meta["negative"]:  # the authors' bare spelling, e.g. --no_pin_mem
            group.add_argument(negative, dest=dest, action="store_false", default=None, help=argparse.SUPPRESS)
        return
    metavar = None if meta["choices"] else names[0][2:].upper()
    group.add_argument(
        *names, dest=dest, type=meta["kind"], default=None, choices=meta["choices"], metavar=metavar, help=help_text
    )


def get_args_parser() -> argparse.ArgumentParser:
    """The authors' flags (same names, spellings and defaults) plus ours; ``--help`` explains each."""
    p = argparse.ArgumentParser(
        "pretrain.py",
        description="Pre-train RSP (stochastic frame prediction + MAE) on videos. Defaults are the authors'.",
    )
    p.add_argument("--config", default=None, metavar="FILE", help="YAML or JSON config (the flags given override it)")
    p.add_argument("--print-config", "--print_config", action="store_true", help="print the resolved config and exit")
    defaults = TrainConfig()
    groups = {section: p.add_argument_group(title) for section, title in GROUPS.items()}
    for section, f in config_fields():
        add_flag(groups[section], section, f, getattr(getattr(defaults, section), f.name))
    for names, kind in LAUNCHER_FLAGS:
        action = {"action": "store_true"} if kind is None else {"type": kind}
        p.add_argument(*names, dest=f"launcher.{names[0][2:]}", help=argparse.SUPPRESS, **action)
    return p


def parse_config(argv: list[str] | None = None) -> tuple[TrainConfig, bool]:
    """The config ``argv`` describes: the defaults, then the ``--config`` file, then the flags given;
    and whether ``--print-config`` was given."""
    ns = get_args_parser().parse_args(argv)
    layered = load_config_file(ns.config) if ns.config else {}
    for dest, value in vars(ns).items():
        section, _, name = dest.partition(".")
        if section in SECTIONS and value is not None:
            layered.setdefault(section, {})[name] = value
    return TrainConfig.from_dict(layered), ns.print_config


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse ``argv`` and train; returns the final log record (errors propagate, see :func:`cli`).

    With ``--print-config`` it prints the config instead (JSON, which is also YAML) and returns it.
    """
    cfg, print_only = parse_config(argv)
    if print_only:
        print(json.dumps(cfg.to_dict(), indent=2))
        return cfg.to_dict()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from training.loop import train

    return train(cfg)


def cli(argv: list[str] | None = None) -> int:
    """:func:`main` for the command line: a failure is one ``pretrain.py: error:`` line, no traceback."""
    from training.errors import Interrupted, TrainingError

    try:
        main(argv)
    except Interrupted as err:
        print(f"pretrain.py: {err}", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("pretrain.py: interrupted before the first step; nothing was saved", file=sys.stderr)
        return 130
    # A bad flag or config, bad data, a full disk, a diverged run.
    except (ValueError, OSError, RspZooError, TrainingError) as err:
        print(f"pretrain.py: error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(cli())
