"""``verify(name)``: re-hash a model's local weights and check its golden [CLS] statistics.

The golden record (manifest field ``golden``) holds statistics of the [CLS] embedding of one
fixed synthetic image that goes through the model's full preprocessing (a non-square image, so
the resize and crop are exercised too). Wrong weights, a wrong position table or wrong
preprocessing all move these numbers; :func:`golden_stats` computes the record.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from rsp_zoo.errors import RspZooError
from rsp_zoo.hub import _sources as weights
from rsp_zoo.hub._cache import import_record
from rsp_zoo.hub._registry import model_info

GOLDEN_IMAGE_ID = "rsp_zoo.verify.golden_image/v1 240x320"
GOLDEN_HEAD = 8  # how many leading [CLS] values the record keeps
GOLDEN_ATOL = 2e-3  # float32 differences across CPUs / BLAS builds stay far below this


def golden_image() -> np.ndarray:
    """The fixed synthetic RGB image (240x320 uint8): smooth waves plus a sharp xor texture."""
    y, x = np.mgrid[0:240, 0:320].astype(np.float64)
    red = 127.5 + 127.5 * np.sin(x / 9.0 + y / 23.0)
    green = 127.5 + 127.5 * np.cos(y / 7.0 - x / 31.0)
    blue = (x.astype(np.int64) ^ y.astype(np.int64)) & 255
    return np.stack([red, green, blue], axis=-1).round().clip(0, 255).astype(np.uint8)


def golden_stats(model: torch.nn.Module) -> dict[str, Any]:
    """The manifest's ``golden`` record for a model: [CLS] statistics of :func:`golden_image`."""
    from rsp_zoo.data._preprocessing import preprocess

    batch = preprocess(model)(golden_image())
    param = next(model.parameters())
    with torch.inference_mode():
        cls = model.eval().forward_features(batch.to(param.device, param.dtype))[0, 0].double().cpu()
    return {
        "image": GOLDEN_IMAGE_ID,
        "cls_mean": round(float(cls.mean()), 6),
        "cls_std": round(float(cls.std()), 6),
        "cls_norm": round(float(cls.norm()), 6),
        "cls_head": [round(float(v), 6) for v in cls[:GOLDEN_HEAD]],
        "atol": GOLDEN_ATOL,
    }


def _nonfinite(stats: dict[str, Any]) -> list[str]:
    """The statistics of a record (computed or golden) that are NaN or Inf."""
    bad = [key for key in ("cls_mean", "cls_std", "cls_norm") if not math.isfinite(stats[key])]
    return bad + (["cls_head"] if not all(math.isfinite(v) for v in stats["cls_head"]) else [])


def output_problems(stats: dict[str, Any]) -> list[str]:
    """What is wrong with computed [CLS] statistics on their own: NaN or Inf (empty: nothing)."""
    bad = _nonfinite(stats)
    return [f"the model's [CLS] embedding is not finite ({', '.join(bad)}: {stats})"] if bad else []


def compare_golden(stats: dict[str, Any], golden: dict[str, Any]) -> list[str]:
    """Differences between computed stats and a golden record beyond its ``atol`` (empty: they agree).

    Non-finite statistics, or a golden record with a non-finite value or a tolerance that is not a
    positive finite number, never agree.
    """
    if stats["image"] != golden["image"]:
        return [f"golden record is for image {golden['image']!r}, this version computes {stats['image']!r}"]
    atol = float(golden["atol"])
    problems = output_problems(stats)
    if not (math.isfinite(atol) and atol > 0):
        problems.append(f"the golden record's atol {golden['atol']!r} is not a positive finite number")
    if _nonfinite(golden):
        problems.append(f"the golden record holds non-finite values ({', '.join(_nonfinite(golden))})")
    if problems:
        return problems
    for key in ("cls_mean", "cls_std", "cls_norm"):
        if abs(stats[key] - golden[key]) > atol:
            problems.append(f"{key} {stats[key]:.6f} != {golden[key]:.6f}")
    head = np.abs(np.array(stats["cls_head"]) - np.array(golden["cls_head"]))
    if head.shape != (len(golden["cls_head"]),) or (head > atol).any():
        problems.append(f"cls_head {stats['cls_head']} != {golden['cls_head']}")
    return problems


@dataclass
class VerifyReport:
    """Outcome of :func:`verify`: ``ok`` and one (check, passed, detail) row per check."""

    name: str
    ok: bool
    path: Path | None = None
    checks: list[tuple[str, bool, str]] = field(default_factory=list)

    @property
    def summary(self) -> str:
        """A human-readable report, one line per check."""
        lines = [f"{self.name}: {'OK' if self.ok else 'FAILED'}" + (f" ({self.path})" if self.path else "")]
        lines += [f"  [{'ok' if passed else 'FAIL'}] {check}: {detail}" for check, passed, detail in self.checks]
        return "\n".join(lines)


def _hash_check(entry: dict[str, Any], path: Path, actual: str) -> tuple[bool, str]:
    """(passed, what was compared with what): the manifest's sha256, the import record's, or only the file name."""
    if entry["sha256"]:
        return actual == entry["sha256"], f"{actual} (manifest: {entry['sha256']})"
    record = import_record(path)
    if record is None:
        detail = f"{actual}; no import record: only the file's own hash (its name) was checked, not where it came from"
        return actual == path.stem, detail
    recorded = record.get("sha256")
    if recorded != actual:
        return False, f"{actual} differs from the import record's {recorded} ({path.with_suffix('.json')})"
    return (
        actual == path.stem,
        f"{actual} matches the import record ({path.with_suffix('.json')}; the manifest has none)",
    )


def verify(name: str) -> VerifyReport:
    """Re-hash a model's local weights and compare its golden [CLS] statistics with the manifest.

    Nothing is downloaded. Unknown names raise ValueError; every other problem is a failed check.
    """
    from rsp_zoo.hub._factory import load

    entry = model_info(name)
    report = VerifyReport(name=entry["name"], ok=False)
    try:
        path = weights.cached_path(entry["name"])
    except RspZooError as err:  # a bad copy was found (and removed)
        report.checks.append(("weights", False, str(err)))
        return report
    if path is None:
        report.checks.append(("weights", False, f"not available locally: {weights.how_to_get(entry)}"))
        return report
    report.path = path
    actual = weights.sha256_file(path, use_memo=False)  # re-read the bytes now, not a remembered hash
    passed, detail = _hash_check(entry, path, actual)
    report.checks.append(("sha256", passed, detail))
    if not passed:
        return report
    try:
        stats = golden_stats(load(entry["name"]))
    except RspZooError as err:  # e.g. a file that no longer fits the architecture
        report.checks.append(("load", False, str(err)))
        return report
    if entry["golden"] is None:
        problems = output_problems(stats)
        detail = "; ".join(problems) or f"none recorded in the manifest (hash check only); computed {stats}"
        report.checks.append(("golden", not problems, detail))
    else:
        problems = compare_golden(stats, entry["golden"])
        detail = "; ".join(problems) if problems else f"[CLS] statistics match within {entry['golden']['atol']}"
        report.checks.append(("golden", not problems, detail))
    report.ok = all(passed for _, passed, _ in report.checks)
    return report
