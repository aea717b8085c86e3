"""How an encoder runs: inference engines, the calibrated choice among them, precisions, ONNX.

Internals: ``_precision`` (CPU detection and precision choice), ``_engine`` (one inference path:
a backend and a precision), ``_calibrate`` (the path measured fastest on this CPU under an
accuracy gate, cached), ``_gate`` (the gates: eager-exact and task), ``_onnx_export`` and
``_onnx_quantize`` (ONNX graphs, int8).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rsp_zoo import lazy_exports

if TYPE_CHECKING:
    from rsp_zoo.runtime._calibrate import CalibratedEngine, make_engine
    from rsp_zoo.runtime._engine import BACKENDS, PRECISIONS, Engine, check_engine, fastest_engine
    from rsp_zoo.runtime._onnx_export import ExportReport, export_onnx
    from rsp_zoo.runtime._onnx_quantize import QuantizeReport, quantize_int8
    from rsp_zoo.runtime._precision import cpu_has_native_bf16

_EXPORTS = {
    "BACKENDS": "_engine",
    "PRECISIONS": "_engine",
    "Engine": "_engine",
    "check_engine": "_engine",
    "fastest_engine": "_engine",
    "CalibratedEngine": "_calibrate",
    "make_engine": "_calibrate",
    "export_onnx": "_onnx_export",
    "ExportReport": "_onnx_export",
    "quantize_int8": "_onnx_quantize",
    "QuantizeReport": "_onnx_quantize",
    "cpu_has_native_bf16": "_precision",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
__all__ = [
    "BACKENDS",
    "CalibratedEngine",
    "Engine",
    "ExportReport",
    "PRECISIONS",
    "QuantizeReport",
    "check_engine",
    "cpu_has_native_bf16",
    "export_onnx",
    "fastest_engine",
    "make_engine",
    "quantize_int8",
]
