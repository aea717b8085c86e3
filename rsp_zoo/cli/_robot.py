"""``rsp-zoo eval metaworld`` and ``rsp-zoo data metaworld-davis``: parsers and commands."""

from __future__ import annotations

import argparse
import json
import sys

from rsp_zoo.cli._common import positive_int
from rsp_zoo.data._fileio import check_new_output
from rsp_zoo.envs.metaworld import CAMERA, TASKS
from rsp_zoo.eval.robot.protocol import PROTOCOLS

# What --json prints (those a summary has): the state read-out has no power, cost or vision mark.
JSON_FIELDS = (
    "paired",
    "encoders",
    "per_task",
    "progress",
    "protocol",
    "power",
    "cost",
    "plan",
    "achieved",
    "tasks_without_vision_signal",
)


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


def _add_camera(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--camera",
        default=CAMERA,
        help=f"a scene camera (default {CAMERA}, CortexBench's) or 'random' (a new pose around the workspace "
        "per episode, drawn from its layout seed): judge a model on views it never trained on",
    )


def _add_model_options(p: argparse.ArgumentParser) -> None:
    """--model, --camera and --json: what both evaluation commands take."""
    p.add_argument("--model", required=True, help="registry name or weights file")
    _add_camera(p)
    p.add_argument("--json", action="store_true", help="print one JSON object: paired, encoders, per_task, protocol")


def add_metaworld_parser(benchmarks: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``metaworld`` (and ``metaworld-state``) on ``rsp-zoo eval``'s benchmark subparsers."""
    p = benchmarks.add_parser(
        "metaworld",
        help="MetaWorld behaviour cloning on the frozen [CLS], paired with its random-init twin and controls",
        description="Behaviour cloning from scripted demos on the frozen [CLS] of 3 frames plus proprioception. "
        "The headline is the paired difference to the random-init twin of the same architecture, with a 95% "
        "interval; proprioception only (no image) and oracle state (the simulator's object and goal positions) "
        "are measured in the same run (needs pip install 'rsp-zoo[robot]').",
    )
    _add_common(p, "run folder; rerunning with the same settings resumes")
    p.set_defaults(tasks=None)  # the protocol's: CortexBench's five, or drawer-open for smoke
    _add_model_options(p)
    p.add_argument(
        "--protocol",
        default="default",
        choices=sorted(PROTOCOLS),
        help="default: the cost-optimal seeds x episodes split for about 30 minutes on 2 cores, checkpoint chosen on "
        "validation layouts; precise: the same design with the seeds for +-2.5 points (hours); cortexbench: the best "
        "checkpoint, CortexBench's setting; quick: an earlier default; smoke: the whole path in about a minute. "
        "The projected time and half-width are printed before the run starts",
    )
    p.add_argument(
        "--workers",
        type=positive_int,
        default=None,
        help="processes running the (seed, task) jobs side by side (default: one per core); the results do not "
        "depend on it",
    )
    p.add_argument("--seeds", type=positive_int, default=None, help="how many seeds (default: the protocol's)")
    p.add_argument("--demo-cache", default=None, help="demo cache folder (default: OUT/demos)")
    p.add_argument("--aa", action="store_true", help="also run the model again with other policy seeds (A/A: noise)")
    p.add_argument("--no-controls", action="store_true", help="skip proprio-only and oracle-state")
    p.add_argument("--report-only", action="store_true", help="run nothing: summarise the results in --out")
    p.add_argument(
        "--only",
        type=_tasks,
        default=None,
        help="measure just these comma-separated columns (pretrained, random-init, pretrained-aa, proprio-only, "
        "oracle-state): processes sharing one --out can split a run; a last run without it writes the full summary",
    )
    which = p.add_mutually_exclusive_group()
    which.add_argument("--no-baseline", action="store_true", help="skip the random-init twin")
    which.add_argument(
        "--baseline-only",
        action="store_true",
        help="measure the random-init twin alone (it depends only on the architecture: run it while the model "
        "trains; the same command without this flag then resumes the folder)",
    )
    p.set_defaults(func=cmd_metaworld)
    add_metaworld_state_parser(benchmarks)
    return p


def cmd_metaworld(args: argparse.Namespace) -> int:
    check_new_output(args.out, folder=True)  # resumed run folder: a file there is refused, before MuJoCo starts
    from rsp_zoo.eval.robot.probe import run_metaworld
    from rsp_zoo.eval.robot.report import format_summary

    summary = run_metaworld(
        args.model,
        args.out,
        tasks=args.tasks,
        protocol=args.protocol,
        seeds=args.seeds,
        baseline=not args.no_baseline,
        pretrained=not args.baseline_only,
        controls=not args.no_controls,
        aa=args.aa,
        only=args.only,
        camera=args.camera,
        demo_cache=args.demo_cache,
        progress=not args.no_progress,
        report_only=args.report_only,
        workers=args.workers,
        notify=lambda line: print(line, file=sys.stderr, flush=True),  # stdout stays the table or the JSON
    )
    note = f"success (%), mean [95% paired bootstrap interval]; {summary['machine']['cpu']}"
    return _print_result(
        args, summary, format_summary(summary), f"{note}; results in {args.out} (summary.md, paired.png)"
    )


def _print_result(args: argparse.Namespace, summary: dict, table: str, note: str) -> int:
    """``--json``: the summary's named fields as one object; else the table and a line saying what it shows."""
    if args.json:
        print(json.dumps({k: summary[k] for k in JSON_FIELDS if k in summary}, indent=2))
    else:
        print(table)
        print(note)
    return 0


def add_metaworld_state_parser(benchmarks: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``metaworld-state``: the ridge read-out of positions from the frozen [CLS]."""
    from rsp_zoo.eval.robot.state_probe import DEFAULT_STEPS, STATE_EPISODES

    p = benchmarks.add_parser(
        "metaworld-state",
        help="ridge read-out of hand, object and goal positions from the frozen [CLS] (minutes)",
        description="Noisy scripted MetaWorld episodes; a ridge regression from the frozen [CLS] to the hand, "
        "object and goal positions, fitted and scored on different episodes, with bootstrap intervals, "
        "beside the random-init twin and the controls (needs pip install 'rsp-zoo[robot]').",
    )
    _add_common(p, "run folder (collected episodes are cached there: a cut run resumes)")
    _add_model_options(p)
    p.add_argument(
        "--episodes", type=positive_int, default=STATE_EPISODES, help=f"per task, >= 5 (default {STATE_EPISODES})"
    )
    p.add_argument("--steps", type=positive_int, default=DEFAULT_STEPS, help=f"per episode (default {DEFAULT_STEPS})")
    p.set_defaults(func=cmd_metaworld_state)
    return p


def cmd_metaworld_state(args: argparse.Namespace) -> int:
    check_new_output(args.out, folder=True)  # resumed run folder: a file there is refused, before MuJoCo starts
    from rsp_zoo.eval.robot.state_probe import format_state_table, run_state_probe

    summary = run_state_probe(
        args.model,
        args.out,
        tasks=args.tasks,
        episodes=args.episodes,
        steps=args.steps,
        camera=args.camera,
        progress=not args.no_progress,
    )
    note = f"R^2 on held-out episodes, mean [95% bootstrap interval]; results in {args.out}"
    return _print_result(args, summary, format_state_table(summary), note)


def add_metaworld_davis_parser(data: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``metaworld-davis`` on ``rsp-zoo data``'s subparsers."""
    from rsp_zoo.eval.robot.davis_export import DEFAULT_FRAMES, DEFAULT_HEIGHT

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
    _add_camera(p)
    p.set_defaults(func=cmd_metaworld_davis)
    return p


def cmd_metaworld_davis(args: argparse.Namespace) -> int:
    check_new_output(args.out, folder=True)  # resumed run folder: a file there is refused, before MuJoCo starts
    from rsp_zoo.eval.robot.davis_export import export_metaworld_davis

    root = export_metaworld_davis(
        args.out,
        tasks=args.tasks,
        frames=args.frames,
        height=args.height,
        seed=args.seed,
        camera=args.camera,
        progress=not args.no_progress,
    )
    print(root)
    return 0
