"""The training-state asset: a model's whole pre-training state, kept in the repository between sessions.

    python -m training.export out/stage/checkpoint-00009000.pth --state \\
        --out training/assets/vit_t16_metaworld.rsp.safetensors --overwrite --note "2-core Xeon, 76 min"
    python training/pretrain.py ... --init_from training/assets/vit_t16_metaworld.rsp.safetensors

The asset is one safetensors file: the model's tensors in the release's key layout (encoder,
decoder, posterior and prior; docs/method.md, "Checkpoints") in float16 and no optimiser state, so
that it stays small enough to commit. Its metadata holds the model config and the stage log, one
record per training stage that led to it: its steps, config, precision, where it started from and
a free note. Beside it, ``NAME.rsp.json`` records the file's sha256 and size and repeats the log
for reading; ``--init_from`` refuses an asset its record contradicts (one replaced without the other).

The stage log travels with the weights: ``--init_from ASSET`` copies the asset's log into the run's
checkpoints (their ``init`` entry), and exporting that run appends its own stage to it. The asset lies
under ``training/``, which the wheel leaves out (``pyproject.toml`` packages ``rsp_zoo*`` only).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch

from .checkpoint import load_checkpoint, saved_config
from .config import ModelConfig, TrainConfig
from .zoo import CheckpointError, atomic_write, check_new_output, safetensors_bytes, sha256_file

FORMAT = "rsp-zoo-state-1"


def record_path(asset: str | Path) -> Path:
    """The JSON record beside an asset: ``NAME.rsp.safetensors`` -> ``NAME.rsp.json``."""
    return Path(asset).with_suffix(".json")


def stage_record(path: str | Path, state: dict[str, Any], run: TrainConfig, note: str | None = None) -> dict[str, Any]:
    """One stage of the log: the run a trainer checkpoint ends, and what it started from."""
    init = state.get("init") or {}
    return {
        "steps": int(state.get("step", 0)),
        "init_from": init.get("spec"),
        "init_sha256": init.get("sha256"),
        "init_parts": init.get("parts"),
        "precision": state.get("precision"),
        "world_size": int(state.get("world_size", 1)),
        "config": run.to_dict(),
        "checkpoint": Path(path).name,
        "checkpoint_sha256": sha256_file(path),
        "note": note,
    }


def stages_to(path: str | Path, state: dict[str, Any], run: TrainConfig, note: str | None = None) -> list[dict]:
    """The stage log up to a trainer checkpoint: the stages its ``--init_from`` source carried, then its own."""
    return [*(state.get("init") or {}).get("stages", []), stage_record(path, state, run, note)]


def write_state_asset(
    checkpoint: str | Path, out: str | Path, *, overwrite: bool = False, note: str | None = None
) -> tuple[Path, dict[str, Any]]:
    """Write a trainer checkpoint's model as a training-state asset (atomically) and its JSON record.

    Returns:
        (the asset, its record: file, format, sha256, size_bytes, model_config, stages).
    """
    check_new_output(out, overwrite=overwrite, inputs=[checkpoint])  # before reading the checkpoint
    state = load_checkpoint(checkpoint)
    run = saved_config(checkpoint, state)  # this trainer's checkpoints only: their config names the shapes
    tensors = {k: (v.half() if v.is_floating_point() else v).contiguous() for k, v in state["model"].items()}
    stages = stages_to(checkpoint, state, run, note)
    metadata = {"format": FORMAT, "model_config": json.dumps(run.model.to_dict()), "stages": json.dumps(stages)}
    out = atomic_write(out, safetensors_bytes(tensors, metadata), overwrite=overwrite)
    record = {
        "file": out.name,
        "format": FORMAT,
        "sha256": sha256_file(out, use_memo=False),
        "size_bytes": out.stat().st_size,
        "model_config": run.model.to_dict(),
        "stages": stages,
    }
    atomic_write(record_path(out), json.dumps(record, indent=2) + "\n")
    return out, record


def asset_metadata(path: str | Path) -> dict[str, str] | None:
    """The metadata of a training-state asset, or None for another safetensors file (an encoder's)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), "pt") as handle:
            meta = handle.metadata() or {}
    except Exception as err:  # safetensors' own error types: a cut or foreign file
        raise CheckpointError(f"{path} is not a readable safetensors file ({' '.join(str(err).split())})") from None
    return meta if meta.get("format") == FORMAT else None


def read_state_asset(path: str | Path) -> tuple[dict[str, torch.Tensor], ModelConfig, list[dict]]:
    """(tensors in the release's layout, model config, stage log) of an asset, checked against its record."""
    from safetensors.torch import load_file

    meta = asset_metadata(path)
    if meta is None:
        raise CheckpointError(f"{path} is not a training-state asset (its metadata has no format {FORMAT!r})")
    record = record_path(path)
    if record.is_file():
        pinned = json.loads(record.read_text()).get("sha256")
        actual = sha256_file(path)
        if pinned != actual:
            raise CheckpointError(
                f"{path} has sha256 {actual}, but its record {record.name} says {pinned}: one was replaced without "
                "the other; write both again with `python -m training.export CHECKPOINT --state --out ASSET`"
            )
    try:
        return load_file(str(path)), ModelConfig.from_dict(json.loads(meta["model_config"])), json.loads(meta["stages"])
    except (KeyError, ValueError, TypeError) as err:
        raise CheckpointError(f"{path}: its metadata cannot be read by this version ({err})") from None
