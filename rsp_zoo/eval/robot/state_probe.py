"""``rsp-zoo eval metaworld-state``: how linearly the frozen [CLS] encodes the hand, object and goal positions.

A fast, low-noise companion to the behaviour-cloning probe. For each task: scripted-expert episodes
with action noise (so the arm also wanders), from layouts that neither the demos nor the rollouts
use, every ``EVERY``-th step seen through the probe's camera. A ridge regression from each source's
features to MetaWorld's hand position (obs[0:3]), first object position (obs[4:7]) and goal (obs[36:39])
is cross-fitted by episode (5 folds; the ridge strength chosen on a held-out fold inside the training
folds), and R^2 (averaged over x, y, z) is scored on the pooled out-of-fold predictions. Intervals
resample episodes (the same resamples for every source, so differences are paired). Sources: the
model, its random-init twin, and as controls proprioception (hand xyz and gripper: the hand's ceiling,
the objects' floor) and the oracle state (object poses and goal: their ceiling).
"""

from __future__ import annotations

import io
import json
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.envs.metaworld import CAMERA, PROPRIO_DIM, TASKS, RobotEnv, check_camera, check_tasks, scripted_policy
from rsp_zoo.eval.robot.report import cpu_name, pair_name, render_rows
from rsp_zoo.eval.robot.sources import CLSFeatures, OracleState, load_cls_features, resize_size
from rsp_zoo.eval.robot.stats import BOOTSTRAP_REPLICATES, BOOTSTRAP_SEED

LAYOUT_SEED_BASE = 3_000_000  # away from the demos', the validation and the test layouts
RIDGE_STRENGTHS = (0.1, 1.0, 10.0, 100.0, 1000.0)
TARGETS = {"hand": slice(0, 3), "object": slice(4, 7), "goal": slice(36, 39)}
STATE_EPISODES = 20
DEFAULT_STEPS = 150
EVERY = 3
NOISE = 0.3
FOLDS = 5
STATE_PAIRS = (("pretrained", "random-init"),)


def collect(
    task: str, episodes: int, steps: int, *, size: int, camera: str = CAMERA, progress: bool = False
) -> dict[str, np.ndarray]:
    """Frames (N, S, S, 3), observations (N, 39) and episode numbers (N,) of noisy scripted episodes."""
    frames, states, episode = [], [], []
    with RobotEnv(task, size=size, camera=camera) as env:
        for e in tqdm(range(episodes), desc=f"episodes {task}", unit="ep", disable=not progress, leave=False):
            obs, expert = env.reset(LAYOUT_SEED_BASE + e), scripted_policy(task)
            rng = np.random.default_rng(e)
            for t in range(steps):
                if t % EVERY == 0:
                    frames.append(env.render())
                    states.append(obs.astype(np.float32))
                    episode.append(e)
                obs, _ = env.step(np.clip(expert.get_action(obs) + rng.normal(0.0, NOISE, 4), -1.0, 1.0))
    return {"frames": np.stack(frames), "states": np.stack(states), "episode": np.asarray(episode)}


def ridge_fit_predict(x_fit: np.ndarray, y_fit: np.ndarray, x_new: np.ndarray, strength: float) -> np.ndarray:
    """Predictions on ``x_new`` of a ridge regression fitted on standardised features (intercept unpenalised)."""
    mean, std = x_fit.mean(0), x_fit.std(0) + 1e-6
    a, b = (x_fit - mean) / std, (x_new - mean) / std
    offset = y_fit.mean(0)
    weights = np.linalg.solve(a.T @ a + strength * np.eye(a.shape[1]), a.T @ (y_fit - offset))
    return b @ weights + offset


def r2(pred: np.ndarray, target: np.ndarray) -> float:
    """R^2 averaged over the target columns that vary (a constant one, e.g. a goal's height, has none: NaN if all)."""
    residual = ((pred - target) ** 2).sum(0)
    total = ((target - target.mean(0)) ** 2).sum(0)
    varies = total > 1e-12 * len(target)
    return float(np.mean(1.0 - residual[varies] / total[varies])) if varies.any() else math.nan


def out_of_fold(features: np.ndarray, targets: np.ndarray, episode: np.ndarray, folds: int = FOLDS) -> np.ndarray:
    """Cross-fitted predictions: each episode predicted by a ridge fitted on other episodes only.

    Episodes are dealt round-robin into ``folds``; for fold k the strength is chosen on fold k+1
    (fitted on the remaining folds), then the ridge is refitted on every fold but k.
    """
    ids = np.unique(episode)
    if len(ids) < folds:
        raise ValueError(f"{len(ids)} episodes cannot be split into {folds} folds: use --episodes {folds} or more")
    fold_of = {e: i % folds for i, e in enumerate(ids)}
    fold = np.array([fold_of[e] for e in episode])
    pred = np.zeros_like(targets, dtype=float)
    for k in range(folds):
        val_k = (k + 1) % folds
        inner, val, test = (fold != k) & (fold != val_k), fold == val_k, fold == k
        best = max(
            RIDGE_STRENGTHS,
            key=lambda s: r2(ridge_fit_predict(features[inner], targets[inner], features[val], s), targets[val]),
        )
        pred[test] = ridge_fit_predict(features[fold != k], targets[fold != k], features[test], best)
    return pred


def episode_counts(episode: np.ndarray, n: int = BOOTSTRAP_REPLICATES, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """(n, E) how often each episode is drawn in each bootstrap replicate (shared by all sources: paired)."""
    count = len(np.unique(episode))
    draws = np.random.default_rng(seed).integers(0, count, size=(n, count))
    return np.stack([np.bincount(row, minlength=count) for row in draws]).astype(float)


def r2_replicates(pred: np.ndarray, target: np.ndarray, episode: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(n,) R^2 (mean over columns) of each replicate's resampled episodes, from per-episode sums."""
    _, index = np.unique(episode, return_inverse=True)
    sums = lambda v: np.stack([np.bincount(index, weights=v[:, c]) for c in range(v.shape[1])], 1)  # noqa: E731
    n = counts @ np.bincount(index).astype(float)  # (n,)
    sse = counts @ sums((pred - target) ** 2)
    total, square = counts @ sums(target), counts @ sums(target**2)
    sst = square - total**2 / n[:, None]
    varies = sst > 1e-12 * n[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        scores = np.where(varies, 1.0 - sse / np.where(varies, sst, 1.0), np.nan)
    return np.array([np.mean(row[np.isfinite(row)]) if np.isfinite(row).any() else np.nan for row in scores])


def _interval(point: float, reps: np.ndarray) -> dict[str, Any]:
    """Point and percentile interval; ``None`` where nothing varies (no R^2 is defined)."""
    if not math.isfinite(point) or not np.isfinite(reps).any():
        return {"mean": None, "ci95": None}
    lo, hi = np.nanpercentile(reps, [2.5, 97.5])
    return {"mean": point, "ci95": [float(lo), float(hi)]}


def _features(runners: dict[str, CLSFeatures], data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    feats = {tag: runner.embed_all(data["frames"]).numpy() for tag, runner in runners.items()}
    feats["proprio-only"] = data["states"][:, :PROPRIO_DIM]
    feats["oracle-state"] = OracleState().features(None, data["states"]).numpy()
    return feats


def _task_result(feats: dict[str, np.ndarray], data: dict[str, np.ndarray], seed: int) -> dict[str, Any]:
    """Point R^2 and replicates of every (source, target), and the paired differences."""
    counts = episode_counts(data["episode"], seed=seed)
    points: dict[str, dict[str, float]] = {}
    reps: dict[str, dict[str, np.ndarray]] = {}
    for tag, x in feats.items():
        for what, cols in TARGETS.items():
            y = data["states"][:, cols].astype(float)
            pred = out_of_fold(x.astype(float), y, data["episode"])
            points.setdefault(tag, {})[what] = r2(pred, y)
            reps.setdefault(tag, {})[what] = r2_replicates(pred, y, data["episode"], counts)
    return {"points": points, "reps": reps}


def _tables(results: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """per_task, the mean over tasks (averaged replicates) of every source and pair."""
    per_task: dict[str, Any] = {}
    sources = list(next(iter(results.values()))["points"])
    for task, res in results.items():
        enc = {t: {w: _interval(res["points"][t][w], res["reps"][t][w]) for w in TARGETS} for t in sources}
        paired = {
            pair_name(a, b): {
                w: _interval(res["points"][a][w] - res["points"][b][w], res["reps"][a][w] - res["reps"][b][w])
                for w in TARGETS
            }
            for a, b in STATE_PAIRS
            if a in sources and b in sources
        }
        per_task[task] = {"encoders": enc, "paired": paired}

    def mean_of(fn):  # tasks where a target has no R^2 (it never varies) are left out of its mean
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            point = lambda w: float(np.nanmean([fn(r, "points", w) for r in results.values()]))  # noqa: E731
            reps = lambda w: np.nanmean([fn(r, "reps", w) for r in results.values()], 0)  # noqa: E731
            return {w: _interval(point(w), reps(w)) for w in TARGETS}

    encoders = {t: mean_of(lambda r, k, w, t=t: r[k][t][w]) for t in sources}
    paired = {
        pair_name(a, b): mean_of(lambda r, k, w, a=a, b=b: r[k][a][w] - r[k][b][w])
        for a, b in STATE_PAIRS
        if a in sources and b in sources
    }
    return {"per_task": per_task, "encoders": encoders, "paired": paired}


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    atomic_write(path, buffer.getvalue())


def run_state_probe(
    model: str,
    out: str | os.PathLike[str],
    *,
    tasks: Sequence[str] | None = None,
    episodes: int = STATE_EPISODES,
    steps: int = DEFAULT_STEPS,
    camera: str = CAMERA,
    progress: bool = True,
) -> dict[str, Any]:
    """R^2 of the positions read out of ``model``'s frozen [CLS], beside its twin and the controls.

    Args:
        model: a registry name or weights file, as :func:`rsp_zoo.load` takes.
        out: the run folder: ``episodes/<task>.npz`` (collected once, reused by a rerun),
            ``summary.json`` and ``summary.md``.
        tasks: MetaWorld tasks (default: CortexBench's five).
        episodes: noisy scripted episodes per task (at least ``FOLDS``).
        steps: environment steps per episode (every ``EVERY``-th is kept).
        camera: a scene camera, or ``"random"``.
        progress: tqdm progress bars.
    """
    torch.set_num_threads(int(os.environ.get("RSP_ZOO_THREADS", "1")))
    tasks = check_tasks(list(tasks) if tasks is not None else list(TASKS))
    camera = check_camera(camera)
    if episodes < FOLDS:
        raise ValueError(f"--episodes {episodes} is too few: use at least {FOLDS} (one fold of episodes each)")
    if steps < EVERY:
        raise ValueError(f"--steps {steps} keeps no frame: use at least {EVERY}")
    runners = load_cls_features(model)
    size = resize_size(next(iter(runners.values())).model)
    out = Path(out)
    results = {}
    for i, task in enumerate(tqdm(tasks, desc="tasks", unit="task", disable=not progress)):
        cache = out / "episodes" / f"{task}-e{episodes}-s{steps}-px{size}-{camera}.npz"
        if cache.is_file():
            with np.load(cache) as handle:
                data = {k: handle[k] for k in handle.files}
        else:
            data = collect(task, episodes, steps, size=size, camera=camera, progress=progress)
            _save_npz(cache, data)
        results[task] = _task_result(_features(runners, data), data, seed=BOOTSTRAP_SEED + i)
    protocol = {"episodes": episodes, "steps": steps, "every": EVERY, "noise": NOISE, "folds": FOLDS}
    protocol |= {"camera": camera, "size": size, "targets": {w: [c.start, c.stop] for w, c in TARGETS.items()}}
    summary = {"model": str(model), "protocol": protocol, "tasks": tasks, "units": "R^2", **_tables(results)}
    summary["machine"] = {"cpu": cpu_name()}
    atomic_write(out / "summary.json", json.dumps(summary, indent=2))
    atomic_write(out / "summary.md", format_state_table(summary, markdown=True))
    return summary


def format_state_table(summary: dict[str, Any], *, markdown: bool = False) -> str:
    """R^2 [95% interval] per task and target: the paired difference first, then each source."""
    head = pair_name(*STATE_PAIRS[0])
    sources = list(summary["encoders"])
    header = ["task", "target", *([f"{head} (paired)"] if head in summary["paired"] else []), *sources]
    rows = [header]
    cell = lambda s: "-" if s["mean"] is None else f"{s['mean']:.3f} [{s['ci95'][0]:.3f}, {s['ci95'][1]:.3f}]"  # noqa: E731
    for task, data in [*summary["per_task"].items(), ("mean", summary)]:
        for what in TARGETS:
            diff = [cell(data["paired"][head][what])] if head in data["paired"] else []
            rows.append([task, what, *diff, *(cell(data["encoders"][s][what]) for s in sources)])
    return render_rows(rows, markdown=markdown, text_columns=2)
