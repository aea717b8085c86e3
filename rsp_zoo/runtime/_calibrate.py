"""Pick the inference engine by measuring it: a short calibration per (model, input size, batch bucket), cached.

:func:`choose_engine` times every engine this machine can run (:func:`candidates`) on a batch of
the job's own frames, interleaved round by round, and keeps the fastest that holds the accuracy
gate against eager fp32 on that batch (:mod:`rsp_zoo.runtime._gate`): the eager-exact gate (lowest
[CLS] cosine >= :data:`MIN_CLS_COSINE`) for ``precision="exact"`` and on CPUs with bf16 units,
else the task gate (the neighbours label propagation and a probe read, beside a cosine floor),
which int8 can pass. Eager fp32 is always measured and wins unless another engine beats it by
:data:`WIN_MARGIN`, so the choice is never a path measured slower than eager fp32.

The choice is cached in ``cache_dir()/calibration.json``, keyed by everything that can change the
answer: the CPU model, thread count, torch / onnxruntime / openvino versions, the weights' sha256,
the input size, the batch bucket and the gate. Another key is a miss (measured again). The file is the
user's to edit, so nothing in it is trusted as is: a corrupt file or entry (not JSON, a NaN or
string rate, an unknown engine, a key edited away from its id, a choice that never held the
gate it names) is named in one warning, ignored, and replaced by a new measurement; the gate's
thresholds are the code's, never the file's; and a cached choice other than eager fp32 is gated
again against eager fp32 on the job's first batch before it is used (:func:`recheck`). Writers hold a lock and
replace the file atomically, so concurrent jobs lose no entry.

:class:`CalibratedEngine` is the ``("auto", "auto")`` engine: it calibrates on the first batch of
each (input size, batch bucket) and runs the choice; :func:`encoder` builds it or a fixed
:class:`~rsp_zoo.runtime.Engine`.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import time
import warnings
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import torch
from torch import nn

from rsp_zoo.data._fileio import atomic_write, locked
from rsp_zoo.runtime import _precision as runtime
from rsp_zoo.runtime._calibration_cache import CACHE_FILE as CACHE_FILE  # re-exported: the name was calibrate's
from rsp_zoo.runtime._calibration_cache import (
    CACHE_VERSION,
    cache_path,
    entry_id,
    entry_problem,
    key_problem,
    read_entries,
)
from rsp_zoo.runtime._engine import Engine, backend_installed, fastest_engine, is_calibrated
from rsp_zoo.runtime._gate import EXACT, GATES, MEASURES, TASK, Gate, agreement, gate_problem

MIN_CLS_COSINE = EXACT.min_cls_cosine
# Another engine must beat eager fp32 by this much: two timed calls on a shared CPU vary by a few percent.
WIN_MARGIN = 1.05
# Batch-size buckets (the smallest bucket >= the batch; the last takes every larger batch) and the
# batch each is measured at: 16 stands for large batches at half the cost of 32.
BATCH_BUCKETS = (1, 8, 32)
MEASURE_BATCH = {1: 1, 8: 8, 32: 16}
TIMED_ROUNDS = 2
MAX_CACHE_ENTRIES = 256
REFERENCE = ("torch", "fp32")


def batch_bucket(batch: int) -> int:
    """The bucket of a batch size: 1, 8 (2-8) or 32 (9 and over)."""
    if batch < 1:
        raise ValueError(f"batch size must be >= 1, got {batch}")
    return next((b for b in BATCH_BUCKETS if batch <= b), BATCH_BUCKETS[-1])


def candidates() -> list[tuple[str, str]]:
    """The engines worth timing on this CPU, eager fp32 (the reference) first.

    bf16 weights only with bf16 matrix units (emulated bf16 is several times slower than fp32).
    Dynamic int8 everywhere: the gate decides (the default ViT-Ti holds even the exact gate with
    the 7-bit AVX2 weights; ViT-S/16 holds the task gate only). Static QDQ int8 is not a candidate:
    it held the exact gate on no model measured and its calibration takes minutes (docs/inference.md).
    """
    found = [REFERENCE]
    if runtime.cpu_has_native_bf16():
        found.append(("torch", "bf16"))
    if backend_installed("onnxruntime"):
        found += [("onnxruntime", "fp32"), ("onnxruntime", "int8")]
    if backend_installed("openvino"):
        found.append(("openvino", "fp32"))
    return found


def tensors_sha256(model: nn.Module) -> str:
    """sha256 over the names and bytes of ``model``'s state dict: which weights a result was measured with."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def gate_for(precision: str) -> Gate:
    """The gate of a calibrated ``precision``: ``"exact"``'s is :data:`~rsp_zoo.runtime._gate.EXACT`;
    ``"auto"``'s the task gate on CPUs without bf16 units (where int8 is the one path past fp32's
    speed), else the exact one (bf16 weights hold it there and are faster)."""
    if precision not in ("auto", "exact"):
        raise ValueError(f"a calibrated engine's precision is auto or exact, got {precision!r}")
    return TASK if precision == "auto" and not runtime.cpu_has_native_bf16() else EXACT


def cache_key(model: nn.Module, size: tuple[int, int], bucket: int, gate: Gate = EXACT) -> dict[str, Any]:
    """What a cached choice is valid for; any field that differs makes it stale."""
    return {
        "version": CACHE_VERSION,
        "cpu": runtime.cpu_model(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "onnxruntime": _version("onnxruntime"),
        "openvino": _version("openvino"),
        "tensors_sha256": tensors_sha256(model),
        "size": list(size),
        "bucket": bucket,
        "gate": gate.key(),
    }


@dataclass
class Choice:
    """A calibrated engine and the measurements behind it (what ``--explain`` prints)."""

    engine: tuple[str, str]
    key: dict[str, Any]
    measured_batch: int
    rates: dict[str, float]  # "backend precision" -> images/s, for the engines that held the gate
    cosines: dict[str, float]  # lowest [CLS] cosine to eager fp32, for every engine that ran
    gate: str = EXACT.name  # the gate that admitted every timed engine (rsp_zoo.runtime._gate.GATES)
    measures: dict[str, dict[str, float | None]] = field(default_factory=dict)  # engine -> the task gate's
    rejected: dict[str, str] = field(default_factory=dict)  # engine -> why it was not eligible
    measured_at: str = ""
    seconds: float = 0.0  # the calibration's own cost
    source: str = "measured"  # or "cache"
    notes: list[str] = field(default_factory=list)  # this run's cache checks, for explain(); not stored

    def explain(self) -> list[str]:
        """Human-readable lines: the choice, where it came from, each engine's speed and cosine."""
        size = "x".join(str(v) for v in self.key["size"])
        where = (
            f"measured now in {self.seconds:.1f} s"
            if self.source == "measured"
            else f"from the calibration cache ({cache_path()}), measured {self.measured_at}"
        )
        lines = [
            f"engine for {size} inputs, batch bucket {self.key['bucket']}: {' '.join(self.engine)} ({where}; "
            f"timed at batch {self.measured_batch} on {self.key['cpu']}, {self.key['threads']} threads)"
        ]
        base = self.rates.get(" ".join(REFERENCE))
        for label in sorted(self.rates, key=self.rates.get, reverse=True):  # type: ignore[arg-type]
            mark = "  <- chosen" if label == " ".join(self.engine) else ""
            ratio = f" ({self.rates[label] / base:.2f}x eager fp32)" if base else ""
            kept = self.measures.get(label, {})
            kept_text = "".join(f", {MEASURES[k]} {v:.3f}" for k, v in kept.items() if v is not None)
            lines.append(
                f"  {label}: {self.rates[label]:.2f} img/s{ratio}, [CLS] cosine {self.cosines[label]:.6f}"
                f"{kept_text}{mark}"
            )
        for label, why in self.rejected.items():
            lines.append(f"  {label}: not eligible: {why}")
        if self.engine == REFERENCE:
            lines.append(f"  why: no engine holding the {self.gate} gate was {WIN_MARGIN:.2f}x eager fp32 or faster")
        else:
            lines.append(f"  why: the fastest engine that holds the {self.gate} gate ({GATES[self.gate].describe()})")
        return lines + [f"  {note}" for note in self.notes]

    def to_json(self) -> dict[str, Any]:
        stored = {k: v for k, v in asdict(self).items() if k != "notes"}
        return {**stored, "engine": list(self.engine), "source": "measured"}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Choice:
        """The choice of a cache entry that :func:`entry_problem` passed (other fields are ignored)."""
        names = {f.name for f in fields(cls)} - {"engine", "source", "notes"}
        return cls(**{k: v for k, v in data.items() if k in names}, engine=tuple(data["engine"]), source="cache")


def lookup(key: dict[str, Any]) -> tuple[Choice | None, str | None]:
    """(The cached choice for exactly ``key`` or None, why the cache could not give it): the reason, naming
    the file and the field, is None on a hit and on a plain miss (no such entry, no file)."""
    path = cache_path()
    entries, problem = read_entries(path)
    name = entry_id(key)
    if problem or name not in entries:
        return None, problem and f"{path} {problem}"
    problem = entry_problem(entries[name], " ".join(REFERENCE))
    problem = problem or key_problem(entries[name]["key"], key)
    if problem:
        return None, f"{path}: entry {name}: {problem}"
    return Choice.from_json(entries[name]), None


def cached_choice(key: dict[str, Any]) -> Choice | None:
    """The cached choice for exactly ``key``, or None (missing, stale or malformed: :func:`lookup` says why)."""
    return lookup(key)[0]


def store_choice(choice: Choice) -> None:
    """Add ``choice`` to the cache under a lock; the file is replaced atomically (readers see old or new).

    Entries that are no record of a gated measurement (:func:`entry_problem`) or whose key was edited
    away from their id are dropped, not carried on.
    """
    path = cache_path()
    with locked(path.with_name(path.name + ".lock")):
        reference = " ".join(REFERENCE)
        entries = {
            k: v
            for k, v in read_entries(path)[0].items()
            if entry_problem(v, reference) is None and entry_id(v["key"]) == k
        }
        entries[entry_id(choice.key)] = choice.to_json()
        oldest = sorted(entries, key=lambda k: str(entries[k].get("measured_at", "")))
        for stale in oldest[: max(0, len(entries) - MAX_CACHE_ENTRIES)]:
            del entries[stale]
        atomic_write(path, json.dumps({"version": CACHE_VERSION, "entries": entries}, indent=1) + "\n")


def _why(err: Exception) -> str:
    """An error in one line: its type and the first line of its message."""
    lines = str(err).strip().splitlines()
    return f"{type(err).__name__}: {lines[0][:160]}" if lines else type(err).__name__


def best_seconds(built: dict[str, Engine], x: torch.Tensor) -> dict[str, float]:
    """Each engine's fastest call on ``x`` over :data:`TIMED_ROUNDS` rounds, interleaved: a burst of load
    on a shared CPU hits every engine alike, and the minimum is the call least disturbed by it."""
    times: dict[str, list[float]] = {label: [] for label in built}
    for _ in range(TIMED_ROUNDS):
        for label, run in built.items():
            tick = time.perf_counter()
            run(x)
            times[label].append(time.perf_counter() - tick)
    return {label: min(ts) for label, ts in times.items()}


def measure(
    model: nn.Module,
    images: torch.Tensor,
    key: dict[str, Any],
    excluded: dict[str, str] | None = None,
    gate: Gate = EXACT,
) -> tuple[Choice, Engine]:
    """Time :func:`candidates` on ``images``, tiled to the bucket's batch: (the choice, its built engine).

    ``excluded``: engine label -> why it is not eligible (a cached choice that failed :func:`recheck`).
    ``gate``: what an engine must hold against eager fp32, on the job's own frames (not their tiling:
    a repeated frame would be its own nearest neighbour).
    """
    start = time.perf_counter()
    batch = MEASURE_BATCH[key["bucket"]]
    x = images[torch.arange(batch) % images.shape[0]].float()
    own = min(batch, images.shape[0])
    built: dict[str, Engine] = {}
    cosines: dict[str, float] = {}
    measures: dict[str, dict[str, float | None]] = {}
    rejected: dict[str, str] = {}
    reference = None
    for engine in candidates():
        label = " ".join(engine)
        if label in (excluded or {}) and engine != REFERENCE:
            rejected[label] = excluded[label]  # type: ignore[index]
            continue
        try:
            run = Engine(model, *engine)
            out = tuple(t[:own] for t in run(x))  # builds (exports, compiles) the engine; also the warm-up call
        except Exception as err:  # a runtime that cannot run this graph here: not eligible, said why
            if engine == REFERENCE:
                raise
            rejected[label] = _why(err)
            continue
        reference = out if reference is None else reference
        agreed = agreement(reference, out)  # type: ignore[arg-type]
        cosines[label] = agreed.cls_cosine
        measures[label] = agreed.measures
        problem = gate_problem(gate, agreed) if engine != REFERENCE else None  # NaN never holds a gate
        if problem:
            rejected[label] = problem
            continue
        built[label] = run
    rates = {label: batch / seconds for label, seconds in best_seconds(built, x).items()}
    reference_label = " ".join(REFERENCE)
    best = max(rates, key=rates.get)  # type: ignore[arg-type]
    if rates[best] < WIN_MARGIN * rates[reference_label]:
        best = reference_label
    choice = Choice(
        engine=tuple(best.split()),  # type: ignore[arg-type]
        key=key,
        measured_batch=batch,
        rates=rates,
        cosines=cosines,
        gate=gate.name,
        measures=measures if gate.minimums else {},
        rejected=rejected,
        measured_at=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        seconds=time.perf_counter() - start,
    )
    return choice, built[best]


def choose_engine(
    model: nn.Module, images: torch.Tensor, *, use_cache: bool = True, gate: Gate = EXACT
) -> tuple[Choice, Engine]:
    """The engine for ``images``' size and batch bucket: cached, else measured on ``images`` and cached.

    Args:
        model: the encoder (on the CPU).
        images: a normalised (B, 3, H, W) batch of the job's own frames: timed and gated on.
        use_cache: read and write the calibration cache.
        gate: what every engine must hold against eager fp32 (:func:`gate_for` a precision).

    Returns:
        (the :class:`Choice`, an :class:`~rsp_zoo.runtime.Engine` running it).
    """
    size = (int(images.shape[-2]), int(images.shape[-1]))
    key = cache_key(model, size, batch_bucket(int(images.shape[0])), gate)
    cached, problem = lookup(key) if use_cache else (None, None)
    excluded: dict[str, str] = {}
    if cached is not None:
        run, note = recheck(model, cached.engine, images, gate)
        if run is not None:
            cached.notes += [note] if note else []
            return cached, run
        excluded[" ".join(cached.engine)] = note
        problem = f"{cache_path()}: entry {entry_id(key)}: the cached {' '.join(cached.engine)} {note}"
    if problem:  # one line, then measured again: the new entry replaces the bad one
        warnings.warn(f"{problem}; ignored, measuring again", UserWarning, stacklevel=2)
    choice, run = measure(model, images, key, excluded, gate)
    if problem:
        choice.notes.append(f"calibration cache not used: {problem}")
    if use_cache:
        try:
            store_choice(choice)
        except OSError as err:  # the cache only saves time: a job never fails on it
            warnings.warn(f"{cache_path()} not updated: {err}", UserWarning, stacklevel=2)
    return choice, run


def recheck(
    model: nn.Module, engine: tuple[str, str], images: torch.Tensor, gate: Gate = EXACT
) -> tuple[Engine | None, str]:
    """A cached ``engine``, checked before it runs a job: (its :class:`Engine`, a line on the check), or
    (None, why it must not run).

    The cached record alone is no proof (the file may have been edited), so the engine's output on
    ``images``, the job's first batch, is held to ``gate`` against eager fp32's. Eager fp32 is the
    reference itself: not re-run.
    """
    if engine not in candidates():
        return None, "is an engine this machine does not run"
    if engine == REFERENCE:
        return Engine(model, *engine), ""
    x = images.float()
    try:
        run = Engine(model, *engine)
        out = run(x)
    except Exception as err:  # the cached runtime cannot run here any more (its own graph check failed)
        return None, f"failed on this job's first batch: {_why(err)}"
    agreed = agreement(Engine(model, *REFERENCE)(x), out)
    problem = gate_problem(gate, agreed)  # NaN fails too
    if problem:
        return None, f"strays on this job's first batch: {problem}"
    return run, f"re-checked on this job's first batch, {gate.name} gate held: {agreed.describe()}"


class CalibratedEngine:
    """The ``("auto", "auto")`` and ``("auto", "exact")`` engines: per input size and batch bucket,
    :func:`choose_engine`'s pick under :func:`gate_for` ``precision`` (measured on the first batch of
    that kind, or read from its cache), run by an :class:`Engine`.

    Args:
        model: the encoder; on a GPU the unmeasured :func:`~rsp_zoo.runtime.fastest_engine` runs (the
            calibrated runtimes are the CPU's).
        precision: ``"auto"`` (the task gate on CPUs without bf16 units) or ``"exact"`` (the
            eager-exact gate everywhere).
        each_bucket: calibrate every new batch bucket of a size; False reuses the engine of the
            size's first bucket (a job's short last batch is not worth a calibration).
    """

    backend = "auto"

    def __init__(self, model: nn.Module, *, precision: str = "auto", each_bucket: bool = True) -> None:
        self.gate = gate_for(precision)
        self.precision = precision
        self._model = model
        self.each_bucket = each_bucket
        self.choices: dict[tuple[tuple[int, int], int], Choice] = {}
        self._delegates: dict[tuple[tuple[int, int], int], Engine] = {}

    @property
    def checks(self) -> list[str]:
        """One line per verified graph of every engine chosen so far."""
        return [line for run in self._delegates.values() for line in run.checks]

    @property
    def label(self) -> str:
        """Each choice so far, e.g. ``"auto: 224x224 b1 openvino fp32"``."""
        picked = [f"{s[0]}x{s[1]} b{bucket} {' '.join(c.engine)}" for (s, bucket), c in self.choices.items()]
        return self.precision + (": " + ", ".join(picked) if picked else "")

    def __call__(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._delegate(images)(images)

    def _delegate(self, images: torch.Tensor) -> Engine:
        size = (int(images.shape[-2]), int(images.shape[-1]))
        key = (size, batch_bucket(int(images.shape[0])))
        if key in self._delegates:
            return self._delegates[key]
        same_size = [k for k in self._delegates if k[0] == size]
        if same_size and not self.each_bucket:
            return self._delegates[same_size[0]]
        device = next(self._model.parameters()).device
        if device.type != "cpu":
            self._delegates[key] = Engine(self._model, *fastest_engine(device))
        else:
            self.choices[key], self._delegates[key] = choose_engine(self._model, images, gate=self.gate)
        return self._delegates[key]


def make_engine(
    model: nn.Module, backend: str, precision: str, *, each_bucket: bool = True
) -> Engine | CalibratedEngine:
    """The engine ``(backend, precision)`` for ``model``: calibrated for ``("auto", "auto")`` and
    ``("auto", "exact")``, else fixed (a resolved pair: :func:`rsp_zoo.runtime.check_engine`)."""
    if is_calibrated(backend, precision):
        return CalibratedEngine(model, precision=precision, each_bucket=each_bucket)
    return Engine(model, backend, precision)
