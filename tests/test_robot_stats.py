"""The probe's statistics: known inputs give the known interval (rsp_zoo.eval.robot.stats)."""

from __future__ import annotations

import numpy as np
import pytest

from rsp_zoo.eval.robot import stats


def test_a_constant_array_has_a_zero_width_interval():
    result = stats.bootstrap_mean(np.full((3, 8), 40.0))
    assert result == {"mean": 40.0, "ci95": [40.0, 40.0]}
    assert stats.half_width(result) == 0.0


def test_two_seeds_that_disagree_completely_give_the_whole_range():
    # Seed 0 always fails, seed 1 always succeeds: resampled seed pairs are (0,0), (0,1), (1,1) with
    # probabilities 1/4, 1/2, 1/4, so the 2.5 and 97.5 percentiles are 0 and 100 exactly.
    x = np.array([[0.0] * 10, [100.0] * 10])
    result = stats.bootstrap_mean(x)
    assert result["mean"] == 50.0 and result["ci95"] == [0.0, 100.0]
    reps = stats.replicates(x)
    assert set(np.unique(reps)) == {0.0, 50.0, 100.0}
    assert np.mean(reps == 50.0) == pytest.approx(0.5, abs=0.02)


def test_one_seed_matches_the_normal_interval_of_a_mean():
    # With one seed only episodes are resampled: the percentile interval of 2,000 Bernoulli(0.3)
    # outcomes is mean +- 1.96 sd / sqrt(n) to well under a point.
    rng = np.random.default_rng(3)
    x = 100.0 * (rng.random((1, 2000)) < 0.3)
    lo, hi = stats.bootstrap_mean(x)["ci95"]
    half = 1.96 * x.std() / np.sqrt(x.size)
    assert lo == pytest.approx(x.mean() - half, abs=0.3) and hi == pytest.approx(x.mean() + half, abs=0.3)


def test_pairing_cancels_what_both_sources_share():
    # Episode difficulty shared by two sources (common random numbers) drops out of the difference.
    rng = np.random.default_rng(0)
    shared = rng.normal(0.0, 30.0, size=(4, 50)) + rng.normal(0.0, 20.0, size=(4, 1))  # layouts and seeds
    paired = stats.paired_difference(shared + 5.0, shared)
    assert paired["mean"] == pytest.approx(5.0) and paired["ci95"] == pytest.approx([5.0, 5.0])
    unpaired_half = stats.half_width(stats.bootstrap_mean(shared + 5.0))
    assert unpaired_half > 5.0  # one source's own interval is wide
    with pytest.raises(ValueError, match="pair the same seeds"):
        stats.paired_difference(np.zeros((2, 3)), np.zeros((3, 3)))


def test_the_mean_over_tasks_averages_the_task_means_and_their_replicates():
    tasks = {"a": np.full((2, 5), 10.0), "b": np.array([[0.0] * 5, [100.0] * 5])}
    result = stats.mean_over_tasks(tasks)
    # Task a is fixed at 10, task b's replicates are 0 / 50 / 100: the mean's interval is [5, 55].
    assert result["mean"] == pytest.approx(30.0) and result["ci95"] == pytest.approx([5.0, 55.0])
    assert stats.contains_zero({"ci95": [-1.0, 2.0]}) and not stats.contains_zero(result)
    with pytest.raises(ValueError, match="no task"):
        stats.mean_over_tasks({})


def test_the_bootstrap_is_a_pure_function_of_its_input():
    x = np.random.default_rng(1).random((3, 7))
    assert stats.bootstrap_mean(x) == stats.bootstrap_mean(x)
    with pytest.raises(ValueError, match="seeds, episodes"):
        stats.replicates(np.zeros(4))
