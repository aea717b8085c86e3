"""``rsp-zoo eval davis|vip|jhmdb``: label-propagation benchmarks from the command line.

``rsp_zoo.cli`` calls :func:`add_eval_parser`; each benchmark parses its options, calls one
function of :mod:`rsp_zoo.eval.run` and prints the scores (a table, or ``--json``).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from ..cli_common import add_weights_options, device_name, format_table, positive_int
from . import labelprop
from .run import VIP_NUM_CLASSES

_MODEL_HELP = "a zoo model (`rsp-zoo list`), weights file, hf-hub:ORG/REPO, or any timm ViT name"
_DAVIS_HELP = (
    "DAVIS 2017 video object segmentation (J&F). With --model: propagate and score, writing --out. With "
    "--results: score an existing results folder of indexed PNGs from any method, as the official "
    "davis2017-evaluation does (its global_results / per-sequence_results CSVs go to --out, else into the folder)."
)


def _sequence_list(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated sequence names, got {text!r}")
    return names


def _add_common(p: argparse.ArgumentParser, benchmark: str, *, model_required: bool) -> None:
    preset = labelprop.PRESETS[benchmark]
    p.add_argument(
        "--data", required=True, metavar="PATH", help="the dataset root (see rsp_zoo.eval.datasets for the layout)"
    )
    p.add_argument("--model", required=model_required, metavar="NAME_OR_PATH", help=_MODEL_HELP)
    p.add_argument("--out", metavar="DIR", help="the results folder (predictions, summary.json, tables, overlays)")
    p.add_argument(
        "--sequences", type=_sequence_list, metavar="A,B", help="only these videos (default: the whole split)"
    )
    add_weights_options(p)
    p.add_argument(
        "--device",
        type=device_name,
        default=None,
        help="torch device for features and propagation (default: cuda if available)",
    )
    p.add_argument("--batch-size", type=positive_int, default=8, help="frames per forward pass (default 8)")
    p.add_argument("--topk", type=positive_int, default=None, help=f"neighbours kept (default {preset.topk})")
    p.add_argument(
        "--radius", type=int, default=None, help=f"window radius in patches, -1 for none (default {preset.radius})"
    )
    p.add_argument(
        "--queue", type=int, default=None, help=f"previous frames kept as context (default {preset.queue_size})"
    )
    p.add_argument(
        "--temperature", type=float, default=None, help=f"affinity temperature (default {preset.temperature})"
    )
    p.add_argument("--overwrite", action="store_true", help="recompute videos whose predictions are already in --out")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval, benchmark=benchmark)


def add_eval_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``eval`` with the sub-commands ``davis``, ``vip`` and ``jhmdb`` on a parser's subparsers."""
    evaluate = subparsers.add_parser(
        "eval",
        help="video label propagation benchmarks (DAVIS 2017, VIP, JHMDB)",
        description="Propagate first-frame labels with patch features and score them as the benchmarks do.",
    )
    bench = evaluate.add_subparsers(dest="benchmark_command", metavar="BENCHMARK", required=True)

    p = bench.add_parser(
        "davis",
        help="DAVIS 2017 semi-supervised J&F",
        description=_DAVIS_HELP,
    )
    _add_common(p, "davis", model_required=False)
    p.add_argument("--results", metavar="DIR", help="score this results folder instead of running a model")
    p.add_argument("--split", default="val", help="ImageSets/2017 list (default val)")
    p.add_argument("--resolution", default="480p", help="JPEGImages/Annotations sub-folder (default 480p)")
    p.add_argument("--short-side", type=positive_int, default=480, help="frame short side in pixels (default 480)")
    p.add_argument(
        "--width-mode",
        choices=("floor64", "full"),
        default="floor64",
        help="floor64: width rounded down to a multiple of 64 (the authors': 480x832), "
        "full: to a multiple of the patch (480x880 for 880-wide frames); default floor64",
    )

    p = bench.add_parser("vip", help="VIP part propagation mIoU", description="VIP video part segmentation (mIoU).")
    _add_common(p, "vip", model_required=True)
    p.add_argument("--split", default="val", help="lists/<split>_videos.txt (default val)")
    p.add_argument("--short-side", type=positive_int, default=560, help="frame short side in pixels (default 560)")
    p.add_argument(
        "--num-classes",
        type=positive_int,
        default=VIP_NUM_CLASSES,
        help=f"classes incl. background (default {VIP_NUM_CLASSES})",
    )

    p = bench.add_parser("jhmdb", help="JHMDB pose propagation PCK", description="JHMDB pose tracking (PCK@0.1, @0.2).")
    _add_common(p, "jhmdb", model_required=True)
    p.add_argument("--split", type=positive_int, default=1, help="official split whose test videos to use (default 1)")
    p.add_argument("--size", type=positive_int, default=320, help="frames resized to SIZE x SIZE (default 320)")
    p.add_argument("--sigma", type=float, default=0.5, help="joint Gaussian std in patch units (default 0.5)")
    p.add_argument("--decode-topk", type=positive_int, default=3, help="pixels averaged to decode a joint (default 3)")
    return evaluate


def _device(name: str | None) -> str:
    import torch

    if name:
        return name
    return "cuda" if torch.cuda.is_available() else "cpu"


def _print_summary(summary: dict[str, Any]) -> None:
    glob = {k: v for k, v in summary["global"].items() if isinstance(v, float)}
    print(format_table([glob], list(glob)))
    rows = [
        {"Sequence": name, **{k: v for k, v in s.items() if isinstance(v, float)}}
        for name, s in summary["per_sequence"].items()
    ]
    if rows:
        print()
        print(format_table(rows, list(rows[0])))


def score_results(args: argparse.Namespace) -> dict[str, Any]:
    """``eval davis --results``: the official scores of a results folder, its tables written."""
    from .run import score_davis

    report = score_davis(
        args.data,
        args.results,
        split=args.split,
        resolution=args.resolution,
        sequences=args.sequences,
        progress=not args.no_progress,
    )
    report.write_tables(args.out or args.results, args.split)
    return {
        "benchmark": "davis2017",
        "split": args.split,
        "results": str(args.results),
        "global": report.summary,
        "per_sequence": report.per_sequence(),
    }


def run_benchmark(args: argparse.Namespace) -> dict[str, Any]:
    """Load ``--model``, propagate over the benchmark, write ``--out``; returns the summary."""
    from . import run

    if not args.out:
        raise ValueError("--out DIR is required with --model: it receives the predictions and the summary")
    config = labelprop.get_preset(
        args.benchmark, topk=args.topk, radius=args.radius, queue_size=args.queue, temperature=args.temperature
    )
    device = _device(args.device)
    model = run.load_encoder(args.model, pretrained=args.pretrained, device=device)
    features = run.ModelFeatures(model, batch_size=args.batch_size, device=device)
    common = dict(
        config=config,
        sequences=args.sequences,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        model_name=args.model,
    )
    if args.benchmark == "davis":
        size = run.FrameSize(args.short_side, args.width_mode)
        return run.evaluate_davis(
            args.data, args.out, features, frame_size=size, split=args.split, resolution=args.resolution, **common
        )
    if args.benchmark == "vip":
        size = run.FrameSize(args.short_side, "full")
        return run.evaluate_vip(
            args.data, args.out, features, frame_size=size, split=args.split, num_classes=args.num_classes, **common
        )
    size = run.FrameSize(args.size, "square")
    return run.evaluate_jhmdb(
        args.data,
        args.out,
        features,
        frame_size=size,
        split=args.split,
        sigma=args.sigma,
        decode_topk=args.decode_topk,
        **common,
    )


def cmd_eval(args: argparse.Namespace) -> int:
    """Handler of ``eval BENCHMARK``: run or score, then print the table (or ``--json``)."""
    if getattr(args, "results", None):
        if args.model:
            raise ValueError("give either --model (run and score) or --results (score a folder), not both")
        summary = score_results(args)
    elif args.model:
        summary = run_benchmark(args)
    else:
        raise ValueError("eval davis needs --model NAME (to run a model) or --results DIR (to score a folder)")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary)
    return 0
