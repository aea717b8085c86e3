"""The probe's report: per-task and mean success with 95% intervals over seeds, as JSON, CSV, a bar chart and GIFs."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import platform
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from ...fileio import atomic_write
from .protocol import DEVIATIONS, Protocol

# Two-sided 95% Student t quantiles by degrees of freedom (df > 30: the normal 1.96).
_T95 = (
    12.706,
    4.303,
    3.182,
    2.776,
    2.571,
    2.447,
    2.365,
    2.306,
    2.262,
    2.228,
    2.201,
    2.179,
    2.160,
    2.145,
    2.131,
    2.120,
    2.110,
    2.101,
    2.093,
    2.086,
    2.080,
    2.074,
    2.069,
    2.064,
    2.060,
    2.056,
    2.052,
    2.048,
    2.045,
    2.042,
)
COLOURS = {"pretrained": (31, 119, 180), "random-init": (190, 190, 190)}


def interval95(values: Sequence[float]) -> tuple[float, float]:
    """(mean, half-width of the 95% t-interval of the mean); the half-width is NaN for one value."""
    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        return float(x.mean()), math.nan
    t = _T95[len(x) - 2] if len(x) - 1 <= len(_T95) else 1.96
    return float(x.mean()), float(t * x.std(ddof=1) / math.sqrt(len(x)))


def cpu_name() -> str:
    """The CPU model as /proc/cpuinfo names it, with the core count."""
    name = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{name} ({os.cpu_count()} cores)"


def _stats(values: list[float]) -> dict[str, Any]:
    if not values:  # nothing finished yet (a partial run's summary)
        return {"per_seed": [], "mean": None, "ci95": None}
    mean, half = interval95(values)
    return {"per_seed": values, "mean": mean, "ci95": None if math.isnan(half) else half}


def summarize(out: Path, *, model: str, tasks: Sequence[str], protocol: Protocol, encoders: Sequence[str]) -> dict:
    """Collect ``out/runs/<encoder>/<task>/seed<k>.json`` into the summary (missing results are left out)."""
    table: dict[str, Any] = {}
    wall = 0.0
    for tag in encoders:
        per_task: dict[str, list[float]] = {}
        by_seed: dict[int, dict[str, float]] = {}
        for task in tasks:
            for seed in range(protocol.seeds):
                path = out / "runs" / tag / task / f"seed{seed}.json"
                if path.is_file():
                    result = json.loads(path.read_text())
                    per_task.setdefault(task, []).append(result["success"])
                    by_seed.setdefault(seed, {})[task] = result["success"]
                    wall += result["wall_s"]
        complete = [s for s, row in by_seed.items() if len(row) == len(tasks)]
        means = [float(np.mean(list(by_seed[s].values()))) for s in sorted(complete)]
        table[tag] = {"tasks": {t: _stats(v) for t, v in per_task.items()}, "mean": _stats(means)}
    return {
        "model": model,
        "protocol": asdict(protocol),
        "tasks": list(tasks),
        "encoders": table,
        "machine": {"cpu": cpu_name(), "python": platform.python_version()},
        "train_and_eval_wall_s": round(wall, 1),
        "deviations_from_cortexbench": list(DEVIATIONS),
    }


def _pct(stats: dict[str, Any] | None) -> str:
    if not stats or not stats["per_seed"]:
        return "-"
    half = stats["ci95"]
    text = f"{100 * stats['mean']:.1f}"
    return f"{text} ± {100 * half:.1f}" if half is not None else text


def format_table(summary: dict[str, Any]) -> str:
    """Success rate (%) per task and mean, ± the 95% interval over seeds, one column per encoder."""
    encoders = list(summary["encoders"])
    rows = [["task", *encoders]]
    for task in summary["tasks"]:
        rows.append([task, *(_pct(summary["encoders"][e]["tasks"].get(task)) for e in encoders)])
    rows.append(["mean", *(_pct(summary["encoders"][e]["mean"]) for e in encoders)])
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def write_csv(path: Path, summary: dict[str, Any]) -> None:
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["encoder", "task", "seeds", "success_mean", "ci95_half_width", "per_seed"])
    for tag, data in summary["encoders"].items():
        for task, stats in [*data["tasks"].items(), ("mean", data["mean"])]:
            if not stats["per_seed"]:
                continue
            ci = "" if stats["ci95"] is None else f"{stats['ci95']:.4f}"
            seeds = " ".join(f"{v:.3f}" for v in stats["per_seed"])
            writer.writerow([tag, task, len(stats["per_seed"]), f"{stats['mean']:.4f}", ci, seeds])
    atomic_write(path, buffer.getvalue())


def bar_chart(summary: dict[str, Any], size: tuple[int, int] = (900, 420)) -> Image.Image:
    """Grouped bars (one group per task and the mean, one bar per encoder) with 95% interval whiskers."""
    width, height = size
    image = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(image)
    left, right, top, bottom = 50, 20, 40, 70
    plot_h = height - top - bottom
    y_of = lambda v: top + plot_h * (1 - v)
    for tick in range(0, 101, 20):
        y = y_of(tick / 100)
        draw.line([(left, y), (width - right, y)], fill=(225, 225, 225))
        draw.text((8, y - 6), f"{tick}%", fill="black")
    groups = [*summary["tasks"], "mean"]
    encoders = list(summary["encoders"])
    group_w = (width - left - right) / len(groups)
    bar_w = group_w * 0.8 / max(len(encoders), 1)
    for g, name in enumerate(groups):
        x0 = left + g * group_w + group_w * 0.1
        for e, tag in enumerate(encoders):
            data = summary["encoders"][tag]
            stats = data["mean"] if name == "mean" else data["tasks"].get(name)
            if not stats or not stats["per_seed"]:
                continue
            xa, xb = x0 + e * bar_w, x0 + (e + 1) * bar_w - 2
            draw.rectangle([xa, y_of(stats["mean"]), xb, y_of(0)], fill=COLOURS.get(tag, (120, 120, 120)))
            if stats["ci95"] is not None:
                xm = (xa + xb) / 2
                lo, hi = max(stats["mean"] - stats["ci95"], 0.0), min(stats["mean"] + stats["ci95"], 1.0)
                draw.line([(xm, y_of(lo)), (xm, y_of(hi))], fill="black", width=2)
        draw.text((x0, height - bottom + 8), name[:18], fill="black")
    draw.text((left, 10), f"MetaWorld BC success, {summary['model']} ({summary['protocol']['name']})", fill="black")
    for e, tag in enumerate(encoders):
        x = width - right - 260 + e * 130
        draw.rectangle([x, 12, x + 12, 24], fill=COLOURS.get(tag, (120, 120, 120)))
        draw.text((x + 16, 12), tag, fill="black")
    return image


def _png_bytes(image: Image.Image, **kwargs: Any) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, **kwargs)
    return buffer.getvalue()


def save_rollout(stem: Path, frames: np.ndarray, success: bool, *, strip_frames: int = 8, gif_step: int = 5) -> None:
    """A rollout as ``<stem>.png`` (a strip of evenly spaced frames) and ``<stem>.gif`` (every ``gif_step``-th)."""
    picks = np.linspace(0, len(frames) - 1, strip_frames).round().astype(int)
    strip = Image.fromarray(np.concatenate([frames[i] for i in picks], axis=1))
    ImageDraw.Draw(strip).text((4, 4), "success" if success else "failure", fill=(255, 255, 255))
    atomic_write(stem.with_suffix(".png"), _png_bytes(strip, format="PNG"))
    gif = [Image.fromarray(f) for f in frames[::gif_step]]
    atomic_write(
        stem.with_suffix(".gif"),
        _png_bytes(gif[0], format="GIF", save_all=True, append_images=gif[1:], duration=80, loop=0),
    )


def write_report(out: Path, summary: dict[str, Any]) -> None:
    """``summary.json``, ``results.csv`` and ``success.png`` in ``out``."""
    atomic_write(out / "summary.json", json.dumps(summary, indent=2))
    write_csv(out / "results.csv", summary)
    atomic_write(out / "success.png", _png_bytes(bar_chart(summary), format="PNG"))
