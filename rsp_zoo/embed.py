"""Embed images, folders of images and videos into one array, in input order.

``rsp-zoo embed`` is a thin wrapper over :func:`embed` and :func:`save_embeddings`. Every row of
the result is recorded as ``{"source": path, "frame": index or None}`` so the order survives
the trip to disk: in a ``.safetensors`` file's metadata, or beside ``NAME.npy`` in
``NAME.json``.

The fastest accurate path is the default (docs/inference.md has the measurements):
``precision="auto"`` runs bfloat16 autocast where the hardware has bf16 matrix units (CUDA with
bf16, x86 CPUs with AMX or AVX512-BF16) and float32 elsewhere; ``backend="auto"`` runs fp32 jobs
of ``ONNX_MIN_IMAGES`` or more on a CPU in ONNX Runtime (exported and verified on the fly).
Naming a backend settles the precision ``"auto"`` means: ONNX Runtime runs fp32, so
``backend="onnxruntime"`` with ``precision="auto"`` is fp32 on any CPU; only an explicit
``precision="bf16"`` with it is an error.
"""

from __future__ import annotations

import errno
import functools
import importlib.util
import json
import os
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
import torch
from timm.models.vision_transformer import VisionTransformer

from .errors import RspZooError
from .features import extract_features
from .fileio import IMAGE_SUFFIXES, atomic_write, read_image
from .runtime import autocast, inference_precision
from .video import VIDEO_SUFFIXES

OUTPUTS = ("cls", "patch", "grid")
BACKENDS = ("auto", "torch", "onnxruntime")
ONNX_MIN_IMAGES = 64  # below this, the few seconds of ONNX export cost more than they save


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
    from .video import probe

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
    from . import video

    for item in inputs:
        if item.kind == "image":
            yield {"source": str(item.path), "frame": None}, read_image(item.path)
            continue
        decoded = video.iter_frames(item.path, step=frame_step, max_frames=max_frames, allow_partial=allow_partial)
        for i, frame in enumerate(decoded):
            yield {"source": str(item.path), "frame": i * frame_step}, frame


def resolve_engine(backend: str, precision: str, device: torch.device, num_images: int | None) -> tuple[str, str]:
    """The ``(backend, precision)`` a job runs with.

    A named backend settles what ``precision="auto"`` means: ONNX Runtime runs fp32 on the CPU, so
    there ``"auto"`` is fp32 and only an explicit ``"bf16"`` is a clash. With ``backend="auto"`` the
    precision is resolved for the device (:func:`rsp_zoo.runtime.inference_precision`), and fp32 work
    of at least ``ONNX_MIN_IMAGES`` on a CPU goes to ONNX Runtime: on a CPU without bf16 units it
    runs the fp32 encoder 2.5-3.5x faster than eager PyTorch (docs/inference.md), and exporting
    costs a few seconds, so small jobs stay in PyTorch.

    Args:
        backend: ``"auto"``, ``"torch"`` or ``"onnxruntime"``.
        precision: ``"auto"``, ``"fp32"`` or ``"bf16"``.
        device: where the model is.
        num_images: how many images the job has (None: unknown, stays in PyTorch).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    resolved = inference_precision(precision, device)  # also rejects an unknown precision
    if backend == "onnxruntime":
        if device.type != "cpu":
            raise ValueError(f"the onnxruntime backend runs on the CPU, the model is on {device}; use --backend torch")
        if precision == "bf16":
            raise ValueError("the onnxruntime backend runs fp32, not bf16: drop --precision or use --backend torch")
        return backend, "fp32"
    if backend == "torch":
        return backend, resolved
    usable = device.type == "cpu" and resolved == "fp32" and importlib.util.find_spec("onnxruntime") is not None
    many = num_images is not None and num_images >= ONNX_MIN_IMAGES
    return ("onnxruntime" if usable and many else "torch"), resolved


Runner = Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]


def _torch_runner(model: VisionTransformer, precision: str, device: torch.device) -> Runner:
    def run(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.inference_mode(), autocast(precision, device):
            feats = extract_features(model, images.to(device))
        return feats.cls.float(), feats.patch_grid.float()

    return run


def _onnx_runner(model: VisionTransformer, folder: Path) -> Runner:
    """Export ``model`` at its input size (verified on a small batch) and run it in ONNX Runtime."""
    import onnxruntime as ort

    from .onnx_export import export_onnx

    report = export_onnx(model, folder / "encoder.onnx", batch_sizes=(2,))
    if not report.ok:  # never hand back numbers that differ from PyTorch's
        raise RspZooError(f"the ONNX graph differs from PyTorch by {report.max_abs_diff:.1e}; use --backend torch")
    session = ort.InferenceSession(str(report.path), providers=["CPUExecutionProvider"])
    patch = model.patch_embed.patch_size[0]

    def run(images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        cls, tokens = session.run(["cls", "patch_tokens"], {"images": images.cpu().numpy()})
        grid = (images.shape[-2] // patch, images.shape[-1] // patch)
        return torch.from_numpy(cls), torch.from_numpy(tokens).reshape(tokens.shape[0], *grid, tokens.shape[-1])

    return run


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
        precision: ``"auto"``, ``"fp32"`` or ``"bf16"``; backend: ``"auto"``, ``"torch"`` or
            ``"onnxruntime"``. ``"auto"`` picks the fastest accurate pair (see :func:`resolve_engine`).
        frame_step: keep every n-th frame of each video.
        max_frames: at most this many frames per video.
        allow_partial: embed what a truncated video holds, with a warning, instead of failing.
        progress: show a tqdm progress bar on stderr.

    Raises:
        ValueError, FileNotFoundError: for bad options or unreadable inputs (naming them).
    """
    from tqdm.auto import tqdm

    from .preprocess import preprocess as make_preprocess

    if output not in OUTPUTS:
        raise ValueError(f"output must be one of {', '.join(OUTPUTS)}, got {output!r}")
    if batch_size < 1:
        raise ValueError(f"batch size must be >= 1, got {batch_size}")
    if frame_step < 1 or (max_frames is not None and max_frames < 1):
        raise ValueError(f"frame_step must be >= 1 and max_frames >= 1 or None, got {frame_step} and {max_frames}")
    if not inputs:
        raise ValueError("no inputs given: pass image files, folders of images, or video files")
    files = list(inputs) if all(isinstance(i, InputFile) for i in inputs) else collect_inputs(inputs)  # type: ignore[arg-type]
    device = next(model.parameters()).device
    total = count_frames(files, frame_step=frame_step, max_frames=max_frames)
    backend, precision = resolve_engine(backend, precision, device, total)
    transform = make_preprocess(model)

    frames = iter_input_frames(files, frame_step=frame_step, max_frames=max_frames, allow_partial=allow_partial)
    rows: list[np.ndarray] = []
    records: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="rsp_zoo_embed_") as scratch:
        run = (
            _onnx_runner(model, Path(scratch)) if backend == "onnxruntime" else _torch_runner(model, precision, device)
        )
        with tqdm(total=total, unit="img", desc="embed", disable=not progress) as bar:
            for batch in _batched(frames, batch_size):
                cls, grid = run(transform([frame for _, frame in batch]))
                out = cls if output == "cls" else grid if output == "grid" else grid.flatten(1, 2)
                rows.append(out.cpu().numpy())
                records.extend(record for record, _ in batch)
                bar.update(len(batch))
    return Embeddings(
        array=np.concatenate(rows),
        records=records,
        output=output,
        precision=precision,
        backend=backend,
        metadata={"model": str(model.pretrained_cfg.get("tag") or model.pretrained_cfg.get("architecture"))},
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


def save_embeddings(result: Embeddings, path: str | Path) -> list[Path]:
    """Write ``result`` as ``.npy`` (+ ``NAME.json`` with the header and input order) or ``.safetensors``.

    Returns the files written. Raises ValueError for another suffix.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".safetensors"):
        raise ValueError(f"output file {str(path)!r} must end in .npy or .safetensors")
    header = _header(result)
    if suffix == ".npy":
        sidecar = _sidecar(path)
        atomic_write(path, functools.partial(np.save, arr=result.array))
        atomic_write(sidecar, json.dumps(header, indent=1) + "\n")
        return [path, sidecar]
    from safetensors.numpy import save

    # safetensors metadata is str -> str: the header travels as one JSON string.
    tensors = {"embeddings": np.ascontiguousarray(result.array)}
    atomic_write(path, save(tensors, metadata={"rsp_zoo": json.dumps(header)}))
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
