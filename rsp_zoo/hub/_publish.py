"""A registry model written as a timm Hub folder (``config.json``, ``model.safetensors``, ``README.md``).

The folder is what ``timm.create_model("hf-hub:ORG/REPO", pretrained=True)`` reads, with no
rsp_zoo installed: timm's own ``save_config_for_hf`` writes ``config.json`` (architecture,
``num_classes`` 0, ``model_args``, and a ``pretrained_cfg`` carrying the zoo's mean/std/crop/
interpolation), ``model.safetensors`` is the zoo's verified file byte for byte (so its sha256 is
the manifest's), and ``README.md`` is the model card. :func:`push` uploads the folder with
``huggingface_hub.upload_folder``; the commit it returns is the revision a manifest entry pins.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

from rsp_zoo import __version__
from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.hub._factory import load
from rsp_zoo.hub._hf import is_repo_id
from rsp_zoo.hub._registry import model_info
from rsp_zoo.hub._sources import resolve_weights, sha256_file

FILES = ("config.json", "model.safetensors", "README.md")
_PAPER_URL = "https://sites.google.com/view/2024rsp"


def _results_table(paper: dict[str, Any] | None) -> str:
    results = (paper or {}).get("results") or {}
    if not results:
        return "No published numbers: this model is not a research result."
    rows = ["| benchmark | metric | value |", "| --- | --- | --- |"]
    for benchmark, value in results.items():
        metrics = value if isinstance(value, dict) else {"": value}
        rows += [f"| {benchmark} | {metric} | {number} |" for metric, number in metrics.items()]
    return "\n".join(rows)


def _golden_text(golden: dict[str, Any] | None) -> str:
    if golden is None:
        return "Not recorded for this model."
    head = ", ".join(f"{v:.6f}" for v in golden["cls_head"])
    return (
        f"On `rsp_zoo.verify.golden_image()` ({golden['image']}), the [CLS] embedding has mean "
        f"{golden['cls_mean']:.6f}, std {golden['cls_std']:.6f}, L2 norm {golden['cls_norm']:.6f}, first values "
        f"[{head}] (tolerance {golden['atol']}); `rsp-zoo verify` checks them."
    )


def model_card(entry: dict[str, Any], sha256: str, size_bytes: int, repo_id: str | None) -> str:
    """The README.md of a published model: what it is, licence, recipe, the paper's numbers, checksums."""
    hub_name = f"hf-hub:{repo_id}" if repo_id else "hf-hub:ORG/REPO"
    paper = entry.get("paper")
    title = paper["title"] if paper else "Visual Representation Learning with Stochastic Frame Prediction"
    source = entry["source"]
    origin = f"the authors' release ({source['release_url']}), imported" if source["release_url"] else "rsp-zoo"
    licence = entry["license"].split(" ")[0].lower()
    return f"""---
license: {licence}
library_name: timm
tags: [image-feature-extraction, timm, rsp, video, self-supervised]
---
# {entry["name"]}

{entry["description"]}

An RSP encoder ("{title}", ICML 2024, {_PAPER_URL}): a timm `{entry["architecture"]}` with no classifier
(`num_classes=0`); `model(x)` is the [CLS] embedding after the final norm.

```python
import timm
model = timm.create_model("{hub_name}", pretrained=True).eval()
config = timm.data.resolve_model_data_config(model)
transform = timm.data.create_transform(**config)

import rsp_zoo  # or, with rsp-zoo installed
model = rsp_zoo.load("{hub_name}")
```

Preprocessing: {entry["input_size"][1]}x{entry["input_size"][2]} input, {entry["interpolation"]} resize, crop_pct
{entry["crop_pct"]} ({entry["crop_mode"]}), mean {entry["mean"]}, std {entry["std"]}.

## Licence

{entry["license"]}

## Training recipe

{entry["recipe"]}

## The paper's numbers

{_results_table(paper)}

## Checksums and reference output

- `model.safetensors`: sha256 `{sha256}`, {size_bytes} bytes.
- Golden [CLS] statistics: {_golden_text(entry.get("golden"))}

## How this folder was made

`rsp-zoo publish {entry["name"]}` (rsp-zoo {__version__}) from the registry entry `{entry["name"]}`: the weights are
{origin}, verified against the sha256 above, and copied unchanged; `config.json` is written by timm's
`save_config_for_hf`.
"""


def publish(name: str, out_dir: str | os.PathLike[str], *, repo_id: str | None = None, overwrite: bool = False) -> Path:
    """Write a registry model's timm Hub folder (``FILES``) into ``out_dir``; returns the folder.

    The files are written into a temporary folder beside ``out_dir`` and moved in complete, so a
    failure part-way leaves ``out_dir`` as it was.

    Args:
        name: a registry model name or alias; its weights are fetched and verified if needed.
        out_dir: the folder to write: new or empty, unless ``overwrite``.
        repo_id: the Hub repo the folder is for (``ORG/REPO``), shown in the model card's examples.
        overwrite: replace ``FILES`` in a non-empty ``out_dir`` (each file whole; its other files stay).

    Raises:
        FileExistsError: ``out_dir`` is not empty and ``overwrite`` is not set.
        NotADirectoryError: ``out_dir`` is a file.
        ValueError: ``repo_id`` is not ``ORG/REPO``.
    """
    from timm.models._hub import save_config_for_hf

    if repo_id is not None and not is_repo_id(repo_id):
        raise ValueError(f"repo id {repo_id!r} is not ORG/REPO (letters, digits, '-', '_', '.'; no '..')")
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out} is a file: name a folder (new or empty)")
    present = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if present and not overwrite:
        shown = ", ".join(present[:4]) + (", ..." if len(present) > 4 else "")
        raise FileExistsError(
            f"--out {out} is not empty ({shown}): name a new or empty folder, or pass --overwrite to replace "
            f"its {', '.join(FILES)}"
        )
    entry = model_info(name)
    weights_file = resolve_weights(entry)
    model = load(entry["name"])
    real = out.resolve()  # "." has no name to put beside itself
    real.parent.mkdir(parents=True, exist_ok=True)
    scratch = real.parent / f".{real.name}.publish-{os.getpid()}-{time.monotonic_ns()}"
    scratch.mkdir()
    try:
        # timm writes config.json in place, into the scratch folder like the other two files.
        save_config_for_hf(model, str(scratch / "config.json"), model_args=entry["model_kwargs"])
        config = json.loads((scratch / "config.json").read_text())
        # The top-level num_classes (0) already gives timm the headless model; rsp_zoo.load refuses it in model_args.
        config.get("model_args", {}).pop("num_classes", None)
        atomic_write(scratch / "config.json", json.dumps(config, indent=2) + "\n")
        atomic_write(scratch / "model.safetensors", lambda handle: _copy(weights_file, handle))
        sha = sha256_file(scratch / "model.safetensors", use_memo=False)
        size = (scratch / "model.safetensors").stat().st_size
        atomic_write(scratch / "README.md", model_card(entry, sha, size, repo_id))
        if present:  # --overwrite: the model's files are replaced one by one, each whole
            for file in FILES:
                os.replace(scratch / file, out / file)
        else:  # a new or empty folder: all three appear at once
            os.replace(scratch, real)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return out


def _copy(src: Path, handle: Any) -> None:
    with open(src, "rb") as source:
        shutil.copyfileobj(source, handle, 1 << 20)


def push(folder: str | os.PathLike[str], repo_id: str, *, private: bool = False) -> str:
    """Upload a published folder to the Hub (``$HF_ENDPOINT`` if set) and return the commit id to pin.

    The repo is created if it does not exist; the token is huggingface_hub's (``HF_TOKEN`` or ``hf auth login``).
    """
    from huggingface_hub import HfApi

    folder = Path(folder)
    missing = [f for f in FILES if not (folder / f).is_file()]
    if missing:
        raise FileNotFoundError(f"{folder} lacks {missing}: write it with `rsp-zoo publish NAME --out {folder}` first")
    api = HfApi(endpoint=os.environ.get("HF_ENDPOINT") or None, library_name="rsp-zoo", library_version=__version__)
    api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
    commit = api.upload_folder(
        repo_id=repo_id,
        folder_path=folder,
        repo_type="model",
        allow_patterns=list(FILES),
        commit_message=f"rsp-zoo {__version__}: publish {folder.name}",
    )
    return commit.oid
