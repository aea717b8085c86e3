"""``--init_from SPEC``: a new run that starts from another model's weights (docs/training.md, "Continuing a model").

SPEC is one of:

* a zoo model name (``vit_s16_k400``, ``vit_t16_metaworld``, any registry entry), read by the zoo's
  own loader (``rsp_zoo.load``: the registry's cache and download rules): the encoder alone;
* an authors' release ``.pth``, read without running code as the zoo's importer reads it
  (``rsp_zoo.hub.read_release``): encoder, decoder, posterior and prior;
* a checkpoint of this trainer, or a training-state asset (``training/state_asset.py``): all parts;
* an encoder ``.safetensors`` (``python -m training.export``'s): the encoder.

Every part of the model the source holds is loaded, the others keep their fresh initialisation, and
each part is reported in one line. Nothing else is taken: unlike ``--resume``, the optimiser, the
schedule and the step count start anew. The source must have this model's shapes (a mismatch is one
line naming each field and both values), but not its image size: the position tables are fixed
sin-cos functions of the patch grid (paper section 4.1; docs/method.md, "Encoder"), so the model
keeps its own and never reads the source's.
"""

from __future__ import annotations

import logging
import os
import re
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import torch

from .checkpoint import saved_config
from .config import ARCHS, FIXED, ModelConfig
from .errors import TrainingError
from .fields import flags_of
from .model import RSP, release_state_dict
from .state_asset import asset_metadata, read_state_asset, stages_to
from .zoo import load as load_zoo_model
from .zoo import read_release, sha256_file

log = logging.getLogger("rsp.train")

# The model's parts by key prefix in the release's layout; the decoder is every other key (its
# blocks, projections, [MASK] token). The fixed position tables are never loaded.
PART_PREFIXES = {"encoder": ("patch_embed.", "cls_token", "blocks.", "norm."), "posterior": ("to_posterior.",),
                 "prior": ("to_prior.",)}  # fmt: skip
PARTS = ("encoder", "decoder", "posterior", "prior")
FIXED_TABLES = frozenset({"pos_embed", "decoder_pos_embed"})
# The fields a source's weights fix: the shapes and the structure, all but the name and the image size.
SHAPE_FIELDS = tuple(f.name for f in fields(ModelConfig) if f.metadata["resume"] == FIXED and f.name not in
                     ("arch", "img_size"))  # fmt: skip
_FIELDS = {f.name: f for f in fields(ModelConfig)}
# The authors' architectures all have the paper's decoder, 16 heads (their *_dec512d8b builders).
RELEASE_DECODER_HEADS = _FIELDS["decoder_num_heads"].default
# What rsp_zoo.load reads as a file rather than a name.
FILE_SUFFIXES = (".safetensors", ".pth", ".pt", ".bin", ".ckpt")


@dataclass
class Source:
    """What ``--init_from`` read: tensors in the release's layout and the model fields they fix."""

    spec: str
    state: dict[str, torch.Tensor]
    fixed: dict[str, Any]  # ModelConfig field (or "latent_dim") -> its value in the source
    sha256: str | None = None
    stages: list[dict] = field(default_factory=list)  # the stage log it carries (docs/training.md)


def part_of(key: str) -> str:
    """The part a release-layout key belongs to."""
    return next((part for part, prefixes in PART_PREFIXES.items() if key.startswith(prefixes)), "decoder")


def model_fields(cfg: ModelConfig) -> dict[str, Any]:
    """The fields a source must agree on, as this run's config has them."""
    return {**{name: getattr(cfg, name) for name in SHAPE_FIELDS}, "latent_dim": cfg.latent_dim}


def shown_fields(state: dict[str, torch.Tensor]) -> dict[str, Any]:
    """The fields a release-layout state dict's tensor shapes show (a file without a config)."""
    shapes = {k: tuple(v.shape) for k, v in state.items()}

    def count(prefix: str) -> int | None:
        found = {int(m[1]) for k in shapes if (m := re.match(rf"{prefix}\.(\d+)\.", k))}
        return max(found) + 1 if found else None

    shown: dict[str, Any] = {"depth": count("blocks"), "decoder_depth": count("decoder_blocks")}
    if "patch_embed.proj.weight" in shapes:
        width, chans, patch, _ = shapes["patch_embed.proj.weight"]
        shown.update(embed_dim=width, in_chans=chans, patch_size=patch)
    if "blocks.0.mlp.fc1.weight" in shapes:
        shown["mlp_ratio"] = shapes["blocks.0.mlp.fc1.weight"][0] / shapes["blocks.0.mlp.fc1.weight"][1]
    if "mask_token" in shapes:
        shown["decoder_embed_dim"] = shapes["mask_token"][-1]
    if "decoder_embed_stoch.weight" in shapes and "to_prior.2.weight" in shapes:
        z, logits = shapes["decoder_embed_stoch.weight"][1], shapes["to_prior.2.weight"][0]
        shown.update(latent_dim=z, latent="categorical" if logits == z else "gaussian")
    return {k: v for k, v in shown.items() if v is not None}


def release_fields(args: Any) -> dict[str, Any]:
    """The fields an authors' ``args`` (an ``argparse.Namespace``) names: heads by ``--model``, the latent's split."""
    get = args.get if isinstance(args, dict) else lambda key: getattr(args, key, None)
    named: dict[str, Any] = {k: get(k) for k in ("stoch", "discrete") if isinstance(get(k), int)}
    model = get("model")
    arch = next((a for a in ARCHS if isinstance(model, str) and model.startswith(a)), None)
    if arch is not None:
        named.update(num_heads=ARCHS[arch][1]["num_heads"], decoder_num_heads=RELEASE_DECODER_HEADS)
    return named


def read_source(spec: str) -> Source:
    """Read ``--init_from SPEC`` (see the module docstring) into a :class:`Source`."""
    path = Path(spec).expanduser()
    named = not path.exists() and not spec.endswith(FILE_SUFFIXES) and os.sep not in spec  # as rsp_zoo.load tells
    if not named and not path.is_file():
        raise FileNotFoundError(f"--init_from {spec}: no such file (nor a zoo model name: rsp-zoo list shows them)")
    if not named and path.suffix == ".safetensors" and asset_metadata(path) is not None:
        state, cfg, stages = read_state_asset(path)
        return Source(spec, state, model_fields(cfg), sha256_file(path), stages)
    if named or path.suffix == ".safetensors":  # an encoder, through the zoo's loader (a name: its cache rules)
        encoder = load_zoo_model(spec if named else path)
        state, file = encoder.state_dict(), encoder.pretrained_cfg.get("file")
        fixed = {**shown_fields(state), "num_heads": encoder.blocks[0].attn.num_heads}  # no shape shows the heads
        return Source(spec, state, fixed, sha256_file(file) if file else None)
    if path.suffix not in FILE_SUFFIXES:
        raise ValueError(f"--init_from {spec}: expected a zoo model name, a .pth checkpoint or a .safetensors file")
    ckpt = read_release(path)
    state = {k.removeprefix("module."): v for k, v in ckpt["model"].items()}  # a DistributedDataParallel save
    if "config" in ckpt or "model_config" in ckpt:  # a checkpoint of this trainer
        run = saved_config(path, ckpt)
        return Source(spec, state, model_fields(run.model), sha256_file(path), stages_to(path, ckpt, run))
    return Source(spec, state, {**shown_fields(state), **release_fields(ckpt.get("args"))}, sha256_file(path))


def check_fits(source: Source, cfg: ModelConfig) -> None:
    """One line naming every field where the source and this run's model differ."""
    ours = model_fields(cfg)
    differ = [name for name, value in source.fixed.items() if name in ours and ours[name] != value]
    if differ:
        said = "; ".join(
            f"{'--stoch x --discrete' if n == 'latent_dim' else flags_of(_FIELDS[n])[0]} "
            f"{source.fixed[n]} there, {ours[n]} here"
            for n in differ
        )
        raise TrainingError(
            f"--init_from {source.spec} does not fit this model: {said}. Give the source's values (another "
            "--input_size is fine: the position tables are recomputed)"
        )


def init_model(model: RSP, spec: str, report: bool = True) -> dict[str, Any]:
    """Load every part of ``model`` that ``--init_from SPEC`` holds; the others stay freshly initialised.

    Returns:
        The run's ``init`` record (kept in its checkpoints): spec, sha256, each part's state, the stage log.
    """
    source = read_source(spec)
    check_fits(source, model.cfg)
    own = model.state_dict()
    ours = dict(zip(release_state_dict(model), own, strict=True))  # release key -> module key
    unused = sorted(k for k in source.state if k not in ours and k not in FIXED_TABLES)
    if unused:
        raise TrainingError(f"--init_from {spec} holds tensors this model has no place for: {', '.join(unused[:4])}")
    parts: dict[str, str] = {}
    loaded: dict[str, torch.Tensor] = {}
    for part in PARTS:
        keys = [k for k in ours if part_of(k) == part and k not in FIXED_TABLES]
        held = [k for k in keys if k in source.state]
        if not keys:
            continue  # this model has no such part (the deterministic ablation's posterior and prior)
        if held and len(held) < len(keys):
            missing = ", ".join(k for k in keys if k not in source.state)
            raise TrainingError(f"--init_from {spec} holds only part of the {part}: it lacks {missing[:300]}")
        wrong = [k for k in held if source.state[k].shape != own[ours[k]].shape]
        if wrong:
            k = wrong[0]
            raise TrainingError(
                f"--init_from {spec}: {k} has shape {list(source.state[k].shape)} there, "
                f"{list(own[ours[k]].shape)} here"
            )
        loaded.update({ours[k]: source.state[k] for k in held})
        parts[part] = "loaded" if held else "freshly initialised"
    model.load_state_dict(loaded, strict=False)  # copies into the model's own dtype and device
    if report:
        for part, state in parts.items():
            log.info("--init_from %s: %s %s", spec, part, state)
    return {"spec": spec, "sha256": source.sha256, "parts": parts, "stages": source.stages}
