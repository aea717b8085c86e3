"""The label-propagation benchmarks as data: one :class:`Benchmark` each, in :data:`BENCHMARKS`.

A description says how its data is read, how frames are resized, which propagation preset the
paper uses (appendix, "Evaluation hyperparameters"), how one video is predicted, where its
predictions live, how a results folder is scored, and which options the benchmark takes.
:func:`rsp_zoo.eval.run.evaluate` runs any of them; ``rsp-zoo eval`` builds its subcommands from them.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rsp_zoo.eval import labelprop, pose, segmentation
from rsp_zoo.eval.datasets import VideoSequence, load_davis, load_jhmdb, load_vip
from rsp_zoo.eval.labelprop import PropagationConfig
from rsp_zoo.eval.pipeline import FrameSize, Propagator
from rsp_zoo.eval.results import Scores

Options = Mapping[str, Any]


def float_list(text: str) -> tuple[float, ...]:
    """``"0.1,0.2"`` -> ``(0.1, 0.2)`` (the type of list-valued options)."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise ValueError(f"expected comma-separated numbers, got {text!r}")
    return values


@dataclass(frozen=True)
class Option:
    """One benchmark-specific option (``--name-with-dashes`` on the command line).

    Attributes:
        name: the keyword of :func:`~rsp_zoo.eval.run.evaluate`.
        default: its value when not given.
        help: one line for ``--help``.
        type: parses the command-line text.
        positive: an integer that must be at least 1 (the command line refuses others).
        for_loader: passed to the benchmark's ``load`` (``split``, ``resolution``).
        changes_predictions: recorded in ``settings.json``, so a resumed run cannot mix two values.
    """

    name: str
    default: Any
    help: str
    type: Callable[[str], Any] = str
    positive: bool = False
    for_loader: bool = False
    changes_predictions: bool = False


@dataclass(frozen=True)
class Output:
    """A kind of prediction: how one video's is made and written, and the files that hold it."""

    predict: Callable[[VideoSequence, Path, Propagator, Options], None]
    paths: Callable[[VideoSequence, Path], list[Path]]


MASKS = Output(segmentation.predict_masks, segmentation.mask_paths)
JOINTS = Output(pose.predict_joints, pose.joints_path)


@dataclass(frozen=True)
class Benchmark:
    """How one benchmark is read, predicted and scored.

    Attributes:
        name: the registry key and ``rsp-zoo eval`` subcommand.
        help, description: for ``--help``.
        load: the dataset reader, ``load(root, sequences=..., **loader options)``.
        frame_size: the default resize.
        output: what is predicted per video (``predict``) and where it lives (``paths``; all present: done).
        score: ``(videos, folder, options)`` -> :class:`Scores` of a results folder.
        options: the benchmark's own options.
        label: the summary's ``benchmark`` value (default: ``name``).
        width_modes: the :class:`FrameSize` modes the command line offers (default: ``frame_size``'s).
        preset: the propagation hyperparameters (default: the paper's, ``labelprop.PRESETS[name]``).
    """

    name: str
    help: str
    description: str
    load: Callable[..., list[VideoSequence]]
    frame_size: FrameSize
    output: Output
    score: Callable[[Iterable[VideoSequence], Path, Options], Scores]
    options: tuple[Option, ...] = ()
    label: str = ""
    width_modes: tuple[str, ...] = ()
    preset: PropagationConfig | None = None

    def __post_init__(self) -> None:
        # frozen: the derived defaults are set through object.__setattr__
        object.__setattr__(self, "label", self.label or self.name)
        object.__setattr__(self, "width_modes", self.width_modes or (self.frame_size.mode,))
        object.__setattr__(self, "preset", self.preset or labelprop.PRESETS[self.name])

    def resolve_options(self, given: Options) -> dict[str, Any]:
        """Every option's value: ``given`` over the defaults; a name the benchmark lacks is refused."""
        known = {o.name: o.default for o in self.options}
        unknown = sorted(set(given) - set(known))
        if unknown:
            raise ValueError(f"{self.name} has no option(s) {unknown}; its options: {sorted(known)}")
        return {**known, **given}

    def load_sequences(
        self, root: str | os.PathLike, sequences: list[str] | None, options: Options
    ) -> list[VideoSequence]:
        """The videos to evaluate (``sequences`` None: the whole split)."""
        return self.load(root, sequences=sequences, **{o.name: options[o.name] for o in self.options if o.for_loader})


BENCHMARKS: dict[str, Benchmark] = {
    b.name: b
    for b in (
        Benchmark(
            name="davis",
            label="davis2017",
            help="DAVIS 2017 semi-supervised video object segmentation (J&F)",
            description="DAVIS 2017 video object segmentation (J&F), scored as the official davis2017-evaluation "
            "does: its global_results / per-sequence_results CSVs are written beside the predictions. The two "
            "width conventions (--width-mode) give different numbers: report which one was used.",
            options=(
                Option("split", "val", "ImageSets/2017 list", for_loader=True),
                Option(
                    "resolution", "480p", "JPEGImages/Annotations sub-folder", for_loader=True, changes_predictions=True
                ),
            ),
            load=load_davis,
            frame_size=FrameSize(480, "floor64"),
            width_modes=("floor64", "full"),
            output=MASKS,
            score=segmentation.davis_scores,
        ),
        Benchmark(
            name="vip",
            help="VIP video part propagation (mIoU)",
            description="VIP video human-part segmentation (mIoU from one confusion matrix). The frame size "
            "(560 short side) is this package's choice: the paper does not state VIP's.",
            options=(
                Option("split", "val", "lists/<split>_videos.txt", for_loader=True),
                Option("num_classes", segmentation.VIP_NUM_CLASSES, "classes incl. background", int, positive=True),
            ),
            load=load_vip,
            frame_size=FrameSize(560, "full"),
            output=MASKS,
            score=segmentation.vip_scores,
        ),
        Benchmark(
            name="jhmdb",
            help="JHMDB pose propagation (PCK)",
            description="JHMDB pose tracking (PCK@0.1, @0.2; the CRW / UVC protocol).",
            options=(
                Option("split", 1, "official split whose test videos to use", int, positive=True, for_loader=True),
                Option("sigma", 0.5, "joint Gaussian std in patch units", float, changes_predictions=True),
                Option(
                    "decode_topk", 3, "pixels averaged to decode a joint", int, positive=True, changes_predictions=True
                ),
                Option("thresholds", (0.1, 0.2), "PCK alphas, comma-separated", float_list),
            ),
            load=load_jhmdb,
            frame_size=FrameSize(320, "square"),
            output=JOINTS,
            score=pose.pck_scores,
        ),
    )
}


def get_benchmark(benchmark: str | Benchmark) -> Benchmark:
    """A benchmark by name (or itself); ValueError naming the known ones."""
    if isinstance(benchmark, Benchmark):
        return benchmark
    if benchmark not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {benchmark!r}; choose one of {sorted(BENCHMARKS)}")
    return BENCHMARKS[benchmark]
