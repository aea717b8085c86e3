"""Intervals for the probe: a two-stage (seed, then episode) bootstrap, paired across encoders.

A task's data is an (S, E) array: episode e of seed s, 1/0 for success (or the paired difference of
two encoders on the same seed and layout, -1/0/1). Episodes of one seed share a trained policy, so
they are not independent: each bootstrap replicate resamples the seeds with replacement, then the
episodes within each drawn seed (the hierarchical bootstrap for nested data; Davison & Hinkley 1997,
Sec. 3.8). The 95% interval is the 2.5 and 97.5 percentiles of the replicate means. The mean over
tasks averages the tasks' replicates, each task resampled on its own (the tasks are fixed, not drawn).
Pairing enters through the data: a difference array is formed per (seed, episode) before resampling,
so what the two encoders share (layouts, policy seeds, minibatch order) cancels.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

BOOTSTRAP_REPLICATES = 10_000
BOOTSTRAP_SEED = 0  # a summary is a pure function of its results


def replicates(values: np.ndarray, n: int = BOOTSTRAP_REPLICATES, seed: int = BOOTSTRAP_SEED) -> np.ndarray:
    """(n,) bootstrap means of an (S, E) array: seeds resampled, then episodes within each drawn seed."""
    x = np.asarray(values, dtype=float)
    if x.ndim != 2 or x.size == 0:
        raise ValueError(f"expected a non-empty (seeds, episodes) array, got shape {x.shape}")
    rng = np.random.default_rng(seed)
    s, e = x.shape
    seeds = rng.integers(0, s, size=(n, s))
    episodes = rng.integers(0, e, size=(n, s, e))
    return x[seeds[..., None], episodes].mean(axis=(1, 2))


def interval(reps: np.ndarray, point: float) -> dict[str, object]:
    """``{"mean", "ci95": [lo, hi]}`` from a point estimate and its bootstrap replicates."""
    lo, hi = np.percentile(reps, [2.5, 97.5])
    return {"mean": float(point), "ci95": [float(lo), float(hi)]}


def bootstrap_mean(values: np.ndarray, seed: int = BOOTSTRAP_SEED) -> dict[str, object]:
    """Mean of an (S, E) array with its two-stage bootstrap 95% interval."""
    return interval(replicates(values, seed=seed), float(np.mean(values)))


def paired_difference(a: np.ndarray, b: np.ndarray, seed: int = BOOTSTRAP_SEED) -> dict[str, object]:
    """Mean of ``a - b`` (same seeds and episodes, row by row) with its paired bootstrap 95% interval."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.shape != b.shape:
        raise ValueError(f"paired arrays differ in shape ({a.shape} vs {b.shape}): pair the same seeds and episodes")
    return bootstrap_mean(a - b, seed=seed)


def mean_over_tasks(per_task: Mapping[str, np.ndarray], seed: int = BOOTSTRAP_SEED) -> dict[str, object]:
    """The mean over tasks of each task's mean, with the interval of the averaged per-task replicates."""
    if not per_task:
        raise ValueError("no task to average")
    reps = [replicates(v, seed=seed + i) for i, v in enumerate(per_task.values())]
    point = float(np.mean([np.mean(v) for v in per_task.values()]))
    return interval(np.mean(reps, axis=0), point)


def half_width(stats: Mapping[str, object]) -> float:
    """Half the width of a ``ci95`` interval: the minimum detectable difference at that sample size."""
    lo, hi = stats["ci95"]  # type: ignore[misc]
    return (float(hi) - float(lo)) / 2


def contains_zero(stats: Mapping[str, object]) -> bool:
    lo, hi = stats["ci95"]  # type: ignore[misc]
    return float(lo) <= 0.0 <= float(hi)
