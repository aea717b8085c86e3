"""Run the encoder through the fastest verified path for the CPU (or GPU) it is on.

An engine is a (backend, precision) pair (docs/inference.md has the measurements behind the choice):

- ``("torch", "bf16")``: the model's weights cast to bfloat16, no autocast. Picked on CPUs with
  bf16 matrix units (AMX, AVX512-BF16) and on CUDA GPUs with bf16.
- ``("onnxruntime", "int8")``: the graph exported, dynamically quantised to int8 and checked by
  cosine against eager fp32 (:mod:`rsp_zoo.onnx_quantize`). Picked on other CPUs.
- ``("torch", "fp32")`` and ``("onnxruntime", "fp32")``: exact, slower; on request.

:class:`Encoder` builds an ONNX graph per input size the first time it sees that size, so one
encoder serves frames of any size (a label-propagation video, a robot camera).
"""

from __future__ import annotations

import copy
import importlib.util
import shutil
import tempfile
import weakref
from pathlib import Path

import torch
from timm.models.vision_transformer import VisionTransformer

from . import runtime
from .errors import RspZooError

BACKENDS = ("auto", "torch", "onnxruntime")
PRECISIONS = ("auto", "fp32", "bf16", "int8")
BACKEND_PRECISIONS = {"torch": ("fp32", "bf16"), "onnxruntime": ("fp32", "int8")}


def fastest_engine(device: torch.device) -> tuple[str, str]:
    """The fastest verified (backend, precision) for ``device``, decided by the detected hardware.

    bf16 weights in PyTorch where :func:`rsp_zoo.runtime.inference_precision` finds bf16 units;
    on a CPU without them, int8 ONNX Runtime when it is installed, else eager fp32.
    """
    precision = runtime.inference_precision("auto", device)
    if device.type == "cpu" and precision == "fp32" and importlib.util.find_spec("onnxruntime") is not None:
        return "onnxruntime", "int8"
    return "torch", precision


def check_engine(backend: str, precision: str, device: torch.device) -> tuple[str, str]:
    """Resolve ``"auto"`` in either field and reject pairs that cannot run; returns (backend, precision).

    A named precision settles the backend (``int8`` runs in ONNX Runtime, ``bf16`` in PyTorch); a
    named backend settles what ``"auto"`` precision means (its fastest precision on this device).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if backend == "onnxruntime" and device.type != "cpu":
        raise ValueError(f"the onnxruntime backend runs on the CPU, the model is on {device}; use --backend torch")
    fast_backend, fast_precision = fastest_engine(device)
    if backend == "auto":
        if precision == "auto":
            return fast_backend, fast_precision
        backend = "onnxruntime" if precision == "int8" else "torch"
        if backend == "onnxruntime" and device.type != "cpu":
            raise ValueError(f"int8 runs in ONNX Runtime on the CPU, the model is on {device}; use --precision bf16")
    if precision == "auto":
        if backend == "torch":
            return backend, runtime.inference_precision("auto", device)
        return backend, "int8"
    if precision not in BACKEND_PRECISIONS[backend]:
        other = "torch" if backend == "onnxruntime" else "onnxruntime"
        allowed = " or ".join(BACKEND_PRECISIONS[backend])
        raise ValueError(f"the {backend} backend runs {allowed}, not {precision}: use --backend {other}")
    return backend, precision


class Encoder:
    """Normalised (B, 3, H, W) images -> ([CLS] (B, D), patch grid (B, h, w, D)), float32, through one engine.

    Args:
        model: an encoder from :func:`rsp_zoo.load` (left unchanged: the engine works on a copy).
        backend, precision: a resolved engine (see :func:`check_engine`).
    """

    def __init__(self, model: VisionTransformer, backend: str, precision: str) -> None:
        if precision not in BACKEND_PRECISIONS.get(backend, ()):
            raise ValueError(f"unknown engine {backend} {precision}: resolve it with check_engine first")
        self.backend, self.precision = backend, precision
        self.patch_size = int(model.patch_embed.patch_size[0])
        self.checks: list[str] = []  # one line per verified graph
        self._sessions: dict[tuple[int, int], object] = {}
        if backend == "torch":
            self._model = copy.deepcopy(model).to(torch.bfloat16) if precision == "bf16" else model
        else:
            self._model = model
            self._folder = Path(tempfile.mkdtemp(prefix="rsp_zoo_engine_"))
            weakref.finalize(self, shutil.rmtree, self._folder, ignore_errors=True)

    @property
    def label(self) -> str:
        """What runs, e.g. ``"torch bf16"`` or ``"onnxruntime int8"``."""
        return f"{self.backend} {self.precision}"

    def __call__(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from .features import extract_features

        grid = (images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size)
        if self.backend == "torch":
            with torch.inference_mode():
                feats = extract_features(self._model, images)
            return feats.cls.float(), feats.patch_grid.float()
        session = self._session(tuple(images.shape[-2:]))  # type: ignore[arg-type]
        cls, tokens = session.run(["cls", "patch_tokens"], {"images": images.float().cpu().numpy()})
        return torch.from_numpy(cls), torch.from_numpy(tokens).reshape(tokens.shape[0], *grid, tokens.shape[-1])

    def _session(self, size: tuple[int, int]):  # an onnxruntime.InferenceSession
        """The verified graph for ``size``: exported (and quantised) on first use."""
        if size in self._sessions:
            return self._sessions[size]
        import onnxruntime as ort

        from .onnx_export import export_onnx

        name = f"encoder_{size[0]}x{size[1]}"
        report = export_onnx(self._model, self._folder / f"{name}.onnx", img_size=size, batch_sizes=(2,))
        if not report.ok:  # never hand back numbers that differ from PyTorch's
            raise RspZooError(f"the ONNX graph differs from PyTorch by {report.max_abs_diff:.1e}; use --backend torch")
        path = report.path
        self.checks.append(f"{size[0]}x{size[1]} fp32 graph: max abs diff {report.max_abs_diff:.1e} (limit 1e-4)")
        if self.precision == "int8":
            from .onnx_quantize import quantize_int8

            quant = quantize_int8(self._model, path, self._folder / f"{name}.int8.onnx", img_size=size)
            self.checks.append(f"{size[0]}x{size[1]} {quant.summary()}")
            if not quant.ok:
                raise RspZooError(
                    f"the int8 graph strays from fp32 ({quant.summary()}); use --precision fp32 on this CPU"
                )
            path = quant.path
        options = ort.SessionOptions()
        options.intra_op_num_threads = torch.get_num_threads()  # one thread setting for both backends
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        self._sessions[size] = session
        return session
