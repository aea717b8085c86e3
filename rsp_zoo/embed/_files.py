"""Embed images, folders of images and videos into one array, in input order.

``rsp-zoo embed`` is a thin wrapper over :func:`embed` and :func:`save_embeddings`. Every row of
the result is recorded as ``{"source": path, "frame": index or None}`` so the order survives
the trip to disk: in a ``.safetensors`` file's metadata, or beside ``NAME.npy`` in
``NAME.json``.

The fastest verified path is the default (:mod:`rsp_zoo.runtime._engine`; docs/inference.md has the
measurements): on a CPU, for jobs of ``ONNX_MIN_IMAGES`` or more, the engine measured fastest on
the job's first batch with the accuracy gate held (:mod:`rsp_zoo.runtime._calibrate`, cached per machine);
for smaller jobs and on GPUs, bf16 weights where the hardware has bf16 matrix units, else eager
fp32. The result records which path ran (``backend``, ``precision``), why, and the checks of its graphs.
"""

from __future__ import annotations

import errno
import json
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch
from timm.models.vision_transformer import VisionTransformer

from rsp_zoo.data._fileio import IMAGE_SUFFIXES, atomic_path, atomic_write, check_new_output, read_image
from rsp_zoo.data._video import VIDEO_SUFFIXES
from rsp_zoo.runtime import _calibrate as calibrate
from rsp_zoo.runtime._engine import check_engine, is_calibrated

EMBED_OUTPUTS = ("cls", "patch", "grid")  # of data._features.OUTPUTS: what a file of embeddings holds
ONNX_MIN_IMAGES = 64  # below this, the seconds of calibration (exports, checks, timing) cost more than they save


@dataclass(frozen=True)
class InputFile:
    """One input file: an image or a video."""

    path: Path
    kind: str  # "image" or "video"


@dataclass
class Embeddings:
    """The result of :func:`embed`.

    array: (N, D) for ``cls``, (N, h*w, D) for ``patch``, (N, h, w, D) for ``grid``, float32.
    records: one ``{"source": str, "frame": int | None}`` per row, in row order.
    output, precision, backend: what was computed and how (``"torch"`` or ``"onnxruntime"``).
    metadata: extra header fields saved with the array (e.g. ``model``).
    """

    array: np.ndarray
    records: list[dict[str, Any]]
    output: str
    precision: str
    backend: str = "torch"
    metadata: dict[str, Any] = field(default_factory=dict)


def collect_inputs(paths: Iterable[str | Path]) -> list[InputFile]:
    """Expand the command-line inputs: files stay in order, a folder gives its images and videos sorted by name.

    Raises:
        FileNotFoundError: for a path that does not exist (a dangling or looping symlink is named as such).
        ValueError: for a file that is neither an image nor a video, a folder with neither, or
            something that is not a regular file (a device, a pipe).
    """
    found: list[InputFile] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            members = [p for p in sorted(path.iterdir()) if p.is_file() and _kind(p) is not None]
            if not members:
                raise ValueError(f"folder {str(path)!r} holds no images or videos ({_known_suffixes()})")
            found.extend(InputFile(p, _kind(p)) for p in members)  # type: ignore[arg-type]
        elif path.is_file():
            kind = _kind(path)
            if kind is None:
                raise ValueError(f"{str(path)!r} is neither an image nor a video ({_known_suffixes()})")
            found.append(InputFile(path, kind))
        else:
            _not_a_file(path)
    if not found:
        raise ValueError("no inputs given: pass image files, folders of images, or video files")
    return found


def _not_a_file(path: Path) -> NoReturn:
    """Raise the error that says what ``path`` is, when it is neither a file nor a folder."""
    try:
        os.stat(path)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise FileNotFoundError(f"input {str(path)!r} is a symlink loop; point it at a file or folder") from None
        if path.is_symlink():
            target = os.readlink(path)
            raise FileNotFoundError(f"input {str(path)!r} is a broken symlink: {target!r} does not exist") from None
        raise FileNotFoundError(f"input {str(path)!r} does not exist") from None
    raise ValueError(f"input {str(path)!r} is not a regular file or folder (a device, pipe or socket)")


def _kind(path: Path) -> str | None:
    suffix = path.suffix.lower()
    return "image" if suffix in IMAGE_SUFFIXES else "video" if suffix in VIDEO_SUFFIXES else None


def _known_suffixes() -> str:
    return f"images: {' '.join(sorted(IMAGE_SUFFIXES))}; videos: {' '.join(sorted(VIDEO_SUFFIXES))}"


def count_frames(inputs: Sequence[InputFile], *, frame_step: int = 1, max_frames: int | None = None) -> int:
    """How many rows :func:`iter_input_frames` will yield (from the video headers; for the progress bar)."""
    from rsp_zoo.data._video import probe

    total = 0
    for item in inputs:
        if item.kind == "image":
            total += 1
            continue
        n = -(-probe(item.path).num_frames // frame_step)
        total += min(n, max_frames) if max_frames else n
    return total


def iter_input_frames(
    inputs: Sequence[InputFile], *, frame_step: int = 1, max_frames: int | None = None, allow_partial: bool = False
) -> Iterator[tuple[dict[str, Any], np.ndarray]]:
    """Yield ``(record, (H, W, 3) uint8 frame)`` for every image and every ``frame_step``-th video frame.

    Args:
        inputs: from :func:`collect_inputs`.
        frame_step: keep every n-th frame of each video.
        max_frames: at most this many frames per video.
        allow_partial: keep the frames of a truncated video, with a warning (default: an error).
    """
    from rsp_zoo.data import _video as video

    for item in inputs:
        if item.kind == "image":
            yield {"source": str(item.path), "frame": None}, read_image(item.path)
            continue
        decoded = video.iter_frames(item.path, step=frame_step, max_frames=max_frames, allow_partial=allow_partial)
        for i, frame in enumerate(decoded):
            yield {"source": str(item.path), "frame": i * frame_step}, frame


def resolve_engine(backend: str, precision: str, device: torch.device, num_images: int | None) -> tuple[str, str]:
    """The ``(backend, precision)`` a job runs with: :func:`rsp_zoo.runtime.check_engine`, sized for the job.

    With backend ``"auto"`` and precision ``"auto"`` or ``"exact"``, on a CPU and a job of
    ``ONNX_MIN_IMAGES`` or more, the pair itself: the :class:`~rsp_zoo.runtime.CalibratedEngine`
    calibrates on the job's first batch under that precision's gate
    (:func:`rsp_zoo.runtime._calibrate.choose_engine`). A smaller job (or one of unknown size), and any job
    on a GPU, runs :func:`rsp_zoo.runtime.fastest_engine`'s unmeasured choice (bf16 weights where
    the hardware has bf16 units, else eager fp32): calibrating takes seconds, more than it saves.

    Args:
        backend: ``"auto"``, ``"torch"``, ``"onnxruntime"`` or ``"openvino"``.
        precision: ``"auto"``, ``"exact"``, ``"fp32"``, ``"bf16"`` or ``"int8"``.
        device: where the model is.
        num_images: how many images the job has (None: unknown).
    """
    resolved = check_engine(backend, precision, device)
    many = num_images is not None and num_images >= ONNX_MIN_IMAGES
    if is_calibrated(backend, precision) and device.type == "cpu" and many:
        return backend, precision
    return resolved


def engine_reason(requested: tuple[str, str], resolved: tuple[str, str], num_images: int | None) -> str:
    """Why a job that asked for ``requested`` runs ``resolved`` (the calibrated case explains itself)."""
    if not is_calibrated(*requested):
        return f"{' '.join(resolved)}: asked for (--backend {requested[0]} --precision {requested[1]})"
    return (
        f"{' '.join(resolved)}: the unmeasured default (bf16 weights with bf16 matrix units, else eager fp32); "
        f"calibrating is for CPU jobs of {ONNX_MIN_IMAGES}+ images, this one has {num_images}"
    )


def _batched(items: Iterator[Any], size: int) -> Iterator[list[Any]]:
    batch: list[Any] = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield batch
            batch = []
    if batch:
        yield batch


def embed(
    model: VisionTransformer,
    inputs: Sequence[str | Path | InputFile],
    *,
    output: str = "cls",
    batch_size: int = 32,
    precision: str = "auto",
    backend: str = "auto",
    frame_step: int = 1,
    max_frames: int | None = None,
    allow_partial: bool = False,
    progress: bool = True,
) -> Embeddings:
    """Embed images and video frames with ``model``, batched, in input order.

    Args:
        model: an encoder from :func:`rsp_zoo.load` (its ``pretrained_cfg`` gives the preprocessing).
        inputs: image files, folders of images/videos, video files (or :class:`InputFile`).
        output: ``"cls"`` ([CLS] vectors), ``"patch"`` (patch tokens, flattened) or ``"grid"``
            (patch tokens on the patch grid).
        batch_size: images per forward pass.
        precision: ``"auto"``, ``"exact"``, ``"fp32"``, ``"bf16"`` or ``"int8"``; backend: ``"auto"``,
            ``"torch"``, ``"onnxruntime"`` or ``"openvino"``. ``"auto"`` picks the fastest verified pair,
            ``"exact"`` the fastest held to the eager-exact gate (see :func:`resolve_engine`).
        frame_step: keep every n-th frame of each video.
        max_frames: at most this many frames per video.
        allow_partial: embed what a truncated video holds, with a warning, instead of failing.
        progress: show a tqdm progress bar on stderr.

    Raises:
        ValueError, FileNotFoundError: for bad options or unreadable inputs (naming them).
    """
    _check_batching(output, batch_size)
    if frame_step < 1 or (max_frames is not None and max_frames < 1):
        raise ValueError(f"frame_step must be >= 1 and max_frames >= 1 or None, got {frame_step} and {max_frames}")
    if not inputs:
        raise ValueError("no inputs given: pass image files, folders of images, or video files")
    files = list(inputs) if all(isinstance(i, InputFile) for i in inputs) else collect_inputs(inputs)  # type: ignore[arg-type]
    total = count_frames(files, frame_step=frame_step, max_frames=max_frames)
    frames = iter_input_frames(files, frame_step=frame_step, max_frames=max_frames, allow_partial=allow_partial)
    options = {"output": output, "batch_size": batch_size, "precision": precision, "backend": backend}
    return embed_frames(model, frames, total=total, progress=progress, **options)


def _check_batching(output: str, batch_size: int) -> None:
    if output not in EMBED_OUTPUTS:
        raise ValueError(f"output must be one of {', '.join(EMBED_OUTPUTS)}, got {output!r}")
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")


def embed_frames(
    model: VisionTransformer,
    frames: Iterable[tuple[dict[str, Any], np.ndarray]],
    *,
    total: int | None,
    output: str = "cls",
    batch_size: int = 32,
    precision: str = "auto",
    backend: str = "auto",
    progress: bool = True,
) -> Embeddings:
    """Embed ``(record, (H, W, 3) uint8 frame)`` pairs in order: the loop under :func:`embed` (and
    ``rsp-zoo embed --lerobot``), for frames from any source.

    Args:
        total: how many frames will come (None: unknown), for the progress bar and the engine choice
            (:func:`resolve_engine`); the other arguments as :func:`embed`'s.
    """
    from tqdm.auto import tqdm

    from rsp_zoo.data._preprocessing import preprocess as make_preprocess

    _check_batching(output, batch_size)
    requested = (backend, precision)
    backend, precision = resolve_engine(backend, precision, next(model.parameters()).device, total)
    transform = make_preprocess(model)
    rows: list[np.ndarray] = []
    records: list[dict[str, Any]] = []
    run = calibrate.make_engine(model, backend, precision, each_bucket=False)
    with tqdm(total=total, unit="img", desc=f"embed ({run.label})", disable=not progress) as bar:
        for batch in _batched(iter(frames), batch_size):
            cls, grid = run(transform([frame for _, frame in batch]))
            out = cls if output == "cls" else grid if output == "grid" else grid.flatten(1, 2)
            rows.append(out.cpu().numpy())
            records.extend(record for record, _ in batch)
            bar.update(len(batch))
    if not rows:
        raise ValueError("there were no frames to embed")
    if is_calibrated(backend, precision):  # the first batch's bucket is the job's: its engine ran nearly every image
        first = next(iter(run.choices.values()))
        (backend, precision), explain = first.engine, [line for c in run.choices.values() for line in c.explain()]
    else:
        explain = [engine_reason(requested, (backend, precision), total)]
    return Embeddings(
        array=np.concatenate(rows),
        records=records,
        output=output,
        precision=precision,
        backend=backend,
        metadata={
            "model": str(model.pretrained_cfg.get("tag") or model.pretrained_cfg.get("architecture")),
            "checks": run.checks,
            "engine": run.label,
            "explain": explain,
        },
    )


def _header(result: Embeddings) -> dict[str, Any]:
    return {
        **result.metadata,
        "output": result.output,
        "precision": result.precision,
        "backend": result.backend,
        "shape": list(result.array.shape),
        "inputs": result.records,
    }


def _sidecar(path: Path) -> Path:
    """The JSON header beside a ``.npy`` file: ``embeddings.npy`` -> ``embeddings.json``."""
    return path.with_suffix(".json")


def output_files(path: str | Path) -> dict[Path, str]:
    """The files :func:`save_embeddings` writes for ``path``, each with what it is when the user did not name it."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return {path: "", _sidecar(path): f"the input order written beside {path.name}"}
    return {path: ""}


def save_embeddings(result: Embeddings, path: str | Path, *, overwrite: bool = True) -> list[Path]:
    """Write ``result`` as ``.npy`` (+ ``NAME.json`` with the header and input order) or ``.safetensors``.

    With ``overwrite=False`` nothing is written when either file exists (OutputExistsError); a folder
    is always refused (see :func:`rsp_zoo.data.check_new_output`). Returns the files written.
    Raises ValueError for another suffix.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".safetensors"):
        raise ValueError(f"output file {str(path)!r} must end in .npy or .safetensors")
    files = output_files(path)
    for file, role in files.items():  # all before any: a refused sidecar leaves no .npy without its order
        check_new_output(file, overwrite=overwrite, role=role)
    header = _header(result)
    if suffix == ".npy":
        order = json.dumps(header, indent=1) + "\n"
        # Both under temporary names, renamed once both are whole: a failure never leaves a new array
        # beside an old input order.
        with atomic_path(path, overwrite=overwrite) as array, atomic_path(_sidecar(path), overwrite=overwrite) as side:
            with open(array, "wb") as handle:
                np.save(handle, result.array)
            side.write_text(order)
        return list(files)
    from safetensors.numpy import save

    # safetensors metadata is str -> str: the header travels as one JSON string.
    tensors = {"embeddings": np.ascontiguousarray(result.array)}
    atomic_write(path, save(tensors, metadata={"rsp_zoo": json.dumps(header)}), overwrite=overwrite)
    return [path]


def load_embeddings(path: str | Path) -> tuple[np.ndarray, dict[str, Any]]:
    """Read what :func:`save_embeddings` wrote: (array, header with ``inputs``, ``output``, ...)."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        return np.load(path, allow_pickle=False), json.loads(_sidecar(path).read_text())
    from safetensors import safe_open

    with safe_open(str(path), framework="np") as handle:
        header = json.loads((handle.metadata() or {})["rsp_zoo"])
        return handle.get_tensor("embeddings"), header
