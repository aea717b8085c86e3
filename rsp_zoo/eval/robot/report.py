"""The probe's report: paired differences with 95% intervals, every source's success, the controls and the
cost, as JSON, Markdown, CSV, a PNG of the differences and rollout GIFs.

All figures are success in percentage points. The estimator is :mod:`.stats`'s two-stage paired bootstrap.
"""

from __future__ import annotations

import io
import json
import os
import platform
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.eval.results import write_csv
from rsp_zoo.eval.robot import stats
from rsp_zoo.eval.robot.protocol import (
    CONTROLS,
    DEVIATIONS,
    PROGRESS_RULE,
    RENDER_MODES,
    SELECTION_RULES,
    SUCCESS_RULE,
    Protocol,
    train_steps,
)
from rsp_zoo.runtime._precision import cpu_model

HEADLINE = ("pretrained", "random-init")
# (a, b): "a - b" is reported when both ran. The A/A pairs measure the noise; the last flags tasks without vision.
AA_PAIRS = (("pretrained", "pretrained-aa"), ("proprio-only", "proprio-only-aa"))
PAIRS = (HEADLINE, *AA_PAIRS, ("random-init", "proprio-only"))
VISION_PAIR = "random-init - proprio-only"
COLUMNS = ("pretrained", "random-init", "proprio-only", "oracle-state")
TARGET_HALF_WIDTH = 5.0  # points on the mean over tasks: the yardstick's aim (docs/robot-learning.md)
MAX_EPISODES_PROJECTED = 64  # cap on the projected test episodes per seed (infinite when seeds do not differ)
COLOURS = ((31, 119, 180), (214, 39, 40), (255, 127, 14), (120, 120, 120))
ESTIMATOR = (
    "paired two-stage bootstrap (10,000 replicates): seeds resampled, then episodes within each seed, on the "
    "per-(seed, episode) difference of two sources that shared layouts, policy seeds and minibatch order; "
    "percentile 95% interval; the mean over tasks averages the tasks' replicates"
)


def cpu_name() -> str:
    """The CPU model as /proc/cpuinfo names it, with the core count."""
    return f"{cpu_model()} ({os.cpu_count()} cores)"


def pair_name(a: str, b: str) -> str:
    return f"{a} - {b}"


def load_results(out: Path, encoders: Sequence[str], tasks: Sequence[str], seeds: int) -> dict[str, dict]:
    """``{encoder: {task: {seed: result}}}`` of the result files present (a partial run gives fewer)."""
    found: dict[str, dict] = {}
    for tag in encoders:
        for task in tasks:
            for seed in range(seeds):
                path = out / "runs" / tag / task / f"seed{seed}.json"
                if path.is_file():
                    found.setdefault(tag, {}).setdefault(task, {})[seed] = json.loads(path.read_text())
    return found


SUCCESS, PROGRESS = "test_success", "test_progress"  # the per-episode scores of a result file


def _matrix(by_seed: dict[int, dict], seeds: Sequence[int], score: str = SUCCESS) -> np.ndarray:
    """(S, E) test ``score`` (success or progress) in percentage points of the given seeds."""
    return 100.0 * np.array([by_seed[s][score] for s in seeds], dtype=float)


def _task_stats(results: dict[str, dict], task: str, score: str = SUCCESS) -> dict[str, Any]:
    encoders = {}
    for tag, per_task in results.items():
        if task in per_task:
            seeds = sorted(per_task[task])
            x = _matrix(per_task[task], seeds, score)
            encoders[tag] = {**stats.bootstrap_mean(x), "seeds": len(seeds), "episodes": int(x.size)}
    paired = {}
    for a, b in PAIRS:
        common = sorted(set(results.get(a, {}).get(task, {})) & set(results.get(b, {}).get(task, {})))
        if common:
            xa, xb = _matrix(results[a][task], common, score), _matrix(results[b][task], common, score)
            paired[pair_name(a, b)] = {**stats.paired_difference(xa, xb), "seeds": len(common)}
    out: dict[str, Any] = {"encoders": encoders, "paired": paired}
    if VISION_PAIR in paired:
        out["random_init_level_with_proprio_only"] = stats.contains_zero(paired[VISION_PAIR])
    return out


def _pair_differences(
    results: dict[str, dict], tasks: Sequence[str], a: str, b: str, score: str = SUCCESS
) -> dict[str, np.ndarray]:
    """Each task's (S, E) differences ``a - b`` on the seeds both ran (a task neither shares is left out)."""
    diffs = {}
    for t in tasks:
        common = sorted(set(results.get(a, {}).get(t, {})) & set(results.get(b, {}).get(t, {})))
        if common:
            diffs[t] = _matrix(results[a][t], common, score) - _matrix(results[b][t], common, score)
    return diffs


def _over_tasks(
    results: dict[str, dict], tasks: Sequence[str], score: str = SUCCESS
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The mean over tasks of each source and pair that has every task (on the seeds shared by all)."""
    encoders, paired = {}, {}
    for tag, per_task in results.items():
        if all(t in per_task for t in tasks):
            by_task = {t: _matrix(per_task[t], sorted(per_task[t]), score) for t in tasks}
            encoders[tag] = stats.mean_over_tasks(by_task)
    for a, b in PAIRS:
        diffs = _pair_differences(results, tasks, a, b, score)
        if len(diffs) == len(tasks):
            paired[pair_name(a, b)] = stats.mean_over_tasks(diffs)
    return encoders, paired


def _power(paired: dict[str, Any]) -> dict[str, Any]:
    """The headline's half-width and each A/A pair's half-width and whether its interval holds 0."""
    power: dict[str, Any] = {}
    if pair_name(*HEADLINE) in paired:
        power["min_detectable_difference"] = stats.half_width(paired[pair_name(*HEADLINE)])
    for a, b in AA_PAIRS:
        if pair_name(a, b) in paired:
            aa = paired[pair_name(a, b)]
            power[f"aa_{a}"] = {"half_width": stats.half_width(aa), "contains_zero": stats.contains_zero(aa)}
    return power


def _cost(results: dict[str, dict], protocol: Protocol) -> dict[str, Any]:
    """What the results cost, in CPU seconds (``cpu_s``, ``rollout_cpu_s``: sharing the cores does not inflate
    them), per episode and per unit of work (:class:`~rsp_zoo.eval.robot.plan.Costs`, which a later run's
    projection reads)."""
    rows = [r for per_task in results.values() for by_seed in per_task.values() for r in by_seed.values()]
    kinds = {k: [r for r in rows if (r["engine"] != "none") == (k == "frames")] for k in ("frames", "state")}
    measured = bool(rows) and all("rollout_cpu_s" in r and "steps_run" in r for r in rows)

    def total(kind: str, key: str) -> float:
        return float(sum(r[key] for r in kinds[kind]))

    def ratio(kind: str, key: str, per: str) -> float | None:
        return total(kind, key) / total(kind, per) if measured and total(kind, per) else None

    def train_step(kind: str) -> float | None:
        if not measured or not kinds[kind]:
            return None
        return (total(kind, "cpu_s") - total(kind, "rollout_cpu_s")) / len(kinds[kind]) / train_steps(protocol)

    episodes = sum(r["episodes_run"] for r in rows)
    fraction = sum(r["steps_run"] for r in rows) / (episodes * protocol.horizon) if measured and episodes else None
    per_step = ratio("frames", "rollout_cpu_s", "steps_run")
    return {
        "train_and_eval_wall_s": round(sum(r["wall_s"] for r in rows), 1),
        "train_and_eval_cpu_s": round(sum(r.get("cpu_s", 0.0) for r in rows), 1),
        "episodes_run": int(episodes),
        "cpu_s_per_episode_with_encoder": ratio("frames", "rollout_cpu_s", "episodes_run"),
        "cpu_s_per_episode_controls": ratio("state", "rollout_cpu_s", "episodes_run"),
        "steps_per_episode": protocol.horizon,
        "mean_steps_per_episode": round(fraction * protocol.horizon, 1) if fraction is not None else None,
        # The demos' recording and embedding are not in the results: their units are estimated by the rollout step.
        "per_unit": {
            "image_step": per_step,
            "control_step": ratio("state", "rollout_cpu_s", "steps_run"),
            "train_step_image": train_step("frames"),
            "train_step_control": train_step("state"),
            "demo_step": per_step,
            "embed_frame": per_step,
            "steps_fraction": fraction,
        },
    }


def _projection(results: dict[str, dict], tasks: Sequence[str], protocol: Protocol) -> dict[str, Any] | None:
    """What the ±TARGET_HALF_WIDTH target on the mean over tasks would take, from this run's noise and cost.

    The variance components of each task's headline differences (:func:`stats.variance_components`)
    project the half-width of more seeds or episodes; the cost of a seed comes from the measured
    seconds of its results: the headline pair and the two controls, per task (demo recording not included).
    """
    diffs = _pair_differences(results, tasks, *HEADLINE)
    if len(diffs) < len(tasks) or any(v.shape[0] < 2 or v.shape[1] < 2 for v in diffs.values()):
        return None

    def results_of(tags: Sequence[str]) -> list[dict]:
        return [r for tag in tags for by_seed in results.get(tag, {}).values() for r in by_seed.values()]

    rows = {"frames": results_of(HEADLINE), "state": results_of(CONTROLS)}
    if not rows["frames"]:
        return None
    val = protocol.val_episodes * len(protocol.eval_epochs) if protocol.selection == "validation" else 0
    # CPU seconds where every result has them (older results: wall seconds, inflated on a shared machine).
    cpu = all("cpu_s" in r for rs in rows.values() for r in rs)
    total, rollout = ("cpu_s", "rollout_cpu_s") if cpu else ("wall_s", "rollout_s")
    fixed = {k: float(np.mean([r[total] - r[rollout] for r in rs])) if rs else 0.0 for k, rs in rows.items()}
    per_ep = {
        k: float(np.mean([r[rollout] / max(1, r["episodes_run"]) for r in rs])) if rs else 0.0 for k, rs in rows.items()
    }
    columns = {"frames": len(HEADLINE), "state": len(CONTROLS) if rows["state"] else 0}
    seed_fixed = len(tasks) * sum(columns[k] * (fixed[k] + val * per_ep[k]) for k in columns)
    episode = len(tasks) * sum(columns[k] * per_ep[k] for k in columns)

    def design(episodes: int) -> dict[str, Any]:
        seeds = stats.seeds_for_half_width(diffs, TARGET_HALF_WIDTH, episodes)
        return {"episodes": episodes, "seeds": seeds, "seconds": round(seeds * (seed_fixed + episodes * episode))}

    best = stats.best_episodes_per_seed(diffs, seed_fixed, episode)
    best_episodes = (
        int(min(MAX_EPISODES_PROJECTED, max(1, round(best)))) if np.isfinite(best) else MAX_EPISODES_PROJECTED
    )
    return {
        "target_half_width": TARGET_HALF_WIDTH,
        "projected_half_width_now": round(
            stats.projected_half_width(diffs, min(v.shape[0] for v in diffs.values()), protocol.episodes), 2
        ),
        "variance_components": {
            t: dict(zip(("seed", "episode"), map(float, stats.variance_components(v)), strict=True))
            for t, v in diffs.items()
        },
        "seconds_per_seed_fixed": round(seed_fixed, 1),
        "seconds_per_test_episode": round(episode, 2),
        "at_protocol_episodes": design(protocol.episodes),
        "at_best_episodes": design(best_episodes),
        "seconds_are": ("CPU seconds" if cpu else "wall seconds")
        + " of the results (policy training and rollouts); recording and embedding the demos not included",
    }


def summarize(out: Path, *, model: str, tasks: Sequence[str], protocol: Protocol, encoders: Sequence[str]) -> dict:
    """Collect ``out/runs/<encoder>/<task>/seed<k>.json`` into the summary (missing results are left out)."""
    results = load_results(out, encoders, tasks, protocol.seeds)
    per_task = {t: _task_stats(results, t) for t in tasks}
    enc_mean, paired = _over_tasks(results, tasks)
    level = [t for t in tasks if per_task[t].get("random_init_level_with_proprio_only")]
    power = _power(paired)
    projection = _projection(results, tasks, protocol)
    if projection is not None:
        power["projection"] = projection
    summary = {
        "model": model,
        "protocol": {
            **asdict(protocol),
            "selection_rule": SELECTION_RULES[protocol.selection],
            "success_rule": SUCCESS_RULE,
            "render_rule": RENDER_MODES[protocol.render],
        },
        "tasks": list(tasks),
        "units": "success, percentage points",
        "estimator": ESTIMATOR,
        "paired": paired,
        "encoders": enc_mean,
        "per_task": per_task,
        "tasks_without_vision_signal": level,
        "power": power,
        "cost": _cost(results, protocol),
        "machine": {"cpu": cpu_name(), "python": platform.python_version()},
        "deviations_from_cortexbench": list(DEVIATIONS),
    }
    rows = [r for per in results.values() for by_seed in per.values() for r in by_seed.values()]
    if all(PROGRESS in r for r in rows):  # results of protocol version 2 and later
        progress_mean, progress_paired = _over_tasks(results, tasks, PROGRESS)
        summary["progress"] = {
            "definition": PROGRESS_RULE,
            "units": "progress, percentage points",
            "paired": progress_paired,
            "encoders": progress_mean,
            "per_task": {t: _task_stats(results, t, PROGRESS) for t in tasks},
            "power": _power(progress_paired),
        }
    return summary


def achieved(summary: dict[str, Any]) -> dict[str, Any] | None:
    """The headline's half-width and the run's wall and CPU time, beside what the plan projected (None: no headline)."""
    power = summary.get("power", {})
    if "min_detectable_difference" not in power:
        return None
    plan = summary.get("plan") or {}
    return {
        "half_width": round(power["min_detectable_difference"], 2),
        "projected_half_width": plan.get("half_width"),
        "wall_s_this_invocation": summary.get("wall_s_this_invocation"),
        "projected_wall_s": plan.get("wall_s"),
        "cpu_s_this_invocation": summary.get("cpu_s_this_invocation"),
        "projected_cpu_s": plan.get("cpu_s"),
    }


def describe_achieved(result: dict[str, Any], summary: dict[str, Any]) -> str:
    """One line for the terminal: the achieved half-width and time beside the projection."""
    projected, planned = result["projected_half_width"], result["projected_wall_s"]
    versus = f" (projected +-{projected:.1f})" if projected is not None else ""
    wall = result["wall_s_this_invocation"] or 0.0
    wall_versus = f" (projected {planned / 60:.0f} min)" if planned is not None else ""
    return (
        f"achieved: +-{result['half_width']:.1f} points (95%) on the mean success over {len(summary['tasks'])} "
        f"task(s){versus}; {wall / 60:.1f} min wall{wall_versus}, {result['cpu_s_this_invocation']:,.0f} CPU-s"
    )


def _cell(stat: dict[str, Any] | None, signed: bool = False) -> str:
    if not stat:
        return "-"
    lo, hi = stat["ci95"]
    return f"{stat['mean']:{'+' if signed else ''}.1f} [{lo:.1f}, {hi:.1f}]"


def table_rows(summary: dict[str, Any]) -> list[list[str]]:
    """Header and rows: the headline difference first, then each source, the A/A difference and the vision mark."""
    head = pair_name(*HEADLINE)
    tasks = summary["per_task"].values()
    columns = [c for c in COLUMNS if c in summary["encoders"] or any(c in t["encoders"] for t in tasks)]
    present = lambda p: p in summary["paired"] or any(p in t["paired"] for t in tasks)  # noqa: E731
    aa = [name for name in (pair_name(*p) for p in AA_PAIRS) if present(name)]
    rows = [["task", f"{head} (paired)", *columns, *(f"A/A: {p}" for p in aa)]]
    for task, data in [*summary["per_task"].items(), ("mean", None)]:
        src = data or {"encoders": summary["encoders"], "paired": summary["paired"]}
        name = f"{task} (no vision signal)" if task in summary["tasks_without_vision_signal"] else task
        row = [name, _cell(src["paired"].get(head), True), *(_cell(src["encoders"].get(c)) for c in columns)]
        rows.append(row + [_cell(src["paired"].get(p), True) for p in aa])
    return rows


def render_rows(rows: list[list[str]], *, markdown: bool = False, text_columns: int = 1) -> str:
    """Header and rows as aligned text, or as a Markdown table (the first ``text_columns`` left-aligned)."""
    if markdown:
        align = "|" + " --- |" * text_columns + " ---: |" * (len(rows[0]) - text_columns)
        lines = ["| " + " | ".join(r) + " |" for r in rows]
        return "\n".join([lines[0], align, *lines[1:]]) + "\n"
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in rows)


def progress_view(summary: dict[str, Any]) -> dict[str, Any] | None:
    """The summary's progress scores in the shape :func:`table_rows` reads (None: results without them)."""
    if "progress" not in summary:
        return None
    return {**summary["progress"], "tasks_without_vision_signal": summary["tasks_without_vision_signal"]}


def format_summary(summary: dict[str, Any]) -> str:
    """The success table as aligned text, then the progress table when the results have it."""
    text = render_rows(table_rows(summary))
    view = progress_view(summary)
    return text if view is None else f"{text}\n\nprogress (%), the continuous score:\n{render_rows(table_rows(view))}"


def format_markdown(summary: dict[str, Any]) -> str:
    """The tables as Markdown (success, then progress), with the rules under them."""
    notes = [
        f"Success (%), mean [95% interval]: {summary['estimator']}.",
        f"Checkpoint: {summary['protocol']['selection_rule']}.",
        f"Success: {summary['protocol'].get('success_rule', 'the success flag at the last step')}.",
        "(no vision signal): random init is level with proprioception only (their paired interval contains 0).",
    ]
    text = render_rows(table_rows(summary), markdown=True)
    view = progress_view(summary)
    if view is not None:
        text += "\nProgress (%), beside success:\n\n" + render_rows(table_rows(view), markdown=True)
        notes.append(f"Progress: {view['definition']}.")
    return text + "\n" + "\n".join(f"- {n}" for n in notes) + "\n"


def write_results_csv(path: Path, summary: dict[str, Any]) -> Path:
    """One row per (score, kind, name, task): success and, where the results have it, progress."""
    rows = []
    views = [("success", summary), ("progress", progress_view(summary))]
    for score, view in [(name, v) for name, v in views if v is not None]:
        for task, data in [*view["per_task"].items(), ("mean", None)]:
            src = data or {"encoders": view["encoders"], "paired": view["paired"]}
            for kind in ("encoders", "paired"):
                for name, st in src[kind].items():
                    rows.append([kind.rstrip("s"), name, task, st["mean"], st["ci95"][0], st["ci95"][1], score])
    return write_csv(path, ["kind", "name", "task", "mean_pp", "ci95_lo", "ci95_hi", "score"], rows)


def paired_plot(summary: dict[str, Any], size: tuple[int, int] = (900, 420)) -> Image.Image:
    """Each task's paired differences (and the mean's) as points with 95% interval whiskers, around a zero line."""
    width, height = size
    image = Image.new("RGB", size, "white")
    draw = ImageDraw.Draw(image)
    left, right, top, bottom = 60, 20, 40, 70
    groups = [*summary["per_task"], "mean"]
    stat_of = lambda g, p: (summary["paired"] if g == "mean" else summary["per_task"][g]["paired"]).get(p)  # noqa: E731
    pairs = [pair_name(a, b) for a, b in PAIRS if any(stat_of(g, pair_name(a, b)) for g in groups)]
    bound = max([10.0] + [abs(v) for g in groups for p in pairs if stat_of(g, p) for v in stat_of(g, p)["ci95"]])
    y_of = lambda v: top + (height - top - bottom) * (bound - v) / (2 * bound)  # noqa: E731
    for tick in np.linspace(-bound, bound, 5):
        draw.line([(left, y_of(tick)), (width - right, y_of(tick))], fill=(200, 200, 200) if tick else "black")
        draw.text((6, y_of(tick) - 6), f"{tick:+.0f}", fill="black")
    group_w = (width - left - right) / len(groups)
    for g, name in enumerate(groups):
        for p, pair in enumerate(pairs):
            st = stat_of(name, pair)
            if st:
                x = left + group_w * (g + (p + 1) / (len(pairs) + 1))
                lo, hi = st["ci95"]
                draw.line([(x, y_of(lo)), (x, y_of(hi))], fill=COLOURS[p], width=2)
                draw.ellipse([x - 4, y_of(st["mean"]) - 4, x + 4, y_of(st["mean"]) + 4], fill=COLOURS[p])
        draw.text((left + g * group_w + 4, height - bottom + 8), name[:20], fill="black")
    title = f"MetaWorld BC, paired difference (success points), {summary['model']} ({summary['protocol']['name']})"
    draw.text((left, 8), title, fill="black")
    step = (width - left - right) // max(len(pairs), 1)
    for p, pair in enumerate(pairs):
        draw.rectangle([left + p * step, 24, left + p * step + 10, 34], fill=COLOURS[p])
        draw.text((left + p * step + 14, 23), pair, fill="black")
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
    """``summary.json``, ``summary.md``, ``results.csv`` and ``paired.png`` in ``out``."""
    atomic_write(out / "summary.json", json.dumps(summary, indent=2))
    atomic_write(out / "summary.md", format_markdown(summary))
    write_results_csv(out / "results.csv", summary)
    atomic_write(out / "paired.png", _png_bytes(paired_plot(summary), format="PNG"))
