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


# -- power: what a bigger run would resolve -------------------------------------------------------
# A task's paired differences follow d[s, e] = mu + a_s + eps_se (a_s: the policy seed's effect, eps:
# the episode's), so the mean of S seeds x E episodes has variance var_seed / S + var_episode / (S E).
# The one-way ANOVA estimates of the two components project the half-width of other designs.

Z95 = 1.959964  # the normal 97.5% quantile


def variance_components(values: np.ndarray) -> tuple[float, float]:
    """(between-seed, within-seed) variance of an (S, E) array, by one-way ANOVA (moments; clipped at 0).

    With one seed the between-seed part cannot be estimated and is NaN; with one episode, the within part.
    """
    x = np.asarray(values, dtype=float)
    s, e = x.shape
    within = float(x.var(axis=1, ddof=1).mean()) if e > 1 else float("nan")
    if s < 2:
        return float("nan"), within
    spread = float(x.mean(axis=1).var(ddof=1))  # = var_seed + var_episode / E
    return max(0.0, spread - (within / e if e > 1 else 0.0)), within


def summed_components(per_task: Mapping[str, np.ndarray]) -> tuple[float, float]:
    """(between-seed, within-seed) variance summed over the tasks: all a projection of the mean over tasks needs."""
    components = [variance_components(v) for v in per_task.values()]
    return sum(c[0] for c in components), sum(c[1] for c in components)


def half_width_of_design(between: float, within: float, tasks: int, seeds: int, episodes: int) -> float:
    """Normal-approximation 95% half-width of the mean over ``tasks`` tasks whose variance components sum to
    ``between`` and ``within``, at ``seeds`` x ``episodes`` per task."""
    return Z95 * float(np.sqrt(between / seeds + within / (seeds * episodes))) / tasks


def projected_half_width(per_task: Mapping[str, np.ndarray], seeds: int, episodes: int) -> float:
    """Normal-approximation 95% half-width of the mean over tasks at ``seeds`` x ``episodes`` per task."""
    return half_width_of_design(*summed_components(per_task), len(per_task), seeds, episodes)


def seeds_for_half_width(per_task: Mapping[str, np.ndarray], target: float, episodes: int) -> int:
    """The fewest seeds whose projected half-width on the mean over tasks is at most ``target``."""
    one_seed = projected_half_width(per_task, 1, episodes)  # the half-width shrinks as 1 / sqrt(seeds)
    if not np.isfinite(one_seed):
        raise ValueError("every task needs at least 2 seeds and 2 episodes to project the half-width")
    return max(1, int(np.ceil((one_seed / target) ** 2 - 1e-9)))


def best_episodes_for_costs(between: float, within: float, seed_cost: float, episode_cost: float) -> float:
    """Test episodes per seed that minimise the cost of a given precision: sqrt(within c_seed / (between c_ep)).

    ``between`` and ``within`` are the variance components summed over the tasks; ``seed_cost`` is what a
    seed costs apart from its test episodes (demos, training, validation); infinite when the seeds do not
    differ beyond the episodes' noise.
    """
    if between <= 0:
        return float("inf")
    return float(np.sqrt(within * seed_cost / (between * episode_cost)))


def best_episodes_per_seed(per_task: Mapping[str, np.ndarray], seed_cost: float, episode_cost: float) -> float:
    """:func:`best_episodes_for_costs` of the variance components of each task's (S, E) array."""
    return best_episodes_for_costs(*summed_components(per_task), seed_cost, episode_cost)
