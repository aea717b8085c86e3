"""Training checkpoints: atomic writes, keep-last-N, and the state a bit-exact resume needs.

A checkpoint is ``torch.save`` of plain data only (tensors, numbers, strings, lists, dicts), so
``torch.load(weights_only=True)`` reads it. Keys: the release's ``model`` (release key layout),
``optimizer``, ``epoch`` (effective epochs done, as ``log.jsonl``'s), ``scaler`` and ``args``
(``{"model": arch}``, where the release names its architecture), plus ``config`` (``asdict`` of the
run's :class:`~training.config.TrainConfig`), ``model_config`` (its model section, which
``rsp_zoo.load`` reads), ``precision``, the position (``step``; ``pass``, the pass over the videos in
progress; ``samples_in_pass``, the samples of it consumed over all processes), ``total_steps``,
``world_size``, ``rng`` and ``format``, and ``init`` in a run started with ``--init_from`` (what it started
from: ``training/init_from.py``).

Layout 1 (``format`` ``rsp-zoo-train-1``) stored the pass as ``epoch``, and before
``samples_in_pass`` the micro-batches of its own batch size and world size as ``batch_in_epoch``:
:func:`saved_position` reads both layouts. Resuming checks every field it reads and names the bad one.
"""

from __future__ import annotations

import logging
import math
import random
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import FIXED, WARN, TrainConfig, resume_differences
from .distributed import DistInfo, broadcast_from_main
from .errors import TrainingError
from .zoo import CheckpointError, atomic_write

log = logging.getLogger(__name__)

FORMAT = "rsp-zoo-train-2"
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


# ----------------------------------------------------------------------------------------------
# Resuming: where the run was, checked field by field


@dataclass
class Position:
    """Where a run is: optimizer steps done, the pass over the videos in progress, its micro-batches consumed."""

    step: int = 0
    pass_index: int = 0  # from 0; ``--epochs`` counts effective epochs, ``repeated_sampling`` a pass
    micro: int = 0  # micro-batches of this pass each process consumed

    def epoch(self, micro_per_pass: int, repeated_sampling: int) -> float:
        """Effective epochs done (``log.jsonl``'s ``epoch``): passes, and the share of this one, x pairs per read."""
        return round((self.pass_index + self.micro / micro_per_pass) * repeated_sampling, 4)


_MISSING = object()


def _count(
    path: str | Path, state: dict[str, Any], key: str, low: int, default: Any = _MISSING, whole: bool = True
) -> Any:
    """``state[key]`` as a whole number (``whole=False``: a finite number) ``>= low``; CheckpointError naming the
    field and the file otherwise."""
    value = state.get(key, default)
    if value is _MISSING:
        raise CheckpointError(
            f"checkpoint {str(path)!r} has no {key!r} entry: it was not written whole by training/pretrain.py; "
            "resume from another checkpoint (--resume FILE) or start a new --output_dir"
        )
    kinds = int if whole else (int, float)
    if isinstance(value, bool) or not isinstance(value, kinds) or not (whole or math.isfinite(value)) or value < low:
        number = "a whole number" if whole else "a number"
        raise CheckpointError(
            f"checkpoint {str(path)!r}: {key!r} must be {number} >= {low}, got {value!r}; the file was edited "
            "or damaged: resume from another checkpoint (--resume FILE) or start a new --output_dir"
        )
    return value


def saved_position(path: str | Path, state: dict[str, Any], saved: TrainConfig) -> tuple[int, int, int]:
    """(step, pass, samples of the pass consumed over all processes) a checkpoint records, either layout."""
    step = _count(path, state, "step", 0)
    world_size = _count(path, state, "world_size", 1, default=1)
    if "pass" in state or state.get("format") == FORMAT:  # layout 2 (a missing "pass" is named, not guessed)
        pass_index = _count(path, state, "pass", 0)
        _count(path, state, "epoch", 0, default=0.0, whole=False)  # effective epochs, only logged: a damaged one named
    else:  # layout 1: the pass was "epoch"
        pass_index = _count(path, state, "epoch", 0)
    if "samples_in_pass" in state:
        samples = _count(path, state, "samples_in_pass", 0)
    else:  # micro-batches of the checkpoint's own batch size and world size
        samples = _count(path, state, "batch_in_epoch", 0, default=0) * saved.optim.batch_size * world_size
    return step, pass_index, samples


def saved_rng_states(path: str | Path, state: dict[str, Any]) -> list[dict[str, Any]]:
    """The checkpoint's per-process generator states (``rng``), each checked by restoring it into scratch generators."""
    rngs = state.get("rng") or []
    if not isinstance(rngs, list):
        raise CheckpointError(f"checkpoint {str(path)!r}: 'rng' must be a list of generator states, got {rngs!r}")
    for rank, entry in enumerate(rngs):
        try:
            python, numpy_state, torch_state, cuda = _generator_states(entry)
            random.Random().setstate(python)
            np.random.RandomState().set_state(numpy_state)
            torch.Generator().set_state(torch_state)
            if not all(isinstance(t, torch.Tensor) and t.dtype == torch.uint8 for t in cuda):
                raise TypeError("'cuda' holds something other than byte tensors")
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError) as err:
            reason = " ".join(str(err).split())[:200] or type(err).__name__
            raise CheckpointError(
                f"checkpoint {str(path)!r}: rng[{rank}] is not a generator state ({type(err).__name__}: {reason}); "
                "resume from another checkpoint, or delete its 'rng' entry to reseed"
            ) from None
    return rngs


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


def resume_batch(path: Path, samples: int, pass_index: int, batch_size: int, accum_iter: int, world_size: int) -> int:
    """The micro-batches of this pass already consumed, from the checkpoint's count of samples.

    The sampler deals one shuffled order of the pass to the processes in turn, so its first
    ``samples`` are the consumed ones whatever the batch size and world size were; the run goes on
    from there when that is a whole number of optimizer steps under the new ones.
    """
    per_micro = batch_size * world_size
    micro = samples // per_micro
    if samples % per_micro or micro % accum_iter:
        raise TrainingError(
            f"{path} stopped {samples} samples into pass {pass_index}, not a whole number of optimizer steps of "
            f"--batch_size {batch_size} x --accum_iter {accum_iter} x {world_size} process(es): resume with a "
            "batch size, accumulation and process count whose product divides it (the checkpoint's do)"
        )
    return micro


# ----------------------------------------------------------------------------------------------
# Generator states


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


def _generator_states(state: dict[str, Any]) -> tuple[tuple, tuple, torch.Tensor, list[torch.Tensor]]:
    """(Python, NumPy, torch, CUDA) generator states from :func:`rng_state`'s plain data."""
    version, internal, gauss = state["python"]
    n = state["numpy"]
    numpy_state = ("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"])
    return (version, tuple(internal), gauss), numpy_state, state["torch"], list(state.get("cuda", []))


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned (:func:`saved_rng_states` checked it)."""
    python, numpy_state, torch_state, cuda = _generator_states(state)
    random.setstate(python)
    np.random.set_state(numpy_state)
    torch.set_rng_state(torch_state)
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
