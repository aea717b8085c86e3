"""The GPU stage's sizing (training/recipes/fit_steps.py): steps that fit a budget at a calibration run's speed."""

from __future__ import annotations

import json

import pytest

from training.recipes.fit_steps import fit_steps, main


def write_log(path, step_s_by_step):
    rows = [{"event": "start", "step": 0}] + [{"step": k, "loss": 0.1, "step_s": v} for k, v in step_s_by_step.items()]
    path.write_text("\n".join(json.dumps(r) for r in rows) + "\n")
    return path


def test_the_median_speed_after_start_up_sets_the_steps(tmp_path):
    log = write_log(tmp_path / "log.jsonl", {10: 9.0, 20: 5.0, 30: 0.5, 40: 0.4, 50: 0.6})  # 10, 20: start-up
    assert fit_steps(log, 100.0, skip=20) == 200  # 100 s / median(0.5, 0.4, 0.6)
    assert fit_steps(log, 100.0, skip=0) == 166  # the start-up rows, counted, move the median to 0.6 s


def test_no_time_left_or_no_speed_logged_is_one_line(tmp_path, capsys):
    log = write_log(tmp_path / "log.jsonl", {10: 0.5})
    with pytest.raises(SystemExit, match="logs no step_s after step 20"):
        fit_steps(log, 100.0)
    with pytest.raises(SystemExit, match="-5 s left to train.*BUDGET"):
        fit_steps(log, -5.0, skip=0)
    with pytest.raises(SystemExit, match="not one step fits"):
        main([str(log), "--seconds", "0.1", "--skip", "0"])
    assert main([str(log), "--seconds", "10", "--skip", "0"]) == 0
    assert capsys.readouterr().out.strip() == "20"
