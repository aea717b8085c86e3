"""Training checkpoints: atomic writes, keep-last-N, and the state a bit-exact resume needs.

A checkpoint is ``torch.save`` of plain data only (tensors, numbers, strings, lists, dicts), so
``torch.load(weights_only=True)`` reads it. Keys: the release's ``model`` (release key layout),
``optimizer``, ``epoch``, ``scaler`` and ``args`` (``{"model": arch}``, where the release names
its architecture), plus ``config`` (``asdict`` of the run's :class:`~training.config.TrainConfig`),
``model_config`` (its model section, which ``rsp_zoo.load`` reads), ``step``, ``samples_in_pass``
(the position in the pass, in samples over all processes), ``world_size``, ``rng`` and ``format``.
"""

from __future__ import annotations

import logging
import random
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import TrainConfig
from .distributed import DistInfo, broadcast_from_main
from .zoo import CheckpointError, atomic_write

log = logging.getLogger(__name__)

FORMAT = "rsp-zoo-train-1"
_NAME = re.compile(r"^checkpoint-(\d+)\.pth$")


def checkpoint_path(output_dir: str | Path, step: int) -> Path:
    """The file name of step ``step``'s checkpoint: ``checkpoint-<8-digit step>.pth`` (sorts by step)."""
    return Path(output_dir) / f"checkpoint-{step:08d}.pth"


def save_checkpoint(path: str | Path, state: dict[str, Any]) -> Path:
    """Write ``state`` atomically (``rsp_zoo.data.atomic_write``: temporary file, fsync, rename).

    A crash at any moment leaves either the previous file or the complete new one under
    ``path``, never a truncated one (the temporary name starts with a dot and ends in ``.partial``).
    """
    return atomic_write(path, lambda handle: torch.save(state, handle))


def load_checkpoint(path: str | Path, mmap: bool = False) -> dict[str, Any]:
    """Load a checkpoint with ``weights_only=True`` (no code runs); CheckpointError when it is unusable.

    ``mmap=True`` maps the tensors instead of reading them: a cheap check that the file loads.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {str(path)!r} does not exist")
    size = path.stat().st_size
    if size == 0:
        raise CheckpointError(f"checkpoint {str(path)!r} is empty (0 bytes): its write was cut off")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except Exception as err:  # a truncated or foreign file: name it, with the fix
        reason = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"cannot load checkpoint {str(path)!r} ({size} bytes) with weights_only=True: {reason}. "
            "Is it a complete training checkpoint written by training/pretrain.py (or the authors' release)?"
        ) from err
    if not isinstance(state, dict) or "model" not in state:
        raise CheckpointError(f"checkpoint {str(path)!r} has no 'model' entry")
    return state


def saved_config(path: str | Path, state: dict[str, Any]) -> TrainConfig:
    """The run's config a checkpoint records: its ``config``, or an older trainer's ``args`` and ``model_config``."""
    try:
        if "config" in state:
            return TrainConfig.from_dict(state["config"])
        if isinstance(state.get("args"), dict) and isinstance(state.get("model_config"), dict):
            return TrainConfig.from_flat(state["args"], state["model_config"])
    except (ValueError, TypeError) as err:
        raise CheckpointError(f"checkpoint {str(path)!r} records a config this version cannot read: {err}") from None
    raise CheckpointError(
        f"checkpoint {str(path)!r} records no training config: it was not written by training/pretrain.py "
        "(import the authors' release with `rsp-zoo import NAME FILE`, or start a new --output_dir)"
    )


def list_checkpoints(output_dir: str | Path) -> list[Path]:
    """The step-numbered checkpoints in ``output_dir``, oldest first."""
    folder = Path(output_dir)
    if not folder.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found)]


def latest_checkpoint(output_dir: str | Path) -> Path | None:
    """The newest step-numbered checkpoint in ``output_dir``, or None (what ``--resume auto`` picks)."""
    found = list_checkpoints(output_dir)
    return found[-1] if found else None


def newest_loadable(output_dir: str | Path) -> tuple[Path, dict[str, Any]] | None:
    """The newest checkpoint in ``output_dir`` that loads, and its state (what ``--resume auto`` picks).

    Unloadable newer ones (a truncated copy, a disk that filled up) are passed over with a warning.
    """
    for path in reversed(list_checkpoints(output_dir)):
        try:
            return path, load_checkpoint(path)
        except CheckpointError as err:
            log.warning("passing over %s: %s", path.name, err)
    return None


def newest_loadable_on_every_rank(output_dir: str | Path, info: DistInfo) -> tuple[Path, dict[str, Any]] | None:
    """:func:`newest_loadable` as the main rank sees it, loaded by every rank.

    Each rank choosing for itself could resume from different steps, e.g. when one rank's read of the
    newest file fails and another's does not.
    """
    found = newest_loadable(output_dir) if info.is_main else None
    path = broadcast_from_main(str(found[0]) if found else None, info)
    if found is None and path is not None:
        found = Path(path), load_checkpoint(path)
    return found


def remove_partials(output_dir: str | Path) -> list[Path]:
    """Delete the temporary files of checkpoint writes that were killed (``.checkpoint-*.partial``)."""
    folder = Path(output_dir)
    found = sorted(folder.glob(".checkpoint-*.partial")) if folder.is_dir() else []
    for path in found:
        path.unlink(missing_ok=True)
    return found


def prune_checkpoints(output_dir: str | Path, keep_last: int) -> list[Path]:
    """Delete all but the newest ``keep_last`` checkpoints that load (0 keeps all); returns the deleted paths.

    Only files that load are counted and deleted: an empty or cut file is reported and left alone,
    so it can never push the newest loadable checkpoint out (``--resume auto`` passes over it).
    """
    if keep_last <= 0:
        return []
    loadable = []
    for path in reversed(list_checkpoints(output_dir)):
        try:
            load_checkpoint(path, mmap=True)
        except CheckpointError as err:
            log.warning("not counting %s towards --keep_last (left in place): %s", path.name, err)
            continue
        loadable.append(path)
    doomed = loadable[keep_last:][::-1]  # oldest first
    for path in doomed:
        path.unlink(missing_ok=True)
    return doomed


def rng_state() -> dict[str, Any]:
    """The Python, NumPy and torch (CPU and CUDA) generator states, as plain data."""
    np_state = np.random.get_state()
    state = {
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": {
            "keys": torch.from_numpy(np_state[1].astype(np.int64)),
            "pos": int(np_state[2]),
            "has_gauss": int(np_state[3]),
            "cached_gaussian": float(np_state[4]),
        },
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    np.random.set_state(
        ("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])
