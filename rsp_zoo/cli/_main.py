"""``rsp-zoo``: the command line (also ``python -m rsp_zoo``).

Each subcommand parses its options, calls one library function and prints the result. A user
mistake (unknown model, missing file, unreadable video, bad option) prints one line
``rsp-zoo: error: ...`` on stderr and exits with status 2 (usage) or 1 (everything else), never
a traceback. ``main(argv)`` returns the exit status, so tests can call it in-process too.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from collections.abc import Sequence
from typing import Any, NoReturn

from rsp_zoo.cli._common import format_table
from rsp_zoo.cli._encoder import add_embed_parser, add_export_parser

PROG = "rsp-zoo"
# Exceptions that describe a problem the user can fix; anything else is a bug and keeps its traceback.
_USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, OSError, ImportError)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line, like every other error of the CLI."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{PROG}: error: {message} (see `{self.prog} --help`)\n")


def _user_errors() -> tuple[type[BaseException], ...]:
    from rsp_zoo.errors import RspZooError

    return (RspZooError, *_USER_ERRORS)


# ----------------------------------------------------------------------------------------------
# list / info / download / import / verify


_VIT_COUNTED_KWARGS = {"img_size", "patch_size", "embed_dim", "depth", "mlp_ratio", "in_chans"}


def _vit_param_count(architecture: str, model_kwargs: dict[str, Any]) -> int | None:
    """Parameters of a headless timm ViT from its size and kwargs, without timm (None: not a plain ViT).

    A block is norm1, qkv (with bias), proj, norm2 and the two MLP layers; around the blocks come
    the patch projection, the [CLS] token, the learned position table ([CLS] included), the final norm.
    """
    import re

    from rsp_zoo.hub._architectures import VIT_SIZES

    match = re.fullmatch(rf"vit_({'|'.join(VIT_SIZES)})_patch(\d+)_(\d+)", architecture)
    if match is None or not set(model_kwargs) <= _VIT_COUNTED_KWARGS:
        return None
    width, _, depth = VIT_SIZES[match[1]]
    kw = {"patch_size": int(match[2]), "img_size": int(match[3]), "embed_dim": width, "depth": depth, **model_kwargs}
    dim, patch, img = kw["embed_dim"], kw["patch_size"], kw["img_size"]
    height, width = (img, img) if isinstance(img, int) else img
    hidden = int(dim * kw.get("mlp_ratio", 4.0))
    attention = (dim * 3 * dim + 3 * dim) + (dim * dim + dim)  # qkv, proj
    mlp = (dim * hidden + hidden) + (hidden * dim + dim)
    block = 2 * dim + attention + 2 * dim + mlp  # with norm1, norm2
    tokens = (height // patch) * (width // patch) + 1
    patch_embed = kw.get("in_chans", 3) * patch * patch * dim + dim
    return patch_embed + dim + tokens * dim + kw["depth"] * block + 2 * dim


def _param_count(entry: dict[str, Any]) -> int | None:
    """Parameters of the encoder: counted from the architecture, or by timm on the meta device (no weights).

    None when they cannot be counted. timm sees checked architecture kwargs only: anything else (a
    ``checkpoint_path``, say) would make it read a file.
    """
    from rsp_zoo.hub._architectures import ARCHITECTURE_RE, model_kwargs_problem

    architecture, kwargs = entry["architecture"], entry["model_kwargs"]
    if not ARCHITECTURE_RE.fullmatch(architecture) or model_kwargs_problem(kwargs) is not None:
        return None
    count = _vit_param_count(architecture, kwargs)
    if count is not None:
        return count
    import timm
    import torch

    try:
        with torch.device("meta"):
            model = timm.create_model(architecture, pretrained=False, num_classes=0, **kwargs)
    except (TypeError, ValueError, AssertionError, RuntimeError):  # an unknown architecture, or kwargs it refuses
        return None
    return sum(p.numel() for p in model.parameters())


def _cache_state(name: str) -> tuple[str | None, str]:
    """(local path or None, state) without touching the network; a corrupt copy reads as 'corrupt'."""
    from rsp_zoo.errors import ChecksumError, RspZooError
    from rsp_zoo.hub import _sources as weights

    try:
        path = weights.cached_path(name)
    except ChecksumError as err:
        return None, f"corrupt ({err})"
    except RspZooError as err:  # e.g. a cache folder that links out of the cache
        return None, f"refused ({' '.join(str(err).split())})"
    return (str(path), "cached") if path is not None else (None, "not cached")


def _model_row(name: str) -> dict[str, Any]:
    from rsp_zoo.hub._registry import is_user_model, model_info
    from rsp_zoo.hub._sources import source_label

    entry = model_info(name)
    path, state = _cache_state(name)
    return {
        "name": name,
        "user": is_user_model(name),
        "architecture": entry["architecture"],
        "params": _param_count(entry),
        "cached": state == "cached",
        "path": path,
        "source": source_label(entry),
        "description": entry["description"],
    }


def cmd_list(args: argparse.Namespace) -> int:
    """Print every registry model: name, architecture, parameters, cache state, source."""
    from rsp_zoo.hub._registry import list_models

    rows = [_model_row(name) for name in list_models()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    for row in rows:
        row["params"] = "?" if row["params"] is None else f"{row['params'] / 1e6:.1f}M"
        row["cached"] = "yes" if row["cached"] else "no"
        row["name"] += " (user)" if row["user"] else ""
    columns = ("name", "architecture", "params", "cached", "source")
    print(format_table(rows, columns, [c.upper() for c in columns]))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    """Print a model's manifest entry, its cache path, state and sha256, and its release (pinned, imported)."""
    from rsp_zoo.hub._cache import release_status
    from rsp_zoo.hub._registry import model_info
    from rsp_zoo.hub._sources import sha256_file

    entry = model_info(args.name)
    path, state = _cache_state(entry["name"])
    cache = {"state": state, "path": path, "sha256": sha256_file(path) if path else None}
    info = {**entry, "params": _param_count(entry), "cache": cache}
    release = release_status(entry, imported=state == "cached")
    if release is not None:
        info["release"] = release
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    width = max(len(k) for k in info)
    for key, value in info.items():
        text = value if isinstance(value, str) else json.dumps(value)
        print(f"{key.ljust(width)}  {text}")
    return 0


def cmd_download(args: argparse.Namespace) -> int:
    """Fetch and verify a model's weights: the Hub copy, or the authors' release file, imported safely."""
    from rsp_zoo.hub import _sources as weights

    # stdout is the path alone (scripts read it); the release importer's notes go to stderr.
    print(weights.download(args.name, progress=not args.no_progress))
    return 0


def cmd_publish(args: argparse.Namespace) -> int:
    """Write a model as a timm Hub folder (config.json, model.safetensors, README.md); --push uploads it."""
    from rsp_zoo.hub._publish import publish, push

    if args.push and not args.repo_id:
        raise ValueError("--push needs --repo-id ORG/REPO (the Hub repo to upload to)")
    folder = publish(args.name, args.out, repo_id=args.repo_id, overwrite=args.overwrite)
    print(f"wrote {folder} (timm.create_model('hf-hub:{args.repo_id or 'ORG/REPO'}', pretrained=True) loads it)")
    if args.push:
        commit = push(folder, args.repo_id, private=args.private)
        print(f"pushed to {args.repo_id} at commit {commit}; pin it in the manifest entry as")
        print(json.dumps({"hf_hub": {"repo_id": args.repo_id, "filename": "model.safetensors", "revision": commit}}))
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """Convert the authors' release checkpoint (or an encoder .safetensors) into the zoo cache."""
    from rsp_zoo.hub._sources import import_release

    print(import_release(args.name, args.file))
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    """Check a model's weights hash and golden embedding; exit 1 when a check fails."""
    from rsp_zoo.hub._verify import verify

    report = verify(args.name)
    if args.json:
        checks = [{"check": check, "passed": passed, "detail": detail} for check, passed, detail in report.checks]
        path = str(report.path) if report.path else None
        print(json.dumps({"name": report.name, "ok": report.ok, "path": path, "checks": checks}, indent=2))
    else:
        print(report.summary)
    return 0 if report.ok else 1


# ----------------------------------------------------------------------------------------------
# the parser


def _repo_id(text: str) -> str:
    """argparse type of ``--repo-id``: ``ORG/REPO``, each part as the Hub allows it."""
    from rsp_zoo.hub._hf import is_repo_id

    if not is_repo_id(text):
        raise argparse.ArgumentTypeError(
            f"expected ORG/REPO (letters, digits, '-', '_', '.'; no '..', not starting with '.'), got {text!r}"
        )
    return text


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``rsp-zoo`` argument parser.

    Args:
        command: build only this one of the torch-importing subcommands (``_HEAVY_COMMANDS``) in
            full and list the others by name and help; None builds every subcommand.
    """
    from rsp_zoo import __version__

    parser = _Parser(prog=PROG, description="Pre-trained RSP encoders: list, fetch, verify, embed, export, evaluate.")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("list", help="the models of the registry", description="List every model of the registry.")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("info", help="one model's manifest entry and cache state", description=cmd_info.__doc__)
    p.add_argument("name", metavar="NAME", help="a model name or alias")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("download", help="fetch and verify a model's weights", description=cmd_download.__doc__)
    p.add_argument("name", metavar="NAME", help="a model name or alias")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_download)

    p = sub.add_parser("publish", help="write (and push) a timm Hub folder", description=cmd_publish.__doc__)
    p.add_argument("name", metavar="NAME", help="a model name or alias")
    p.add_argument("--out", required=True, metavar="DIR", help="the folder to write")
    p.add_argument("--repo-id", metavar="ORG/REPO", type=_repo_id, help="the Hub repo (named in the model card)")
    p.add_argument("--overwrite", action="store_true", help="replace the model's files in a non-empty --out folder")
    p.add_argument("--push", action="store_true", help="upload the folder to --repo-id (huggingface_hub's token)")
    p.add_argument("--private", action="store_true", help="with --push: create the repo private")
    p.set_defaults(func=cmd_publish)

    p = sub.add_parser("import", help="import the authors' release checkpoint", description=cmd_import.__doc__)
    p.add_argument("name", metavar="NAME", help="the registry model the checkpoint is (e.g. vit_s16_k400)")
    p.add_argument("file", metavar="FILE", help="the release .pth file")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("verify", help="check a model's hash and golden embedding", description=cmd_verify.__doc__)
    p.add_argument("name", metavar="NAME", help="a model name or alias")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_verify)

    for name, (help_text, add_parser) in _HEAVY_COMMANDS.items():
        if command is None or command == name:
            add_parser(sub, help_text)
        else:
            sub.add_parser(name, help=help_text, add_help=False)
    return parser


def _add_eval_parser(sub: argparse._SubParsersAction, help_text: str) -> None:
    from rsp_zoo.cli._eval import add_eval_parser

    add_eval_parser(sub)  # words its own help


def _add_data_parser(sub: argparse._SubParsersAction, help_text: str) -> None:
    from rsp_zoo.cli._robot import add_metaworld_davis_parser

    p = sub.add_parser("data", help=help_text, description="Generate evaluation datasets.")
    add_metaworld_davis_parser(p.add_subparsers(dest="data_command", metavar="DATASET", required=True))


# Subcommands whose options come from modules that import torch: `rsp-zoo --help`, `list`, `info`
# and the like build them as a name and a help line only, so they start without torch.
_HEAVY_COMMANDS = {
    "embed": ("embed images, folders and videos into .npy / .safetensors", add_embed_parser),
    "export": ("export to ONNX, verified in onnxruntime", add_export_parser),
    "eval": ("video label propagation benchmarks (DAVIS 2017, VIP, JHMDB)", _add_eval_parser),
    "data": ("generate evaluation datasets", _add_data_parser),
}


def _chosen_command(argv: Sequence[str]) -> str:
    """The subcommand word of a command line ("" when none): the first argument that is not an option."""
    return next((a for a in argv if not a.startswith("-")), "")


def _show_warning(message: Warning | str, category: type[Warning], *_: Any, **__: Any) -> None:
    print(f"{PROG}: warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 failed check or error, 2 usage error)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_chosen_command(argv))
    args = parser.parse_args(argv)
    try:
        with warnings.catch_warnings():
            warnings.showwarning = _show_warning
            return int(args.func(args) or 0)
    except BrokenPipeError:  # `rsp-zoo list | head`: the reader left, nothing is wrong
        sys.stdout = open(os.devnull, "w")  # keeps the interpreter's final flush quiet
        return 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    except _user_errors() as err:
        message = str(err) or type(err).__name__
        print(f"{PROG}: error: {' '.join(message.split())}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
