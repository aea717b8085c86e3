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


def test_variance_components_recover_a_known_seed_and_episode_spread():
    # d[s, e] = a_s + eps: seeds with sd 20, episodes with sd 30; ANOVA gets both back within sampling error.
    rng = np.random.default_rng(5)
    x = rng.normal(0.0, 20.0, size=(400, 1)) + rng.normal(0.0, 30.0, size=(400, 50))
    between, within = stats.variance_components(x)
    assert between == pytest.approx(400.0, rel=0.15) and within == pytest.approx(900.0, rel=0.03)
    # Exact: seed means 0 and 10 (spread 50), episodes +-2 around them (within 8): seeds 50 - 8 / 2.
    exact = np.array([[-2.0, 2.0], [8.0, 12.0]])
    between, within = stats.variance_components(exact)
    assert within == pytest.approx(8.0) and between == pytest.approx(50.0 - 8.0 / 2)
    assert np.isnan(stats.variance_components(np.zeros((1, 4)))[0])


def test_projected_half_width_shrinks_as_one_over_root_seeds_and_matches_the_bootstrap():
    rng = np.random.default_rng(7)
    tasks = {t: rng.normal(0.0, 15.0, size=(12, 1)) + rng.normal(0.0, 40.0, size=(12, 16)) for t in "abcde"}
    h12 = stats.projected_half_width(tasks, 12, 16)
    assert stats.projected_half_width(tasks, 48, 16) == pytest.approx(h12 / 2)
    # The normal projection at the measured design agrees with the two-stage bootstrap's interval.
    assert stats.half_width(stats.mean_over_tasks(tasks)) == pytest.approx(h12, rel=0.15)
    # Seeds for a target: the smallest count whose projection is at most the target.
    need = stats.seeds_for_half_width(tasks, 2.0, 16)
    assert stats.projected_half_width(tasks, need, 16) <= 2.0 < stats.projected_half_width(tasks, need - 1, 16)
    with pytest.raises(ValueError, match="at least 2 seeds"):
        stats.seeds_for_half_width({"a": np.zeros((1, 8))}, 5.0, 8)


def test_best_episodes_per_seed_balances_seed_and_episode_costs():
    # Rows 0,20,0,20 and 40,60,40,60: within-seed variance 400/3, seed means 10 and 50 (spread 800), so the
    # seed component is 800 - (400/3)/4 and E* = sqrt(var_episode * c_seed / (var_seed * c_episode)).
    tasks = {"a": np.array([[0.0, 20.0, 0.0, 20.0], [40.0, 60.0, 40.0, 60.0]])}
    between, within = stats.variance_components(tasks["a"])
    assert within == pytest.approx(400.0 / 3) and between == pytest.approx(800.0 - 100.0 / 3)
    assert stats.best_episodes_per_seed(tasks, 9.0, 1.0) == pytest.approx(np.sqrt(within * 9.0 / between))
    # Seeds that do not differ beyond the episodes' noise: more episodes always pay.
    assert stats.best_episodes_per_seed({"a": np.array([[0.0, 10.0], [0.0, 10.0]])}, 9.0, 1.0) == float("inf")
