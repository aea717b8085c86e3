"""training/recipes/cls_state_probe.py: ridge R^2 of positions from a frozen [CLS], split by episode."""

from __future__ import annotations

import math

import numpy as np
import pytest

import rsp_zoo.eval.robot  # noqa: F401  (first: it picks MuJoCo's headless EGL before mujoco loads)

pytest.importorskip("metaworld", reason="the robot extra is not installed: pip install 'rsp-zoo[robot]'")

from training.recipes import cls_state_probe


def test_ridge_r2_recovers_a_linear_map_and_scores_noise_near_zero():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 16))
    linear = x @ rng.normal(size=(16, 3))
    assert cls_state_probe.ridge_r2(x[:300], linear[:300], x[300:], linear[300:], 0.1) > 0.999
    noise = rng.normal(size=(400, 3))
    assert cls_state_probe.ridge_r2(x[:300], noise[:300], x[300:], noise[300:], 0.1) < 0.05


def test_the_strength_is_chosen_on_validation_episodes_never_on_the_test_ones(monkeypatch):
    calls = []
    real = cls_state_probe.ridge_r2

    def spy(x_fit, y_fit, x_test, y_test, strength):
        calls.append((len(x_fit), len(x_test)))
        return real(x_fit, y_fit, x_test, y_test, strength)

    monkeypatch.setattr(cls_state_probe, "ridge_r2", spy)
    episode = np.repeat(np.arange(10), 4)  # 10 episodes of 4 frames: fit 6, validation 2, test 2
    rng = np.random.default_rng(1)
    cls_state_probe.state_r2(rng.normal(size=(40, 5)), rng.normal(size=(40, 3)), episode)
    assert calls[:-1] == [(24, 8)] * len(cls_state_probe.RIDGE_STRENGTHS)
    assert calls[-1] == (32, 8)  # the final fit uses fit + validation, scored on the 2 test episodes


@pytest.mark.slow
def test_a_short_run_scores_both_encoders_on_a_task(tmp_path):
    flags = ["--tasks", "drawer-open", "--episodes", "5", "--steps", "30", "--json", str(tmp_path / "r")]
    results = cls_state_probe.main(["vit_t16_metaworld", *flags])
    assert set(results["drawer-open"]) == {"hand", "object"}
    for scores in results["drawer-open"].values():
        assert set(scores) == {"pretrained", "random-init"} and all(math.isfinite(v) for v in scores.values())
    assert (tmp_path / "r").is_file()
