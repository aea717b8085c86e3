"""Checkpoint -> encoder-only safetensors + registry entry: a trained model into the zoo.

    python -m training.export out/checkpoint-00002000.pth --name my_model
    python -c "import rsp_zoo; rsp_zoo.load('my_model')"

By default the entry goes to the user's own manifest in the zoo's cache folder
(``rsp_zoo.hub.add_user_model``), never into the package's ``weights_manifest.json``;
``--manifest PATH`` writes into that manifest instead (the project's own releases)::

    python -m training.export out/checkpoint-00004500.pth --name vit_t16_metaworld \\
        --out rsp_zoo/weights/vit_t16_metaworld.safetensors --manifest weights_manifest.json

``--state`` writes the model's whole training state instead (encoder, decoder, posterior, prior in
float16; no optimiser), the asset ``--init_from`` continues from (``training/state_asset.py``)::

    python -m training.export out/stage/checkpoint-00009000.pth --state \\
        --out training/assets/vit_t16_metaworld.rsp.safetensors --overwrite --note "stage 2: 224 px"

The encoder file holds the encoder alone (``patch_embed.*``, ``cls_token``, ``pos_embed``, ``blocks.*``,
``norm.*``): decoder, posterior, prior and ``mask_token`` are pre-training only. The
file is checked by building the entry's encoder with ``rsp_zoo.hub.create_encoder`` and
loading it strictly; the entry follows ``ENTRY_SCHEMA`` (``rsp_zoo/hub/_registry.py``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import torch

from .checkpoint import load_checkpoint, saved_config
from .config import ModelConfig, config_fields
from .state_asset import record_path, write_state_asset
from .zoo import (
    PACKAGE_DIR,
    RspZooError,
    add_user_model,
    atomic_write,
    check_new_output,
    create_encoder,
    encoder_state_dict,
    golden_stats,
    safetensors_bytes,
    sha256_file,
    validate_entry,
    validate_manifest,
)

# Entry fields a re-export keeps from an existing manifest entry of the same name.
_KEPT_FIELDS = ("description", "aliases", "license", "paper")
_ABLATION_FIELDS = (
    "latent",
    "mae",
    "mae_decoder",
    "mae_projection",
    "latent_concat",
    "future_mask_ratio",
    "noise_scale",
    "kl_scale",
    "norm_pix_loss",
)


def recipe(cfg: ModelConfig, args: dict[str, Any], step: int) -> str:
    """One line describing how the weights were trained (the manifest's ``recipe``).

    ``args`` is the run's settings by field name, with ``_precision`` the precision the run resolved ``auto`` to.
    """
    defaults = ModelConfig(norm_pix_loss=True)  # the paper's recipe, which the authors' command sets by flag
    ablations = [f"{k}={getattr(cfg, k)}" for k in _ABLATION_FIELDS if getattr(cfg, k) != getattr(defaults, k)]
    total = args.get("batch_size", 0) * args.get("accum_iter", 1) * args.get("_world_size", 1)
    lr = f"lr {args['lr']}" if args.get("lr") else f"blr {args.get('blr')} x batch / 256"
    return (
        f"RSP ({cfg.arch}: encoder {cfg.embed_dim}x{cfg.depth}, {cfg.num_heads} heads, patch {cfg.patch_size}, "
        f"{cfg.img_size}px; decoder {cfg.decoder_embed_dim}x{cfg.decoder_depth}, {cfg.decoder_num_heads} heads; "
        f"{cfg.stoch}x{cfg.discrete} latent, KL scale {cfg.kl_scale}, noise {cfg.noise_scale}, mask {cfg.mask_ratio}"
        f"{'; ablations: ' + ', '.join(ablations) if ablations else ''}) trained by rsp-zoo training/pretrain.py "
        f"for {step} steps on {args.get('data_path', '?')}: batch {total} x "
        f"repeated sampling {args.get('repeated_sampling')}, AdamW {lr}, wd {args.get('weight_decay')}, "
        f"precision {args.get('_precision')}, seed {args.get('seed')}."
    )


def _package_relative(path: Path) -> str | None:
    """The path relative to the installed rsp_zoo package when the file lies inside it."""
    package = PACKAGE_DIR
    try:
        return path.resolve().relative_to(package).as_posix()
    except ValueError:
        return None


def _listed(keys: list[str], shown: int = 4) -> str:
    more = f" and {len(keys) - shown} more" if len(keys) > shown else ""
    return ", ".join(keys[:shown]) + more if keys else "none"


def export_encoder(
    checkpoint: str | Path, out: str | Path, dtype: torch.dtype = torch.float32, *, overwrite: bool = True
) -> tuple[Path, ModelConfig, dict[str, Any]]:
    """Write the checkpoint's encoder as safetensors (atomically) and check ``rsp_zoo`` can build it.

    ``dtype`` is the stored precision (float16 halves the file; the zoo loads it into float32).
    ``out`` is never the checkpoint itself; an existing ``out`` is replaced only with ``overwrite``.

    Returns:
        (the file, the model config, the run's settings by field name plus ``_step`` and the ``_golden`` record).
    """
    check_new_output(out, overwrite=overwrite, inputs=[checkpoint])  # before the minutes of loading
    state = load_checkpoint(checkpoint)
    if "model_config" not in state:
        raise ValueError(
            f"{checkpoint} has no 'model_config': it was not written by training/pretrain.py "
            "(import the authors' release with `rsp-zoo import NAME FILE` instead)"
        )
    run = saved_config(checkpoint, state)
    cfg = run.model
    tensors = {k: v.detach().to(dtype).contiguous() for k, v in encoder_state_dict(state["model"]).items()}
    # Check against the architecture the zoo will build (strict: no missing or extra key).
    entry = {**cfg.encoder_entry(), "name": "export-check", "license": "MIT"}
    encoder = create_encoder(entry)
    expected = set(encoder.state_dict())
    missing, unexpected = sorted(expected - set(tensors)), sorted(set(tensors) - expected)
    if missing or unexpected:
        raise ValueError(
            f"{checkpoint} does not hold the encoder its model_config describes (missing {_listed(missing)}, "
            f"unexpected {_listed(unexpected)}): was it cut or edited? Export a checkpoint pretrain.py wrote whole"
        )
    try:
        encoder.load_state_dict(tensors, strict=True)
    except RuntimeError as err:  # a tensor of another shape than the model_config's
        raise ValueError(f"{checkpoint}: {' '.join(str(err).split())[:400]}") from None
    # The golden [CLS] record `rsp-zoo verify` checks, from the stored (possibly float16) weights.
    golden = golden_stats(encoder.eval())
    metadata = {"format": "pt", "architecture": cfg.timm_arch, "model_kwargs": json.dumps(entry["model_kwargs"])}
    out = atomic_write(out, safetensors_bytes(tensors, metadata), overwrite=overwrite)
    args: dict[str, Any] = {f.name: getattr(getattr(run, section), f.name) for section, f in config_fields()}
    args["_world_size"] = int(state.get("world_size", 1))
    args["_step"] = int(state.get("step", 0))
    args["_golden"] = golden
    # Checkpoints of older trainers recorded only the flag; their CPU runs resolved auto to fp32.
    args["_precision"] = state.get("precision") or args.get("precision", "?")
    return out, cfg, args


def make_entry(
    path: Path, cfg: ModelConfig, args: dict[str, Any], description: str | None = None, license: str = "MIT"
) -> dict[str, Any]:
    """The manifest entry for an exported file (validated against the registry's schema)."""
    package_file = _package_relative(path)
    entry = {
        "description": description
        or f"RSP {cfg.arch} encoder trained with rsp-zoo's training/pretrain.py ({args['_step']} steps).",
        "aliases": [],
        **cfg.encoder_entry(),
        "source": {
            "hf_hub": None,
            "package_file": package_file,
            "release_url": None,
            "release_note": None if package_file else f"Exported locally to {path}; host it or ship it to serve it.",
        },
        "sha256": sha256_file(path, use_memo=False),
        "size_bytes": path.stat().st_size,
        "license": license,
        "paper": None,
        "recipe": recipe(cfg, args, args["_step"]),
        "golden": args["_golden"],
    }
    validate_entry("exported", entry)
    return entry


def merge_into_manifest(
    manifest_path: str | Path, name: str, entry: dict[str, Any], given: frozenset[str] = frozenset()
) -> dict[str, Any]:
    """Set ``models[name]`` in the manifest file, validate the whole manifest, write it atomically.

    An existing entry keeps its description, aliases, licence and paper, except the fields named
    in ``given`` (set explicitly by the caller, e.g. ``--license``).
    """
    path = Path(manifest_path)
    manifest = json.loads(path.read_text()) if path.is_file() else {"schema_version": 1, "models": {}}
    old = manifest["models"].get(name, {})
    merged = dict(entry)
    for field in _KEPT_FIELDS:
        if field in old and field not in given:
            merged[field] = old[field]
    manifest["models"][name] = merged
    validate_manifest(manifest)
    target = path.resolve()  # write through a symlink (rsp_zoo/weights_manifest.json is one)
    atomic_write(target, json.dumps(manifest, indent=2) + "\n")
    return merged


def register_user_model(name: str, entry: dict[str, Any], path: Path) -> Path:
    """Add the entry to the user's manifest (``rsp_zoo.hub.add_user_model``); returns that manifest."""
    source = {**entry["source"], "package_file": None, "local_file": str(path.resolve()), "release_note": None}
    return add_user_model({**entry, "name": name, "source": source})


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Export a checkpoint; prints the manifest entry as JSON and returns it."""
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("checkpoint", help="a checkpoint-*.pth written by training/pretrain.py")
    p.add_argument("--name", default=None, help="the zoo name of the model (e.g. vit_t16_metaworld); required")
    p.add_argument("--out", default=None, help="the safetensors file (default: NAME.safetensors beside the checkpoint)")
    p.add_argument(
        "--state",
        action="store_true",
        help="write the whole training state (float16, no optimiser) to --out, for --init_from; no zoo entry",
    )
    p.add_argument("--note", default=None, help="with --state: a note for this stage's log record (machine, time)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out file (refused without it)")
    p.add_argument(
        "--manifest",
        default=None,
        help="merge the entry into this manifest JSON (the project's releases); default: your user manifest",
    )
    p.add_argument("--description", default=None, help="the entry's description")
    p.add_argument("--license", default=None, help="the entry's licence (default: the existing entry's, else MIT)")
    p.add_argument(
        "--dtype", choices=("float32", "float16"), default="float32", help="stored precision (float16: half the size)"
    )
    a = p.parse_args(argv)
    if a.state:
        if not a.out:
            p.error("--state needs --out (e.g. training/assets/vit_t16_metaworld.rsp.safetensors)")
        path, record = write_state_asset(a.checkpoint, a.out, overwrite=a.overwrite, note=a.note)
        print(json.dumps({**record, "stages": len(record["stages"])}, indent=2))  # the log is in the record file
        print(f"wrote the training state of {a.checkpoint} to {path} and {record_path(path)}", file=sys.stderr)
        return record
    if not a.name:
        p.error("--name is required (the model's zoo name), unless --state")
    out = Path(a.out) if a.out else Path(a.checkpoint).with_name(f"{a.name}.safetensors")
    path, cfg, args = export_encoder(a.checkpoint, out, getattr(torch, a.dtype), overwrite=a.overwrite)
    entry = make_entry(path, cfg, args, a.description, a.license or "MIT")
    if a.manifest:
        given = frozenset(f for f, value in (("description", a.description), ("license", a.license)) if value)
        entry = merge_into_manifest(a.manifest, a.name, entry, given)
        where = a.manifest
    else:
        where = register_user_model(a.name, entry, path)
    print(json.dumps({a.name: entry}, indent=2))
    print(f"registered {a.name!r} in {where}: rsp_zoo.load({a.name!r}) serves {path}", file=sys.stderr)
    return entry


if __name__ == "__main__":
    try:
        main()
    except (ValueError, OSError, RspZooError) as err:  # one line, no traceback
        sys.exit(f"export.py: error: {err}")
