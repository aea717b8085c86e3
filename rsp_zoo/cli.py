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
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

if TYPE_CHECKING:  # the CLI imports torch, timm and numpy lazily, inside the commands
    import numpy as np
    from timm.models.vision_transformer import VisionTransformer

from .cli_common import add_weights_options, device_name, format_table, positive_int
from .eval.cli import add_eval_parser

PROG = "rsp-zoo"
# Exceptions that describe a problem the user can fix; anything else is a bug and keeps its traceback.
_USER_ERRORS: tuple[type[BaseException], ...] = (ValueError, FileNotFoundError, OSError, ImportError)


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose usage errors are one line, like every other error of the CLI."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{PROG}: error: {message} (see `{self.prog} --help`)\n")


def _user_errors() -> tuple[type[BaseException], ...]:
    from .errors import RspZooError

    return (RspZooError, *_USER_ERRORS)


# ----------------------------------------------------------------------------------------------
# list / info / download / import / verify


def _source_label(entry: dict[str, Any]) -> str:
    source = entry["source"]
    if source["package_file"]:
        return "package"
    if source["hf_hub"]:
        hub = source["hf_hub"]
        return f"hf-hub:{hub['repo_id']}@{hub['revision'][:8]}"
    if source["release_url"]:
        return "release (rsp-zoo import)"
    return "none yet"


def _param_count(entry: dict[str, Any]) -> int:
    """Parameters of the encoder, counted on the meta device (no memory, no weights)."""
    import timm
    import torch

    with torch.device("meta"):
        model = timm.create_model(entry["architecture"], pretrained=False, num_classes=0, **entry["model_kwargs"])
    return sum(p.numel() for p in model.parameters())


def _cache_state(name: str) -> tuple[str | None, str]:
    """(local path or None, state) without touching the network; a corrupt copy reads as 'corrupt'."""
    from . import hub
    from .errors import ChecksumError

    try:
        path = hub.cached_path(name)
    except ChecksumError as err:
        return None, f"corrupt ({err})"
    return (str(path), "cached") if path is not None else (None, "not cached")


def _model_row(name: str) -> dict[str, Any]:
    from .registry import model_info

    entry = model_info(name)
    path, state = _cache_state(name)
    return {
        "name": name,
        "architecture": entry["architecture"],
        "params": _param_count(entry),
        "cached": state == "cached",
        "path": path,
        "source": _source_label(entry),
        "description": entry["description"],
    }


def cmd_list(args: argparse.Namespace) -> int:
    """Print every registry model: name, architecture, parameters, cache state, source."""
    from .registry import list_models

    rows = [_model_row(name) for name in list_models()]
    if args.json:
        print(json.dumps(rows, indent=2))
        return 0
    for row in rows:
        row["params"] = f"{row['params'] / 1e6:.1f}M"
        row["cached"] = "yes" if row["cached"] else "no"
    columns = ("name", "architecture", "params", "cached", "source")
    print(format_table(rows, columns, [c.upper() for c in columns]))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    """Print a model's manifest entry with its cache path, state and the local file's sha256."""
    from .hub import sha256_file
    from .registry import model_info

    entry = model_info(args.name)
    path, state = _cache_state(entry["name"])
    cache = {"state": state, "path": path, "sha256": sha256_file(path) if path else None}
    info = {**entry, "params": _param_count(entry), "cache": cache}
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    width = max(len(k) for k in info)
    for key, value in info.items():
        text = value if isinstance(value, str) else json.dumps(value)
        print(f"{key.ljust(width)}  {text}")
    return 0


def cmd_download(args: argparse.Namespace) -> int:
    """Fetch and verify a model's weights."""
    from . import hub

    print(hub.download(args.name, progress=not args.no_progress))
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """Convert the authors' release checkpoint into the zoo cache."""
    from .convert import import_release

    if not Path(args.file).is_file():
        raise FileNotFoundError(f"release checkpoint {args.file!r} does not exist")
    print(import_release(args.name, args.file))
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    """Check a model's weights hash and golden embedding; exit 1 when a check fails."""
    from .verify import verify

    report = verify(args.name)
    if args.json:
        checks = [{"check": check, "passed": passed, "detail": detail} for check, passed, detail in report.checks]
        path = str(report.path) if report.path else None
        print(json.dumps({"name": report.name, "ok": report.ok, "path": path, "checks": checks}, indent=2))
    else:
        print(report.summary)
    return 0 if report.ok else 1


# ----------------------------------------------------------------------------------------------
# embed / export


def _load_model(args: argparse.Namespace) -> VisionTransformer:
    """The model of ``args.name``, resized to ``--img-size`` when given (preprocessing follows)."""
    import rsp_zoo

    model = rsp_zoo.load(args.name, pretrained=args.pretrained, device=args.device)
    if args.img_size:
        patch = model.patch_embed.patch_size[0]
        if args.img_size % patch:
            raise ValueError(
                f"--img-size {args.img_size} is not a multiple of the patch size {patch} (e.g. {patch * 4})"
            )
        # timm resamples the position table as eager inference would; the preprocessing reads input_size.
        model.set_input_size(img_size=(args.img_size, args.img_size))
        model.pretrained_cfg = {**model.pretrained_cfg, "input_size": (3, args.img_size, args.img_size)}
    return model


def cmd_embed(args: argparse.Namespace) -> int:
    """Embed images / folders / videos and write .npy or .safetensors."""
    from .embed import collect_inputs, embed, save_embeddings

    out = Path(args.out)
    if out.suffix.lower() not in (".npy", ".safetensors"):
        raise ValueError(f"--out {args.out!r} must end in .npy or .safetensors")
    inputs = collect_inputs(args.inputs)  # before loading the model: a typo fails fast
    model = _load_model(args)
    result = embed(
        model,
        inputs,
        output=args.output,
        batch_size=args.batch_size,
        precision=args.precision,
        backend=args.backend,
        frame_step=args.frame_step,
        max_frames=args.max_frames,
        progress=not args.no_progress,
    )
    result.metadata["model"] = args.name
    written = save_embeddings(result, out)
    shape = "x".join(str(v) for v in result.array.shape)
    print(
        f"wrote {shape} {args.output} embeddings ({result.precision}, {result.backend}) "
        f"of {len(inputs)} input(s) to {written[0]}"
    )
    for extra in written[1:]:
        print(f"input order in {extra}")
    return 0


def _format_shape(shape: Sequence[int | str]) -> str:
    return "[" + ", ".join(str(v) for v in shape) + "]"


def cmd_export(args: argparse.Namespace) -> int:
    """Export to ONNX and verify it in ONNX Runtime; exit 1 when the parity check fails."""
    from .onnx_export import export_onnx

    model = _load_model(args)
    real = _real_frames(args.verify_input, model) if args.verify_input else None
    report = export_onnx(
        model,
        args.onnx,
        img_size=None,  # the model's input size (after --img-size)
        dynamic_size=args.dynamic_size,
        opset=args.opset,
        fp16=args.fp16,
        preprocess_in_graph=args.preprocess_in_graph,
        verify=not args.no_verify,
        real_frames=real,
    )
    dtype = "uint8" if report.preprocess_in_graph else "float32"
    print(f"wrote {report.path} (opset {report.opset}, {'fp16' if report.fp16 else 'fp32'} weights)")
    print(f"  input  {report.input_name}: {dtype} {_format_shape(report.input_shape)}")
    for name, shape in report.output_shapes.items():
        print(f"  output {name}: float32 {_format_shape(shape)}")
    for note in report.notes:
        print(f"  {note}")
    if args.no_verify:
        print("parity check skipped (--no-verify)")
        return 0
    for check in report.checks:
        diffs = ", ".join(f"{k} {v:.2e}" for k, v in check.max_abs_diff.items())
        print(
            f"  onnxruntime vs PyTorch, {check.label:6s} batch {check.batch} {check.size[0]}x{check.size[1]}: {diffs}"
        )
    limit = f"{report.tolerance:.0e}" + (" x output scale" if report.fp16 else "")
    verdict = "ok" if report.ok else "FAILED"
    print(f"parity {verdict}: max abs diff {report.max_abs_diff:.2e} (limit {limit})")
    return 0 if report.ok else 1


def _real_frames(path: str, model: VisionTransformer) -> np.ndarray:
    """Up to 7 frames of an image, folder or video, resized to the model's input size: uint8 (N, H, W, 3)."""
    import numpy as np
    from PIL import Image

    from .embed import collect_inputs, iter_frames

    height, width = model.patch_embed.img_size
    frames = []
    for _, frame in iter_frames(collect_inputs([path]), max_frames=7):
        frames.append(np.asarray(Image.fromarray(frame).resize((width, height), Image.BILINEAR)))
        if len(frames) == 7:
            break
    return np.stack(frames)


# ----------------------------------------------------------------------------------------------
# the parser


def _add_model_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("name", metavar="NAME", help="a model name or alias (see `rsp-zoo list`)")
    add_weights_options(parser)
    parser.add_argument(
        "--device", type=device_name, default=None, help="torch device, e.g. cpu or cuda (default: cpu)"
    )
    parser.add_argument(
        "--img-size",
        type=positive_int,
        default=None,
        help="input size (a multiple of the patch size; default the model's)",
    )


def build_parser() -> argparse.ArgumentParser:
    """The ``rsp-zoo`` argument parser with every subcommand."""
    from .embed import BACKENDS, ONNX_MIN_IMAGES, OUTPUTS
    from .onnx_export import DEFAULT_OPSET, MIN_DYNAMIC_SIZE_OPSET
    from .runtime import INFERENCE_PRECISIONS as PRECISIONS
    from .version import __version__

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

    p = sub.add_parser("import", help="import the authors' release checkpoint", description=cmd_import.__doc__)
    p.add_argument("name", metavar="NAME", help="the registry model the checkpoint is (e.g. vit_s16_k400)")
    p.add_argument("file", metavar="FILE", help="the release .pth file")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("verify", help="check a model's hash and golden embedding", description=cmd_verify.__doc__)
    p.add_argument("name", metavar="NAME", help="a model name or alias")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser(
        "embed",
        help="embed images, folders and videos into .npy / .safetensors",
        description="Embed images, folders of images and video files (every frame, or every --frame-step-th) "
        "into one array in input order; the order is recorded in the file (safetensors metadata, or FILE.npy.json).",
    )
    _add_model_options(p)
    p.add_argument("inputs", metavar="INPUT", nargs="+", help="image files, folders of images, video files")
    p.add_argument("--out", required=True, help="output file: .npy or .safetensors")
    p.add_argument(
        "--output",
        choices=OUTPUTS,
        default="cls",
        help="[CLS] vectors (default), patch tokens, or patch grid",
    )
    p.add_argument("--batch-size", type=positive_int, default=32, help="images per forward pass (default 32)")
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="auto (default): bf16 autocast where the hardware has bf16 matrix units, else fp32; see docs/inference.md",
    )
    p.add_argument(
        "--fp32", dest="precision", action="store_const", const="fp32", help="force float32 (same as --precision fp32)"
    )
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help=f"auto (default): ONNX Runtime for fp32 CPU jobs of {ONNX_MIN_IMAGES}+ images (faster), else PyTorch",
    )
    p.add_argument("--frame-step", type=positive_int, default=1, help="keep every n-th video frame (default 1)")
    p.add_argument("--max-frames", type=positive_int, default=None, help="at most this many frames per video")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_embed)

    p = sub.add_parser(
        "export",
        help="export to ONNX, verified in onnxruntime",
        description="Export the encoder to ONNX (outputs `cls` and `patch_tokens`, dynamic batch) and check it in "
        "ONNX Runtime against PyTorch on random and real images at batch 1 and 7; exits 1 when the max abs "
        "difference exceeds 1e-4 (fp32).",
    )
    _add_model_options(p)
    p.add_argument("--onnx", required=True, metavar="OUT", help="the .onnx file to write")
    p.add_argument(
        "--opset",
        type=positive_int,
        default=DEFAULT_OPSET,
        help=f"ONNX opset (default {DEFAULT_OPSET}; --dynamic-size needs >= {MIN_DYNAMIC_SIZE_OPSET})",
    )
    p.add_argument(
        "--dynamic-size", action="store_true", help="let height and width vary (multiples of the patch size)"
    )
    p.add_argument("--fp16", action="store_true", help="float16 weights and compute (float32 inputs/outputs)")
    p.add_argument("--preprocess-in-graph", action="store_true", help="the graph takes uint8 (B, H, W, 3) RGB frames")
    p.add_argument(
        "--verify-input",
        metavar="PATH",
        help="image, folder or video for the real-image check (default: a sample clip)",
    )
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime parity check")
    p.set_defaults(func=cmd_export)

    add_eval_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 failed check or error, 2 usage error)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # `rsp-zoo list | head`: the reader left, nothing is wrong
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - keeps the interpreter's final flush quiet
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
