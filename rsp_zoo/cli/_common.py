"""Pieces shared by the ``rsp-zoo`` subcommands and ``rsp-zoo eval``: argument types, options, tables."""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from typing import Any


def format_table(
    rows: Sequence[Mapping[str, Any]], columns: Sequence[str], headers: Sequence[str] | None = None
) -> str:
    """A plain aligned text table (``list``, ``eval``): floats with 3 decimals, no trailing spaces.

    Args:
        rows: one mapping per row.
        columns: the keys to show, in order.
        headers: the header line (default: the column keys).
    """
    lines = [list(headers or columns)]
    lines += [[f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in columns] for r in rows]
    widths = [max(len(line[i]) for line in lines) for i in range(len(columns))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(line, widths, strict=True)).rstrip() for line in lines)


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {value}")
    return value


# The largest image side in pixels the command line takes: a ViT's patch count, position table and
# attention grow with its square (4096 px: 65536 patches of 16 px), and a far larger size only fails
# later, in an allocation.
MAX_IMAGE_SIDE = 4096


def image_side(text: str) -> int:
    """argparse type of an image size in pixels (``--img-size``, ``--short-side``): 1 to ``MAX_IMAGE_SIDE``."""
    value = positive_int(text)
    if value > MAX_IMAGE_SIDE:
        raise argparse.ArgumentTypeError(
            f"{value} px is too large: at most {MAX_IMAGE_SIDE} (the patch count grows with the square of the size)"
        )
    return value


def device_name(text: str) -> str:
    """argparse type of ``--device``: a torch device this machine has, checked before any work starts.

    Without it a typo or a missing GPU would surface as torch's RuntimeError (a traceback) after
    the model is built.
    """
    import torch

    try:
        device = torch.device(text)
    except RuntimeError:
        raise argparse.ArgumentTypeError(f"unknown device {text!r}: use cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise argparse.ArgumentTypeError(f"{text!r}: CUDA is not available on this machine; use --device cpu")
        if device.index is not None and device.index >= count:
            raise argparse.ArgumentTypeError(f"{text!r}: this machine has {count} CUDA device(s), cuda:0..{count - 1}")
    elif device.type == "mps":
        if not torch.backends.mps.is_available():
            raise argparse.ArgumentTypeError(f"{text!r}: MPS is not available on this machine; use --device cpu")
    elif device.type != "cpu":
        raise argparse.ArgumentTypeError(f"unsupported device {text!r}: use cpu, cuda, cuda:N or mps")
    return text


def add_weights_options(parser: argparse.ArgumentParser) -> None:
    """``--pretrained`` (the default) / ``--random-init``, stored as ``args.pretrained``."""
    weights = parser.add_mutually_exclusive_group()
    weights.add_argument(
        "--pretrained", dest="pretrained", action="store_true", default=True, help="use the verified weights (default)"
    )
    weights.add_argument(
        "--random-init", dest="pretrained", action="store_false", help="random weights, for testing the pipeline"
    )
