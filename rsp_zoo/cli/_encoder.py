"""The ``rsp-zoo`` subcommands that run the encoder: ``embed`` and ``export``.

Their parsers take option choices from modules that import torch, so :mod:`rsp_zoo.cli` builds
them only when one of them is the command; this module itself imports nothing heavy.
"""

from __future__ import annotations

import argparse
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np
    from timm.models.vision_transformer import VisionTransformer

    from rsp_zoo.runtime._onnx_export import ExportReport

from rsp_zoo.cli._common import MAX_IMAGE_SIDE, add_weights_options, device_name, image_side, positive_int
from rsp_zoo.data._fileio import check_new_output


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


def _out_file(name: str, suffixes: Sequence[str], option: str = "--out") -> Path:
    out = Path(name)
    if out.suffix.lower() not in suffixes:
        raise ValueError(f"{option} {name!r} must end in {' or '.join(suffixes)}")
    return out


def _check_outputs(args: argparse.Namespace, files: Mapping[Path, str], inputs: Sequence[str] = ()) -> None:
    """Refuse, before the model loads, any file the command would write that must not be (``check_new_output``)."""
    if args.name and Path(args.name).is_file():  # a weights file given as the model is read too
        inputs = [*inputs, args.name]
    for file, role in files.items():
        check_new_output(file, overwrite=args.overwrite, inputs=inputs, role=role)


def cmd_embed(args: argparse.Namespace) -> int:
    """Embed images / folders / videos and write .npy or .safetensors (or a LeRobot camera, see --lerobot)."""
    from rsp_zoo.embed._files import collect_inputs, embed, output_files, save_embeddings

    if args.lerobot:
        return _embed_lerobot(args)
    if args.camera:
        raise ValueError("--camera picks a camera of a LeRobot dataset: give the dataset with --lerobot ROOT")
    if args.name is None or not args.inputs:
        raise ValueError("name the model and the inputs: rsp-zoo embed NAME INPUT... --out FILE (or --lerobot ROOT)")
    out = _out_file(args.out, (".npy", ".safetensors"))
    _check_outputs(args, output_files(out), args.inputs)
    inputs = collect_inputs(args.inputs)  # before loading the model: a typo fails fast
    model = _load_model(args)
    frames = {"frame_step": args.frame_step, "max_frames": args.max_frames, "allow_partial": args.allow_partial}
    result = embed(model, inputs, **frames, **_engine_options(args))
    result.metadata["model"] = args.name
    written = save_embeddings(result, out, overwrite=args.overwrite)
    shape = "x".join(str(v) for v in result.array.shape)
    print(
        f"wrote {shape} {args.output} embeddings ({result.backend} {result.precision}) "
        f"of {len(inputs)} input(s) to {written[0]}"
    )
    for check in result.metadata.get("checks", []):
        print(f"  verified {check}")
    if args.explain:
        for line in result.metadata["explain"]:
            print(line)
    for extra in written[1:]:
        print(f"input order in {extra}")
    return 0


def _engine_options(args: argparse.Namespace) -> dict[str, Any]:
    """The options of ``embed`` that every input kind shares: what to compute, how, and the progress bar."""
    return {
        "output": args.output,
        "batch_size": args.batch_size,
        "precision": args.precision,
        "backend": args.backend,
        "progress": not args.no_progress,
    }


def _embed_lerobot(args: argparse.Namespace) -> int:
    """``embed --lerobot ROOT``: every frame of one camera, with the dataset's index columns."""
    import rsp_zoo
    from rsp_zoo.data._lerobot import read_dataset
    from rsp_zoo.embed._lerobot import SUFFIXES, embed_lerobot, save_lerobot_embeddings

    if args.inputs:
        raise ValueError(f"--lerobot embeds the dataset's frames: drop the INPUT files {args.inputs}")
    if args.frame_step != 1 or args.max_frames or args.allow_partial:
        raise ValueError("--frame-step, --max-frames and --allow-partial apply to video files, not to --lerobot")
    out = _out_file(args.out, SUFFIXES)
    _check_outputs(args, {out: ""}, [args.lerobot])  # e.g. not the dataset's own data/chunk-000/file-000.parquet
    read_dataset(args.lerobot).check_cameras([args.camera] if args.camera else None)  # fails fast, before the model
    args.name = args.name or rsp_zoo.DEFAULT_MODEL
    model = _load_model(args)
    result = embed_lerobot(model, args.lerobot, args.camera, **_engine_options(args))
    result.metadata["model"] = args.name
    written = save_lerobot_embeddings(result, out, overwrite=args.overwrite)
    shape = "x".join(str(v) for v in result.array.shape)
    meta = result.metadata
    print(
        f"wrote {shape} {args.output} embeddings ({result.backend} {result.precision}) of every frame of "
        f"{meta['camera']} in {meta['dataset']} (LeRobot {meta['lerobot_version']}) to {written}, "
        "with its index, episode_index and frame_index"
    )
    return 0


def _format_shape(shape: Sequence[int | str]) -> str:
    return "[" + ", ".join(str(v) for v in shape) + "]"


def cmd_export(args: argparse.Namespace) -> int:
    """Export to ONNX and verify it in ONNX Runtime; exit 1 when the parity check fails."""
    from rsp_zoo.runtime._onnx_export import export_onnx

    if args.int8 and (args.fp16 or args.dynamic_size):
        raise ValueError("--int8 quantises a fixed-size fp32 graph: drop --fp16 and --dynamic-size")
    target = _out_file(args.onnx, (".onnx",), "--onnx")
    graph = target.with_name(target.stem + ".fp32.onnx") if args.int8 else target
    files = {target: "", graph: f"the fp32 graph kept beside {target.name}"} if args.int8 else {target: ""}
    _check_outputs(args, files, [args.verify_input] if args.verify_input else [])
    model = _load_model(args)
    real = _real_frames(args.verify_input, model) if args.verify_input else None
    report = export_onnx(
        model,
        graph,
        img_size=None,  # the model's input size (after --img-size)
        dynamic_size=args.dynamic_size,
        opset=args.opset,
        fp16=args.fp16,
        preprocess_in_graph=args.preprocess_in_graph,
        verify=not args.no_verify,
        real_frames=real,
        overwrite=args.overwrite,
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
    else:
        for check in report.checks:
            diffs = ", ".join(f"{k} {v:.2e}" for k, v in check.max_abs_diff.items())
            size = f"{check.size[0]}x{check.size[1]}"
            print(f"  onnxruntime vs PyTorch, {check.label:6s} batch {check.batch} {size}: {diffs}")
        limit = f"{report.tolerance:.0e}" + (" x output scale" if report.fp16 else "")
        print(f"parity {'ok' if report.ok else 'FAILED'}: max abs diff {report.max_abs_diff:.2e} (limit {limit})")
        if not report.ok:
            return 1
    return _quantize(args, model, report, real, target) if args.int8 else 0


def _quantize(
    args: argparse.Namespace, model: VisionTransformer, report: ExportReport, real: np.ndarray | None, target: Path
) -> int:
    """``export --int8``: quantise the verified fp32 graph to ``target`` and check it against fp32."""
    from rsp_zoo.runtime._onnx_quantize import quantize_int8

    size = tuple(model.patch_embed.img_size)
    quant = quantize_int8(
        model,
        report.path,
        target,
        img_size=size,
        preprocess_in_graph=args.preprocess_in_graph,
        real_frames=real,
        verify=not args.no_verify,
        overwrite=args.overwrite,
    )
    print(f"wrote {quant.path} (int8 weights, dynamic int8 activations; fp32 graph kept at {report.path})")
    for note in quant.notes:
        print(f"  {note}")
    print("int8 check skipped (--no-verify)" if args.no_verify else quant.summary())
    return 0 if args.no_verify or quant.ok else 1


def _real_frames(path: str, model: VisionTransformer) -> np.ndarray:
    """Up to 7 frames of an image, folder or video, resized to the model's input size: uint8 (N, H, W, 3)."""
    import numpy as np
    from PIL import Image

    from rsp_zoo.embed._files import collect_inputs, iter_input_frames

    height, width = model.patch_embed.img_size
    frames = []
    for _, frame in iter_input_frames(collect_inputs([path]), max_frames=7):
        frames.append(np.asarray(Image.fromarray(frame).resize((width, height), Image.BILINEAR)))
        if len(frames) == 7:
            break
    return np.stack(frames)


def _add_model_options(parser: argparse.ArgumentParser, *, name_optional: bool = False) -> None:
    if name_optional:  # `embed --lerobot ROOT` may leave it out: the default model
        parser.add_argument(
            "name", metavar="NAME", nargs="?", help="a model name or alias (see `rsp-zoo list`; --lerobot: optional)"
        )
    else:
        parser.add_argument("name", metavar="NAME", help="a model name or alias (see `rsp-zoo list`)")
    add_weights_options(parser)
    parser.add_argument(
        "--device", type=device_name, default=None, help="torch device, e.g. cpu or cuda (default: cpu)"
    )
    parser.add_argument(
        "--img-size",
        type=image_side,
        default=None,
        help=f"input size (a multiple of the patch size, at most {MAX_IMAGE_SIDE}; default the model's)",
    )


def add_embed_parser(sub: argparse._SubParsersAction, help_text: str) -> None:
    from rsp_zoo.embed._files import EMBED_OUTPUTS, ONNX_MIN_IMAGES
    from rsp_zoo.runtime._engine import BACKENDS, PRECISIONS

    p = sub.add_parser(
        "embed",
        help=help_text,
        description="Embed images, folders of images and video files (every frame, or every --frame-step-th) "
        "into one array in input order; the order is recorded in the file (safetensors metadata, or NAME.json "
        "beside NAME.npy). A video that ends before its header's frame count fails (see --allow-partial). "
        "With --lerobot ROOT, every frame of one camera of a local LeRobot dataset (v3.0 or v2.1), in the "
        "dataset's order, with its index, episode_index and frame_index columns (.safetensors or .parquet).",
    )
    _add_model_options(p, name_optional=True)
    p.add_argument("inputs", metavar="INPUT", nargs="*", help="image files, folders of images, video files")
    p.add_argument(
        "--out",
        required=True,
        help="output file: .npy or .safetensors (--lerobot: .safetensors or .parquet, outside the dataset)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --out (and, for NAME.npy, the NAME.json beside it); without it they are refused",
    )
    p.add_argument("--lerobot", metavar="ROOT", help="a local LeRobot dataset root (holding meta/info.json)")
    p.add_argument("--camera", metavar="KEY", help="with --lerobot: the camera, e.g. observation.images.top")
    p.add_argument(
        "--output",
        choices=EMBED_OUTPUTS,
        default="cls",
        help="[CLS] vectors (default), patch tokens, or patch grid",
    )
    p.add_argument("--batch-size", type=positive_int, default=32, help="images per forward pass (default 32)")
    p.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help=f"auto (default): for jobs of {ONNX_MIN_IMAGES}+ images on a CPU, the engine measured fastest here "
        "that holds the accuracy gate against eager fp32 on the job's first batch (cached per machine; without bf16 "
        "units the task gate, which int8 can pass); else bf16 weights where the hardware has bf16 matrix units, or "
        "eager fp32. exact: the same, held to [CLS] cosine >= 0.9999 on every CPU. See docs/inference.md",
    )
    p.add_argument(
        "--fp32", dest="precision", action="store_const", const="fp32", help="force float32 (same as --precision fp32)"
    )
    p.add_argument(
        "--backend",
        choices=BACKENDS,
        default="auto",
        help="auto (default): follows --precision (int8 runs in onnxruntime, bf16 in torch)",
    )
    p.add_argument(
        "--explain", action="store_true", help="print which engine ran and why (the calibration's measurements)"
    )
    p.add_argument("--frame-step", type=positive_int, default=1, help="keep every n-th video frame (default 1)")
    p.add_argument("--max-frames", type=positive_int, default=None, help="at most this many frames per video")
    p.add_argument(
        "--allow-partial",
        action="store_true",
        help="embed the frames of a truncated video (with a warning) instead of failing",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_embed)


def add_export_parser(sub: argparse._SubParsersAction, help_text: str) -> None:
    from rsp_zoo.runtime._onnx_export import DEFAULT_OPSET, MIN_DYNAMIC_SIZE_OPSET

    p = sub.add_parser(
        "export",
        help=help_text,
        description="Export the encoder to ONNX (outputs `cls` and `patch_tokens`, dynamic batch) and check it in "
        "ONNX Runtime against PyTorch on random and real images at batch 1 and 7; exits 1 when the max abs "
        "difference exceeds 1e-4 (fp32).",
    )
    _add_model_options(p)
    p.add_argument("--onnx", required=True, metavar="OUT", help="the .onnx file to write")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing OUT (and OUT.fp32.onnx with --int8); without it they are refused",
    )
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
    p.add_argument(
        "--int8",
        action="store_true",
        help="write the dynamically quantised int8 graph at OUT (the fp32 graph beside it as OUT.fp32.onnx), "
        "checked by [CLS] and patch-token cosine against PyTorch fp32 on real frames; exits 1 below the tolerance",
    )
    p.add_argument("--preprocess-in-graph", action="store_true", help="the graph takes uint8 (B, H, W, 3) RGB frames")
    p.add_argument(
        "--verify-input",
        metavar="PATH",
        help="image, folder or video for the real-image check (default: a sample clip)",
    )
    p.add_argument("--no-verify", action="store_true", help="skip the onnxruntime parity check")
    p.set_defaults(func=cmd_export)
