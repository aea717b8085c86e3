"""``rsp-zoo eval metaworld`` and ``rsp-zoo data metaworld-davis``: parsers and commands."""

from __future__ import annotations

import argparse

from ...cli_common import positive_int
from .env import TASKS
from .protocol import PROTOCOLS


def _tasks(text: str) -> list[str]:
    """argparse type of ``--tasks``: comma-separated names, none empty.

    Dropping empty names would turn ``--tasks ,`` into an empty list, which the run reads as the
    default: all five tasks.
    """
    names = [t.strip() for t in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(
            f"{text!r} holds an empty task name: give comma-separated names (e.g. {','.join(TASKS[:2])}), "
            f"or leave --tasks out for all {len(TASKS)}"
        )
    return names


def _add_common(p: argparse.ArgumentParser, out_help: str) -> None:
    """The options both commands take: --out, --tasks, --no-progress."""
    p.add_argument("--out", required=True, help=out_help)
    p.add_argument("--tasks", type=_tasks, default=list(TASKS), help=f"comma-separated (default: {','.join(TASKS)})")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_metaworld_parser(benchmarks: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``metaworld`` on ``rsp-zoo eval``'s benchmark subparsers."""
    p = benchmarks.add_parser(
        "metaworld",
        help="MetaWorld behaviour cloning on the frozen [CLS] (CortexBench style)",
        description="Behaviour cloning from scripted demos on the frozen [CLS] of 3 frames plus proprioception, "
        "beside the random-init twin of the same architecture (needs pip install 'rsp-zoo[robot]').",
    )
    _add_common(p, "run folder; rerunning with the same settings resumes")
    p.add_argument("--model", required=True, help="registry name or weights file")
    p.add_argument("--protocol", default="quick", choices=sorted(PROTOCOLS), help="default: quick")
    p.add_argument("--seeds", type=positive_int, default=None, help="how many seeds (default: the protocol's)")
    p.add_argument("--demo-cache", default=None, help="demo cache folder (default: OUT/demos)")
    which = p.add_mutually_exclusive_group()
    which.add_argument("--no-baseline", action="store_true", help="skip the random-init twin")
    which.add_argument(
        "--baseline-only",
        action="store_true",
        help="measure the random-init twin alone (it depends only on the architecture: run it while the model "
        "trains; the same command without this flag then resumes the folder)",
    )
    p.set_defaults(func=cmd_metaworld)
    return p


def cmd_metaworld(args: argparse.Namespace) -> int:
    from .probe import run_metaworld
    from .report import format_table

    summary = run_metaworld(
        args.model,
        args.out,
        tasks=args.tasks,
        protocol=args.protocol,
        seeds=args.seeds,
        baseline=not args.no_baseline,
        pretrained=not args.baseline_only,
        demo_cache=args.demo_cache,
        progress=not args.no_progress,
    )
    print(format_table(summary))
    print(f"success rate (%), mean ± 95% interval over seeds; {summary['machine']['cpu']}; results in {args.out}")
    return 0


def add_metaworld_davis_parser(data: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``metaworld-davis`` on ``rsp-zoo data``'s subparsers."""
    from .davis_export import DEFAULT_FRAMES, DEFAULT_HEIGHT

    p = data.add_parser(
        "metaworld-davis",
        help="scripted MetaWorld rollouts with true object masks, in the DAVIS 2017 layout",
        description="Render scripted MetaWorld rollouts and write them as DAVIS 2017 sequences (JPEGImages, "
        "indexed-PNG Annotations from MuJoCo's segmentation, ImageSets); `rsp-zoo eval davis --data DIR` reads them.",
    )
    _add_common(p, "dataset root to write (finished sequences are kept: a cut export resumes)")
    p.add_argument(
        "--frames", type=positive_int, default=DEFAULT_FRAMES, help=f"frames per sequence (default {DEFAULT_FRAMES})"
    )
    p.add_argument(
        "--height", type=positive_int, default=DEFAULT_HEIGHT, help=f"frame height, >= 480 (default {DEFAULT_HEIGHT})"
    )
    p.add_argument("--seed", type=int, default=0, help="layout seed")
    p.set_defaults(func=cmd_metaworld_davis)
    return p


def cmd_metaworld_davis(args: argparse.Namespace) -> int:
    from .davis_export import export_metaworld_davis

    root = export_metaworld_davis(
        args.out,
        tasks=args.tasks,
        frames=args.frames,
        height=args.height,
        seed=args.seed,
        progress=not args.no_progress,
    )
    print(root)
    return 0
