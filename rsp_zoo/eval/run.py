"""Run an encoder over a label-propagation benchmark and score it, or score a results folder.

One run (:func:`evaluate`), the same for every benchmark of :data:`~rsp_zoo.eval.suites.BENCHMARKS`:
record the settings, then per video resize and normalise its frames, encode them, propagate
frame 0's labels and write the predictions (:mod:`rsp_zoo.eval.pipeline`); then score
everything written (:func:`score_results`) and write the tables and the summary.

Output folder (``out``)::

    <seq>/00000.png ...            DAVIS / VIP: indexed PNGs, the DAVIS results layout (frame 0 = ground truth)
    <action>/<video>/keypoints.npy JHMDB: (T, 15, 2) predicted (x, y), frame 0 = ground truth
    overlays/<seq>.png             DAVIS / VIP: a strip of frames, prediction over ground truth
    summary.json                   global scores (official names), per-sequence scores, settings, timings
    settings.json                  what the predictions depend on: a rerun with other settings needs ``overwrite``
    per-sequence_results-<split>.csv, global_results-<split>.csv   DAVIS: the official evaluator's tables
    per-sequence.csv               VIP / JHMDB: one row per video

Runs are resumable: a video whose predictions are all on disk is not recomputed unless
``overwrite=True``; every file is written atomically, so an interrupted run never leaves a torn one.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.errors import DatasetError
from rsp_zoo.eval.datasets import VideoSequence
from rsp_zoo.eval.labelprop import PropagationConfig
from rsp_zoo.eval.pipeline import FeatureSource, FrameSize, Propagator
from rsp_zoo.eval.results import Scores
from rsp_zoo.eval.suites import Benchmark, get_benchmark

SUMMARY_FILE = "summary.json"
SETTINGS_FILE = "settings.json"


@dataclass
class RunInfo:
    """Which videos a run computed and which it reused from disk, with its timings in seconds."""

    computed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    feature_seconds: float = 0.0
    propagation_seconds: float = 0.0
    frames: int = 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, with per-frame times over the computed frames."""
        per_frame = max(self.frames, 1)
        return {
            **asdict(self),
            "feature_seconds_per_frame": self.feature_seconds / per_frame,
            "propagation_seconds_per_frame": self.propagation_seconds / per_frame,
        }


def _start_run(out: Path, overwrite: bool, settings: dict[str, Any]) -> None:
    """Create the results folder and record ``settings`` in ``settings.json``.

    Resuming into a folder whose predictions were made with other settings would mix two runs,
    so that is refused unless ``overwrite`` (which recomputes everything).
    """
    out.mkdir(parents=True, exist_ok=True)
    record = out / SETTINGS_FILE
    if record.is_file() and not overwrite:
        previous = json.loads(record.read_text())
        if previous != json.loads(json.dumps(settings)):
            changed = sorted(k for k in settings.keys() | previous.keys() if previous.get(k) != settings.get(k))
            raise ValueError(
                f"{out} holds predictions made with other settings (changed: {', '.join(changed)}); "
                "pass --overwrite (overwrite=True) to recompute them, or choose another output folder"
            )
    atomic_write(record, json.dumps(settings, indent=2) + "\n")


def _predict_all(
    bench: Benchmark,
    sequences: list[VideoSequence],
    out: Path,
    propagator: Propagator,
    options: dict[str, Any],
    *,
    overwrite: bool,
    progress: bool,
) -> RunInfo:
    """Predict every video not already on disk (all of them with ``overwrite``), a progress bar over frames."""
    from tqdm.auto import tqdm

    info = RunInfo()
    with tqdm(total=sum(len(s) for s in sequences), desc=bench.name, unit="frame", disable=not progress) as bar:
        propagator.on_frame = bar.update
        for seq in sequences:
            if not overwrite and all(p.is_file() for p in bench.output.paths(seq, out)):
                info.skipped.append(seq.name)
                bar.update(len(seq))
                continue
            bench.output.predict(seq, out, propagator, options)
            info.computed.append(seq.name)
    info.feature_seconds = propagator.feature_seconds
    info.propagation_seconds = propagator.propagation_seconds
    info.frames = propagator.frames
    return info


def _score(
    bench: Benchmark, sequences: list[VideoSequence], folder: Path, options: dict[str, Any], progress: bool
) -> Scores:
    from tqdm.auto import tqdm

    if not folder.is_dir():
        raise DatasetError(f"results folder {folder} does not exist")
    for seq in sequences:
        paths = bench.output.paths(seq, folder)
        missing = [p for p in paths if not p.is_file()]
        if missing:
            raise DatasetError(
                f"no result for sequence {seq.name!r}: {missing[0]} is missing ({len(missing)} of {len(paths)} "
                "files); run the model first or point --results at a complete results folder"
            )
    videos: Iterable[VideoSequence] = tqdm(sequences, desc="scoring", unit="video", disable=not progress)
    return bench.score(videos, folder, options)


def score_results(
    benchmark: str | Benchmark,
    data_root: str | os.PathLike,
    results_dir: str | os.PathLike,
    *,
    sequences: list[str] | None = None,
    progress: bool = False,
    **options: Any,
) -> Scores:
    """Score a results folder in the benchmark's layout, from any method, as the benchmark's evaluator does.

    Args:
        benchmark: ``"davis"``, ``"vip"``, ``"jhmdb"`` (or a :class:`~rsp_zoo.eval.suites.Benchmark`).
        data_root: the dataset root with the ground truth.
        results_dir: the predictions (DAVIS / VIP: ``<seq>/<frame>.png`` indexed PNGs of the annotations'
            size; JHMDB: ``<action>/<video>/keypoints.npy``).
        sequences: a subset of the split (default: all).
        progress: show a progress bar.
        **options: the benchmark's options (``split``, ``resolution``, ``num_classes``, ``thresholds``, ...).

    Returns:
        The scores; ``write_tables(folder)`` writes the benchmark's CSV tables.
    """
    bench = get_benchmark(benchmark)
    options = bench.resolve_options(options)
    return _score(bench, bench.load_sequences(data_root, sequences, options), Path(results_dir), options, progress)


def evaluate(
    benchmark: str | Benchmark,
    data_root: str | os.PathLike,
    out_dir: str | os.PathLike,
    features: FeatureSource,
    *,
    config: PropagationConfig | None = None,
    frame_size: FrameSize | None = None,
    sequences: list[str] | None = None,
    overwrite: bool = False,
    progress: bool = True,
    model_name: str | None = None,
    **options: Any,
) -> dict[str, Any]:
    """Propagate a benchmark's first-frame labels with ``features``, write the results folder and score it.

    Args:
        benchmark: ``"davis"``, ``"vip"``, ``"jhmdb"`` (or a :class:`~rsp_zoo.eval.suites.Benchmark`).
        data_root: the dataset root (layouts: :mod:`rsp_zoo.eval.datasets`).
        out_dir: the results folder (created; reruns skip finished videos).
        features: a feature source, e.g. ``ModelFeatures(rsp_zoo.load("vit_s16_k400"))``.
        config: propagation settings (default: the paper's preset for the benchmark).
        frame_size: frame resizing (default: the benchmark's, e.g. DAVIS 480 short side, width floored to 64).
        sequences: a subset of the split (default: all).
        overwrite: recompute videos whose predictions are already on disk.
        progress: show a progress bar.
        model_name: recorded in the settings and the summary.
        **options: the benchmark's options (see ``BENCHMARKS[name].options``).

    Returns:
        The summary written to ``summary.json``: ``global`` (the official names, e.g. ``J&F-Mean``),
        ``per_sequence``, ``options``, ``settings`` and ``run`` (videos computed / skipped, timings).
    """
    bench = get_benchmark(benchmark)
    options = bench.resolve_options(options)
    config = config or bench.preset
    frame_size = frame_size or bench.frame_size
    seqs = bench.load_sequences(data_root, sequences, options)
    out = Path(out_dir)
    settings = {
        "propagation": asdict(config),
        "frame_size": asdict(frame_size),
        "patch_size": int(features.patch_size),
        "model": model_name,
        **{o.name: options[o.name] for o in bench.options if o.changes_predictions},
    }
    _start_run(out, overwrite, settings)
    propagator = Propagator(features, config, frame_size)
    info = _predict_all(bench, seqs, out, propagator, options, overwrite=overwrite, progress=progress)
    scores = _score(bench, seqs, out, options, progress=False)
    scores.write_tables(out)
    summary = {
        "benchmark": bench.label,
        "model": model_name,
        "global": scores.summary,
        "per_sequence": scores.per_sequence,
        "options": options,
        "settings": settings,
        "run": info.as_dict(),
    }
    atomic_write(out / SUMMARY_FILE, json.dumps(summary, indent=2) + "\n")
    return summary


def score_davis(data_root: str | os.PathLike, results_dir: str | os.PathLike, **kwargs: Any) -> Scores:
    """``score_results("davis", ...)``: DAVIS 2017 scores of a results folder (``.summary["J&F-Mean"]``, ...)."""
    return score_results("davis", data_root, results_dir, **kwargs)
