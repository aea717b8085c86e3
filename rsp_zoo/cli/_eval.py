"""``rsp-zoo eval BENCHMARK``: the label-propagation benchmarks (and the robot probe) from the command line.

``rsp_zoo.cli`` calls :func:`add_eval_parser`. Each label-propagation subcommand is built from its
:class:`~rsp_zoo.eval.suites.Benchmark` description (its preset, frame size and options), so a
benchmark added to ``BENCHMARKS`` gets its subcommand; :func:`cmd_eval` calls
:func:`~rsp_zoo.eval.run.evaluate` (``--model``) or :func:`~rsp_zoo.eval.run.score_results`
(``--results``) and prints the scores (a table, or ``--json``).
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from rsp_zoo.cli._common import add_weights_options, device_name, format_table, image_side, positive_int
from rsp_zoo.cli._robot import add_metaworld_parser
from rsp_zoo.eval.suites import BENCHMARKS, Benchmark

_MODEL_HELP = "a zoo model (`rsp-zoo list`), weights file, hf-hub:ORG/REPO, or any timm ViT name"
_MODES_HELP = {
    "floor64": "width rounded down to a multiple of 64 (the authors': 480x832)",
    "full": "width rounded down to a multiple of the patch (480x880 for 880-wide frames)",
}
_USAGE = (
    " With --model: propagate and score, writing --out (resumable). With --results: score an existing results "
    "folder from any method (its tables go to --out, else into that folder)."
)


def _sequence_list(text: str) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(f"expected comma-separated sequence names, got {text!r}")
    return names


def _shown(value: Any) -> str:
    return ",".join(map(str, value)) if isinstance(value, tuple) else str(value)


def _add_frame_size(p: argparse.ArgumentParser, bench: Benchmark) -> None:
    size = bench.frame_size
    if size.mode == "square":
        p.add_argument(
            "--size", dest="short_side", metavar="SIZE", type=image_side, default=size.short_side,
            help=f"frames resized to SIZE x SIZE (default {size.short_side})",
        )  # fmt: skip
    else:
        p.add_argument(
            "--short-side", type=image_side, default=size.short_side,
            help=f"frame short side in pixels (default {size.short_side})",
        )  # fmt: skip
    if len(bench.width_modes) > 1:
        modes = ", ".join(f"{m}: {_MODES_HELP[m]}" for m in bench.width_modes)
        p.add_argument(
            "--width-mode", choices=bench.width_modes, default=size.mode, help=f"{modes}; default {size.mode}"
        )
    p.set_defaults(width_mode=size.mode)


def _add_benchmark_parser(subparsers: argparse._SubParsersAction, bench: Benchmark) -> argparse.ArgumentParser:
    p = subparsers.add_parser(bench.name, help=bench.help, description=bench.description + _USAGE)
    preset = bench.preset
    p.add_argument(
        "--data", required=True, metavar="PATH", help="the dataset root (see rsp_zoo.eval.datasets for the layout)"
    )
    p.add_argument("--model", metavar="NAME_OR_PATH", help=_MODEL_HELP)
    p.add_argument("--results", metavar="DIR", help="score this results folder instead of running a model")
    p.add_argument("--out", metavar="DIR", help="the results folder (predictions, summary.json, tables, overlays)")
    p.add_argument(
        "--sequences", type=_sequence_list, metavar="A,B", help="only these videos (default: the whole split)"
    )
    add_weights_options(p)
    p.add_argument(
        "--device", type=device_name, default=None, help="torch device for features and propagation "
        "(default: cuda if available)",
    )  # fmt: skip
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
    _add_frame_size(p, bench)
    for option in bench.options:
        p.add_argument(
            "--" + option.name.replace("_", "-"),
            type=positive_int if option.positive else option.type,
            default=option.default,
            help=f"{option.help} (default {_shown(option.default)})",
        )  # fmt: skip
    p.add_argument("--overwrite", action="store_true", help="recompute videos whose predictions are already in --out")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval, benchmark=bench.name)
    return p


def add_eval_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``eval`` with one sub-command per benchmark on a parser's subparsers."""
    evaluate = subparsers.add_parser(
        "eval",
        help="video label propagation benchmarks (DAVIS 2017, VIP, JHMDB) and the MetaWorld probe",
        description="Propagate first-frame labels with patch features and score them as the benchmarks do.",
    )
    bench = evaluate.add_subparsers(dest="benchmark_command", metavar="BENCHMARK", required=True)
    for benchmark in BENCHMARKS.values():
        _add_benchmark_parser(bench, benchmark)

    add_metaworld_parser(bench)  # robot learning: imports metaworld only when run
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


def _run_model(args: argparse.Namespace, bench: Benchmark, options: dict[str, Any]) -> dict[str, Any]:
    """Load ``--model``, propagate over the benchmark, write ``--out``; returns the summary."""
    from rsp_zoo.eval.labelprop import get_preset
    from rsp_zoo.eval.pipeline import FrameSize, ModelFeatures, load_encoder
    from rsp_zoo.eval.run import evaluate

    if not args.out:
        raise ValueError("--out DIR is required with --model: it receives the predictions and the summary")
    config = get_preset(
        bench.name, topk=args.topk, radius=args.radius, queue_size=args.queue, temperature=args.temperature
    )
    device = _device(args.device)
    model = load_encoder(args.model, pretrained=args.pretrained, device=device)
    return evaluate(
        bench,
        args.data,
        args.out,
        ModelFeatures(model, batch_size=args.batch_size, device=device),
        config=config,
        frame_size=FrameSize(args.short_side, args.width_mode),
        sequences=args.sequences,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        model_name=args.model,
        **options,
    )


def _score_folder(args: argparse.Namespace, bench: Benchmark, options: dict[str, Any]) -> dict[str, Any]:
    """Score ``--results``, write its tables (into ``--out``, else the results folder); returns the summary."""
    from rsp_zoo.eval.run import score_results

    scores = score_results(
        bench, args.data, args.results, sequences=args.sequences, progress=not args.no_progress, **options
    )
    scores.write_tables(args.out or args.results)
    return {
        "benchmark": bench.label,
        "results": str(args.results),
        "global": scores.summary,
        "per_sequence": scores.per_sequence,
        "options": options,
    }


def cmd_eval(args: argparse.Namespace) -> int:
    """Handler of ``eval BENCHMARK``: run or score, then print the table (or ``--json``)."""
    bench = BENCHMARKS[args.benchmark]
    options = {o.name: getattr(args, o.name) for o in bench.options}
    if args.model and args.results:
        raise ValueError("give either --model (run and score) or --results (score a folder), not both")
    if args.results:
        summary = _score_folder(args, bench, options)
    elif args.model:
        summary = _run_model(args, bench, options)
    else:
        raise ValueError(f"eval {bench.name} needs --model NAME (to run a model) or --results DIR (to score a folder)")
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_summary(summary)
    return 0
