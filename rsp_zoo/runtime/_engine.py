"""Run the encoder through the fastest verified path for the CPU (or GPU) it is on.

An engine is a (backend, precision) pair (docs/inference.md has the measurements behind the choice):

- ``("torch", "fp32")``: eager PyTorch, the reference every other path is checked against.
- ``("torch", "bf16")``: the model's weights cast to bfloat16, no autocast. The unmeasured default
  on CPUs with bf16 matrix units (AMX, AVX512-BF16) and on CUDA GPUs with bf16.
- ``("onnxruntime", "fp32")`` and ``("openvino", "fp32")``: the exported fp32 graph (checked
  against PyTorch) in ONNX Runtime or OpenVINO (``pip install rsp-zoo[openvino]``).
- ``("onnxruntime", "int8")``: the graph dynamically quantised to int8 and checked by cosine
  against eager fp32 (:mod:`rsp_zoo.runtime._onnx_quantize`); on request.
- ``("auto", "auto")``: per (input size, batch-size bucket), the path
  :func:`rsp_zoo.runtime._calibrate.choose_engine` measured fastest on this CPU with the accuracy gate held
  (:class:`rsp_zoo.runtime.CalibratedEngine`, which runs each choice through an :class:`Engine`); on
  CPUs without bf16 units the gate is the task gate, which int8 can pass (:mod:`rsp_zoo.runtime._gate`).
- ``("auto", "exact")``: the same, held to the eager-exact gate ([CLS] cosine >= 0.9999) on every CPU,
  for users who want features faithful to eager fp32. With a named backend, ``"exact"`` is its fp32.

:class:`Engine` builds a graph per input size the first time it sees that size, so one encoder
serves frames of any size (a label-propagation video, a robot camera).
"""

from __future__ import annotations

import copy
import importlib.util
import shutil
import tempfile
import weakref
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from timm.models.vision_transformer import VisionTransformer

from rsp_zoo.errors import RspZooError
from rsp_zoo.runtime import _precision as runtime

BACKENDS = ("auto", "torch", "onnxruntime", "openvino")
PRECISIONS = ("auto", "exact", "fp32", "bf16", "int8")
BACKEND_PRECISIONS = {"torch": ("fp32", "bf16"), "onnxruntime": ("fp32", "int8"), "openvino": ("fp32",)}
AUTO = ("auto", "auto")
# With backend "auto", these precisions are a calibrated engine: "auto" under the gate the CPU calls
# for, "exact" under the eager-exact gate (rsp_zoo.runtime._gate).
CALIBRATED_PRECISIONS = ("auto", "exact")
# An OpenVINO graph may differ from PyTorch by no more than the exported ONNX graph may.
OPENVINO_TOLERANCE = 1e-4


def backend_installed(backend: str) -> bool:
    """Whether ``backend``'s runtime can be imported (torch always can)."""
    return backend == "torch" or importlib.util.find_spec(backend) is not None


def is_calibrated(backend: str, precision: str) -> bool:
    """Whether ``(backend, precision)`` is a calibrated engine (measured on the job's first batch)."""
    return backend == "auto" and precision in CALIBRATED_PRECISIONS


def fastest_engine(device: torch.device) -> tuple[str, str]:
    """The (backend, precision) to use on ``device`` without measuring, decided by the detected hardware.

    bf16 weights in PyTorch where :func:`~rsp_zoo.runtime._precision.torch_precision` finds bf16 units,
    else eager fp32: without a measurement nothing else is known to be faster on every batch size
    (int8 ONNX Runtime lost to eager at batch 32 on an AVX512 CPU without VNNI). A measured choice
    is :func:`rsp_zoo.runtime._calibrate.choose_engine`'s.
    """
    return "torch", runtime.torch_precision(device)


def check_engine(backend: str, precision: str, device: torch.device) -> tuple[str, str]:
    """Resolve ``"auto"`` in either field and reject pairs that cannot run; returns (backend, precision).

    A named precision settles the backend (``int8`` runs in ONNX Runtime, ``bf16`` in PyTorch); a
    named backend settles what ``"auto"`` precision means (its fastest precision on this device) and
    ``"exact"`` means its fp32. With both unnamed (``"auto"`` or ``"exact"``) the answer is the
    unmeasured default; a job that calibrates keeps the pair instead (:func:`is_calibrated`).
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    if backend in ("onnxruntime", "openvino") and device.type != "cpu":
        raise ValueError(f"the {backend} backend runs on the CPU, the model is on {device}; use --backend torch")
    fast_backend, fast_precision = fastest_engine(device)
    if backend == "auto":
        if precision in CALIBRATED_PRECISIONS:
            return fast_backend, fast_precision
        backend = "onnxruntime" if precision == "int8" else "torch"
        if backend == "onnxruntime" and device.type != "cpu":
            raise ValueError(f"int8 runs in ONNX Runtime on the CPU, the model is on {device}; use --precision bf16")
    if precision == "exact":
        return backend, "fp32"
    if precision == "auto":
        if backend == "torch":
            return backend, runtime.torch_precision(device)
        return backend, "int8" if backend == "onnxruntime" else "fp32"
    if precision not in BACKEND_PRECISIONS[backend]:
        other = next(b for b, allowed in BACKEND_PRECISIONS.items() if precision in allowed)
        allowed = " or ".join(BACKEND_PRECISIONS[backend])
        raise ValueError(f"the {backend} backend runs {allowed}, not {precision}: use --backend {other}")
    return backend, precision


class Engine:
    """Normalised (B, 3, H, W) images -> ([CLS] (B, D), patch grid (B, h, w, D)), float32, through one engine.

    Args:
        model: an encoder from :func:`rsp_zoo.load` (left unchanged: the engine works on a copy).
        backend, precision: a resolved engine (see :func:`check_engine`); ``"auto", "auto"`` is
            :class:`rsp_zoo.runtime.CalibratedEngine`'s (``make_engine`` builds either).
        ort_settings: ONNX Runtime session settings over :data:`ORT_SETTINGS` (benchmarks tune them).
        int8_method: ``"dynamic"`` or ``"static"`` quantisation (:func:`rsp_zoo.runtime.quantize_int8`).
    """

    def __init__(
        self,
        model: VisionTransformer,
        backend: str,
        precision: str,
        *,
        ort_settings: dict[str, object] | None = None,
        int8_method: str = "dynamic",
    ) -> None:
        if precision not in BACKEND_PRECISIONS.get(backend, ()):
            raise ValueError(f"unknown engine {backend} {precision}: resolve it with check_engine first")
        self.backend, self.precision = backend, precision
        self.patch_size = int(model.patch_embed.patch_size[0])
        self.checks: list[str] = []  # one line per verified graph
        self.ort_settings = {**ORT_SETTINGS, **(ort_settings or {})}
        self.int8_method = int8_method
        self._sessions: dict[tuple[int, int], object] = {}
        if backend == "torch":
            self._model = copy.deepcopy(model).to(torch.bfloat16) if precision == "bf16" else model
        else:
            self._model = model
        if backend in ("onnxruntime", "openvino"):
            self._folder = Path(tempfile.mkdtemp(prefix="rsp_zoo_engine_"))
            weakref.finalize(self, shutil.rmtree, self._folder, ignore_errors=True)

    @property
    def label(self) -> str:
        """What runs, e.g. ``"torch bf16"``."""
        return f"{self.backend} {self.precision}"

    def __call__(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        from rsp_zoo.data._features import extract_features

        grid = (images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size)
        if self.backend == "torch":
            with torch.inference_mode():
                feats = extract_features(self._model, images)
            return feats.cls.float(), feats.patch_grid.float()
        run = self._session(tuple(images.shape[-2:]))  # type: ignore[arg-type]
        cls, tokens = run(images.float().cpu().numpy())
        return torch.from_numpy(cls), torch.from_numpy(tokens).reshape(tokens.shape[0], *grid, tokens.shape[-1])

    def _session(self, size: tuple[int, int]) -> Callable[[np.ndarray], list[np.ndarray]]:
        """The verified graph for ``size`` as a function of the images: exported (and quantised) on first use."""
        if size in self._sessions:
            return self._sessions[size]  # type: ignore[return-value]
        from rsp_zoo.runtime._onnx_export import export_onnx

        name = f"encoder_{size[0]}x{size[1]}"
        report = export_onnx(self._model, self._folder / f"{name}.onnx", img_size=size, batch_sizes=(2,))
        if not report.ok:  # never hand back numbers that differ from PyTorch's
            raise RspZooError(f"the ONNX graph differs from PyTorch by {report.max_abs_diff:.1e}; use --backend torch")
        path = report.path
        self.checks.append(f"{size[0]}x{size[1]} fp32 graph: max abs diff {report.max_abs_diff:.1e} (limit 1e-4)")
        if self.precision == "int8":
            from rsp_zoo.runtime._onnx_quantize import quantize_int8

            target = self._folder / f"{name}.int8.onnx"
            quant = quantize_int8(self._model, path, target, img_size=size, method=self.int8_method)
            self.checks.append(f"{size[0]}x{size[1]} {quant.summary()}")
            if not quant.ok:
                raise RspZooError(
                    f"the int8 graph strays from fp32 ({quant.summary()}); use --precision fp32 on this CPU"
                )
            path = quant.path
        run = self._openvino(path, size) if self.backend == "openvino" else self._onnxruntime(path)
        self._sessions[size] = run
        return run

    def _onnxruntime(self, path: Path) -> Callable[[np.ndarray], list[np.ndarray]]:
        session = onnxruntime_session(path, **self.ort_settings)  # type: ignore[arg-type]
        return lambda x: session.run(["cls", "patch_tokens"], {"images": x})

    def _openvino(self, path: Path, size: tuple[int, int]) -> Callable[[np.ndarray], list[np.ndarray]]:
        """The fp32 graph compiled by OpenVINO, held to fp32 (no bf16 / int8 rewrites) and checked against PyTorch."""
        import openvino as ov

        from rsp_zoo.runtime._onnx_export import ExportWrapper, fixed_size_copy

        config = {"INFERENCE_PRECISION_HINT": "f32", "INFERENCE_NUM_THREADS": torch.get_num_threads()}
        compiled = ov.Core().compile_model(str(path), "CPU", config)

        def run(x: np.ndarray) -> list[np.ndarray]:
            out = compiled(x)
            return [np.asarray(out[name]) for name in ("cls", "patch_tokens")]

        x = torch.randn(2, 3, *size, generator=torch.Generator().manual_seed(0))
        with torch.no_grad():
            expected = ExportWrapper(fixed_size_copy(self._model, size))(x)
        diff = max(float(np.abs(g - e.numpy()).max()) for g, e in zip(run(x.numpy()), expected, strict=True))
        if not diff <= OPENVINO_TOLERANCE:
            raise RspZooError(f"the OpenVINO graph differs from PyTorch by {diff:.1e}; use --backend torch")
        self.checks.append(f"{size[0]}x{size[1]} openvino fp32: max abs diff {diff:.1e} (limit 1e-4)")
        return run


# ONNX Runtime session settings of the engine: all graph rewrites; idle threads sleep instead of
# spinning, which was faster on a shared CPU (docs/inference.md); one thread count for both backends.
ORT_SETTINGS: dict[str, object] = {"level": "all", "spinning": False}
ORT_LEVELS = ("basic", "extended", "all")


def onnxruntime_session(path: str | Path, *, level: str = "all", spinning: bool = False) -> object:
    """An ONNX Runtime CPU session on ``path`` with ``torch.get_num_threads()`` threads.

    ``level`` is the graph optimisation level (``basic``, ``extended``, ``all``); ``spinning`` lets
    idle worker threads spin between operators (faster on an idle CPU, a cost on a shared one).
    """
    import onnxruntime as ort

    if level not in ORT_LEVELS:
        raise ValueError(f"level must be one of {', '.join(ORT_LEVELS)}, got {level!r}")
    options = ort.SessionOptions()
    options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, f"ORT_ENABLE_{level.upper()}")
    options.intra_op_num_threads = torch.get_num_threads()
    options.inter_op_num_threads = 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
