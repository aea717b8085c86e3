"""``rsp-zoo eval metaworld-state``: ridge read-out of positions from frozen features, cross-fitted by episode."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import rsp_zoo.eval.robot  # noqa: F401  (first: it picks MuJoCo's headless EGL before mujoco loads)

pytest.importorskip("metaworld", reason="the robot extra is not installed: pip install 'rsp-zoo[robot]'")

from rsp_zoo.cli import _main as cli  # noqa: E402
from rsp_zoo.eval.robot import state_probe  # noqa: E402


def test_ridge_recovers_a_linear_map_and_scores_noise_near_zero():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 16))
    linear = x @ rng.normal(size=(16, 3))
    assert state_probe.r2(state_probe.ridge_fit_predict(x[:300], linear[:300], x[300:], 0.1), linear[300:]) > 0.999
    noise = rng.normal(size=(400, 3))
    assert state_probe.r2(state_probe.ridge_fit_predict(x[:300], noise[:300], x[300:], 0.1), noise[300:]) < 0.05


def test_an_episode_is_never_predicted_by_a_fit_that_saw_it(monkeypatch):
    episode = np.repeat(np.arange(10), 4)
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(40, 5)), rng.normal(size=(40, 3))
    seen = []
    real = state_probe.ridge_fit_predict

    def spy(x_fit, y_fit, x_new, strength):
        seen.append((frozenset(map(tuple, x_fit.round(9))), frozenset(map(tuple, x_new.round(9)))))
        return real(x_fit, y_fit, x_new, strength)

    monkeypatch.setattr(state_probe, "ridge_fit_predict", spy)
    state_probe.out_of_fold(x, y, episode)
    assert seen and all(not (fit & new) for fit, new in seen)  # no row is both fitted and scored
    with pytest.raises(ValueError, match="--episodes 5"):
        state_probe.out_of_fold(x[:12], y[:12], episode[:12])


def test_bootstrap_r2_of_the_full_sample_is_the_r2():
    rng = np.random.default_rng(2)
    episode = np.repeat(np.arange(6), 5)
    target, pred = rng.normal(size=(30, 3)), rng.normal(size=(30, 3))
    once = np.ones((1, 6))  # every episode drawn once: the replicate is the sample itself
    assert state_probe.r2_replicates(pred, target, episode, once)[0] == pytest.approx(state_probe.r2(pred, target))
    counts = state_probe.episode_counts(episode, n=50)
    assert counts.shape == (50, 6) and (counts.sum(1) == 6).all()


@pytest.mark.slow
def test_a_short_run_prints_the_fields_for_every_source(tmp_path, capsys):
    argv = ["eval", "metaworld-state", "--model", "vit_t16_metaworld", "--tasks", "drawer-open"]
    assert cli.main([*argv, "--episodes", "5", "--steps", "15", "--out", str(tmp_path), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert set(printed["encoders"]) == {"pretrained", "random-init", "proprio-only", "oracle-state"}
    task = printed["per_task"]["drawer-open"]
    for what in ("hand", "object"):
        for stat in (task["paired"]["pretrained - random-init"][what], task["encoders"]["pretrained"][what]):
            assert math.isfinite(stat["mean"]) and stat["ci95"][0] <= stat["ci95"][1]
    assert task["encoders"]["proprio-only"]["hand"]["mean"] > 0.99  # the hand is in the proprioception
    assert printed["protocol"]["episodes"] == 5 and (tmp_path / "summary.md").is_file()
