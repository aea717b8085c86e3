"""Pick the inference engine by measuring it: a short calibration per (model, input size, batch bucket), cached.

:func:`choose_engine` times every engine this machine can run (:func:`candidates`) on a batch of
the job's own frames, interleaved round by round, and keeps the fastest whose [CLS] stays within
the accuracy gate of eager fp32 (lowest cosine >= :data:`MIN_CLS_COSINE`). Eager fp32 is always
measured and wins unless another engine beats it by :data:`WIN_MARGIN`, so the choice is never a
path measured slower than eager fp32.

The choice is cached in ``cache_dir()/calibration.json``, keyed by everything that can change the
answer: the CPU model, thread count, torch / onnxruntime / openvino versions, the weights' sha256,
the input size and the batch bucket. Another key is a miss (measured again); a corrupt file is
treated as empty and rewritten; writers hold a lock and replace the file atomically, so
concurrent jobs lose no entry.

:class:`CalibratedEncoder` is the ``("auto", "auto")`` engine: it calibrates on the first batch of
each (input size, batch bucket) and runs the choice; :func:`encoder` builds it or a fixed
:class:`~rsp_zoo.engine.Encoder`.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from rsp_zoo.data._fileio import atomic_write, locked
from rsp_zoo.runtime import _precision as runtime
from rsp_zoo.runtime._engine import AUTO, Encoder, backend_installed, fastest_engine

MIN_CLS_COSINE = 0.9999
# Another engine must beat eager fp32 by this much: two timed calls on a shared CPU vary by a few percent.
WIN_MARGIN = 1.05
# Batch-size buckets (the smallest bucket >= the batch; the last takes every larger batch) and the
# batch each is measured at: 16 stands for large batches at half the cost of 32.
BATCH_BUCKETS = (1, 8, 32)
MEASURE_BATCH = {1: 1, 8: 8, 32: 16}
TIMED_ROUNDS = 2
CACHE_FILE = "calibration.json"
CACHE_VERSION = 1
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
    Dynamic int8 everywhere: the gate decides (the default ViT-Ti holds it even with the 7-bit
    AVX2 weights, ViT-S/16 does not). Static QDQ int8 is not a candidate: it held the gate on no
    model measured and its calibration takes minutes (docs/inference.md).
    """
    found = [REFERENCE]
    if runtime.cpu_has_native_bf16():
        found.append(("torch", "bf16"))
    if backend_installed("onnxruntime"):
        found += [("onnxruntime", "fp32"), ("onnxruntime", "int8")]
    if backend_installed("openvino"):
        found.append(("openvino", "fp32"))
    return found


def weights_sha256(model: nn.Module) -> str:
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


def cache_key(model: nn.Module, size: tuple[int, int], bucket: int) -> dict[str, Any]:
    """What a cached choice is valid for; any field that differs makes it stale."""
    return {
        "version": CACHE_VERSION,
        "cpu": runtime.cpu_model(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "onnxruntime": _version("onnxruntime"),
        "openvino": _version("openvino"),
        "weights_sha256": weights_sha256(model),
        "size": list(size),
        "bucket": bucket,
        "gate": MIN_CLS_COSINE,
    }


@dataclass
class Choice:
    """A calibrated engine and the measurements behind it (what ``--explain`` prints)."""

    engine: tuple[str, str]
    key: dict[str, Any]
    measured_batch: int
    rates: dict[str, float]  # "backend precision" -> images/s, for the engines that held the gate
    cosines: dict[str, float]  # lowest [CLS] cosine to eager fp32, for every engine that ran
    rejected: dict[str, str] = field(default_factory=dict)  # engine -> why it was not eligible
    measured_at: str = ""
    seconds: float = 0.0  # the calibration's own cost
    source: str = "measured"  # or "cache"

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
            lines.append(
                f"  {label}: {self.rates[label]:.2f} img/s{ratio}, [CLS] cosine {self.cosines[label]:.6f}{mark}"
            )
        for label, why in self.rejected.items():
            lines.append(f"  {label}: not eligible: {why}")
        if self.engine == REFERENCE:
            lines.append(f"  why: no engine holding the gate was {WIN_MARGIN:.2f}x eager fp32 or faster")
        else:
            lines.append(f"  why: the fastest engine whose [CLS] cosine to eager fp32 is >= {MIN_CLS_COSINE}")
        return lines

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "engine": list(self.engine), "source": "measured"}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Choice:
        return cls(**{**data, "engine": tuple(data["engine"]), "source": "cache"})


def cache_path() -> Path:
    """``cache_dir()/calibration.json`` (``$RSP_ZOO_HOME`` moves it with the rest of the cache)."""
    from rsp_zoo.hub._registry import cache_dir

    return cache_dir() / CACHE_FILE


def _entry_id(key: dict[str, Any]) -> str:
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]


def _read_entries(path: Path) -> dict[str, Any]:
    """The cache's entries; {} when the file is missing, unreadable or not what this version writes."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):  # missing, or corrupt (a truncated copy, another program's file)
        return {}
    entries = data.get("entries") if isinstance(data, dict) and data.get("version") == CACHE_VERSION else None
    return {k: v for k, v in entries.items() if isinstance(v, dict)} if isinstance(entries, dict) else {}


def cached_choice(key: dict[str, Any]) -> Choice | None:
    """The cached choice for exactly ``key``, or None (missing, stale or malformed)."""
    entry = _read_entries(cache_path()).get(_entry_id(key))
    if not isinstance(entry, dict) or entry.get("key") != key:
        return None
    try:
        choice = Choice.from_json(entry)
    except (KeyError, TypeError, ValueError):  # a hand-edited or damaged entry: measure again
        return None
    return choice if len(choice.engine) == 2 else None


def store_choice(choice: Choice) -> None:
    """Add ``choice`` to the cache under a lock; the file is replaced atomically (readers see old or new)."""
    path = cache_path()
    with locked(path.with_name(path.name + ".lock")):
        entries = _read_entries(path)
        entries[_entry_id(choice.key)] = choice.to_json()
        oldest = sorted(
            entries, key=lambda k: str(entries[k].get("measured_at", "")) if isinstance(entries[k], dict) else ""
        )
        for stale in oldest[: max(0, len(entries) - MAX_CACHE_ENTRIES)]:
            del entries[stale]
        atomic_write(path, json.dumps({"version": CACHE_VERSION, "entries": entries}, indent=1) + "\n")


def _min_cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(torch.nn.functional.cosine_similarity(a.double(), b.double(), dim=-1).min())


def best_seconds(built: dict[str, Encoder], x: torch.Tensor) -> dict[str, float]:
    """Each engine's fastest call on ``x`` over :data:`TIMED_ROUNDS` rounds, interleaved: a burst of load
    on a shared CPU hits every engine alike, and the minimum is the call least disturbed by it."""
    times: dict[str, list[float]] = {label: [] for label in built}
    for _ in range(TIMED_ROUNDS):
        for label, run in built.items():
            tick = time.perf_counter()
            run(x)
            times[label].append(time.perf_counter() - tick)
    return {label: min(ts) for label, ts in times.items()}


def measure(model: nn.Module, images: torch.Tensor, key: dict[str, Any]) -> tuple[Choice, Encoder]:
    """Time :func:`candidates` on ``images``, tiled to the bucket's batch: (the choice, its built engine)."""
    start = time.perf_counter()
    batch = MEASURE_BATCH[key["bucket"]]
    x = images[torch.arange(batch) % images.shape[0]].float()
    built: dict[str, Encoder] = {}
    cosines: dict[str, float] = {}
    rejected: dict[str, str] = {}
    reference = None
    for engine in candidates():
        label = " ".join(engine)
        try:
            run = Encoder(model, *engine)
            cls = run(x)[0]  # builds (exports, compiles) the engine; also the warm-up call
        except Exception as err:  # a runtime that cannot run this graph here: not eligible, said why
            if engine == REFERENCE:
                raise
            rejected[label] = f"{type(err).__name__}: {str(err).strip().splitlines()[0][:160]}"
            continue
        reference = cls if reference is None else reference
        cosines[label] = _min_cosine(cls, reference)
        if cosines[label] < MIN_CLS_COSINE:
            rejected[label] = f"[CLS] cosine to eager fp32 {cosines[label]:.6f} < {MIN_CLS_COSINE}"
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
        rejected=rejected,
        measured_at=time.strftime("%Y-%m-%d %H:%M:%S %Z"),
        seconds=time.perf_counter() - start,
    )
    return choice, built[best]


def choose_engine(model: nn.Module, images: torch.Tensor, *, use_cache: bool = True) -> tuple[Choice, Encoder]:
    """The engine for ``images``' size and batch bucket: cached, else measured on ``images`` and cached.

    Args:
        model: the encoder (on the CPU).
        images: a normalised (B, 3, H, W) batch of the job's own frames: timed and gated on.
        use_cache: read and write the calibration cache.

    Returns:
        (the :class:`Choice`, an :class:`~rsp_zoo.engine.Encoder` running it).
    """
    size = (int(images.shape[-2]), int(images.shape[-1]))
    key = cache_key(model, size, batch_bucket(int(images.shape[0])))
    cached = cached_choice(key) if use_cache else None
    if cached is not None and cached.engine in candidates():
        return cached, Encoder(model, *cached.engine)
    choice, run = measure(model, images, key)
    if use_cache:
        store_choice(choice)
    return choice, run


class CalibratedEncoder:
    """The ``("auto", "auto")`` engine: per input size and batch bucket, :func:`choose_engine`'s pick
    (measured on the first batch of that kind, or read from its cache), run by an :class:`Encoder`.

    Args:
        model: the encoder; on a GPU the unmeasured :func:`~rsp_zoo.engine.fastest_engine` runs (the
            calibrated runtimes are the CPU's).
        each_bucket: calibrate every new batch bucket of a size; False reuses the engine of the
            size's first bucket (a job's short last batch is not worth a calibration).
    """

    backend, precision = AUTO

    def __init__(self, model: nn.Module, *, each_bucket: bool = True) -> None:
        self._model = model
        self.each_bucket = each_bucket
        self.choices: dict[tuple[tuple[int, int], int], Choice] = {}
        self._delegates: dict[tuple[tuple[int, int], int], Encoder] = {}

    @property
    def checks(self) -> list[str]:
        """One line per verified graph of every engine chosen so far."""
        return [line for run in self._delegates.values() for line in run.checks]

    @property
    def label(self) -> str:
        """Each choice so far, e.g. ``"auto: 224x224 b1 openvino fp32"``."""
        picked = [f"{s[0]}x{s[1]} b{bucket} {' '.join(c.engine)}" for (s, bucket), c in self.choices.items()]
        return "auto" + (": " + ", ".join(picked) if picked else "")

    def __call__(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self._delegate(images)(images)

    def _delegate(self, images: torch.Tensor) -> Encoder:
        size = (int(images.shape[-2]), int(images.shape[-1]))
        key = (size, batch_bucket(int(images.shape[0])))
        if key in self._delegates:
            return self._delegates[key]
        same_size = [k for k in self._delegates if k[0] == size]
        if same_size and not self.each_bucket:
            return self._delegates[same_size[0]]
        device = next(self._model.parameters()).device
        if device.type != "cpu":
            self._delegates[key] = Encoder(self._model, *fastest_engine(device))
        else:
            self.choices[key], self._delegates[key] = choose_engine(self._model, images)
        return self._delegates[key]


def encoder(model: nn.Module, backend: str, precision: str, *, each_bucket: bool = True) -> Encoder | CalibratedEncoder:
    """The engine ``(backend, precision)`` for ``model``: calibrated for ``("auto", "auto")``, else fixed
    (a resolved pair: :func:`rsp_zoo.engine.check_engine`)."""
    if (backend, precision) == AUTO:
        return CalibratedEncoder(model, each_bucket=each_bucket)
    return Encoder(model, backend, precision)
