"""metaworld-davis: rendered robot rollouts with true masks, read and scored as DAVIS 2017."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

import rsp_zoo.eval.robot  # noqa: F401  (first: it picks MuJoCo's headless EGL before mujoco loads)

pytest.importorskip("metaworld", reason="the robot extra is not installed: pip install 'rsp-zoo[robot]'")

from rsp_zoo.cli._main import main  # noqa: E402
from rsp_zoo.eval.datasets import load_davis, read_label_map, write_indexed_png  # noqa: E402
from rsp_zoo.eval.metrics import davis_sequence_scores, summarize_davis  # noqa: E402
from rsp_zoo.eval.robot.davis_export import export_metaworld_davis  # noqa: E402
from rsp_zoo.eval.run import score_davis  # noqa: E402


@pytest.fixture(scope="module")
def mw_davis(tmp_path_factory):
    root = tmp_path_factory.mktemp("mwdavis")
    export_metaworld_davis(root, tasks=["drawer-open"], frames=4, progress=False)
    return root


def test_layout_is_davis_2017(mw_davis):
    assert (mw_davis / "ImageSets" / "2017" / "val.txt").read_text() == "mw-drawer-open-s0\n"
    (seq,) = load_davis(mw_davis)
    assert seq.name == "mw-drawer-open-s0" and len(seq.frames) == 4
    first = read_label_map(seq.annotations[0])
    assert first.shape == (480, 854)  # DAVIS 480p
    # The gripper (1) and the drawer (2), each a real region of the first frame.
    ids, counts = np.unique(first, return_counts=True)
    assert ids.tolist() == [0, 1, 2] and counts.min() > 500


def test_scores_match_the_known_answer_rule(mw_davis, tmp_path):
    (seq,) = load_davis(mw_davis)
    gt = np.stack([read_label_map(p) for p in seq.annotations])
    assert score_davis(mw_davis, mw_davis / "Annotations" / "480p").summary["J&F-Mean"] == 1.0
    # Object 2 missed after the first frame: J = F = 0 for it and 1 for the gripper (frames 1..2 scored).
    pred = gt.copy()
    pred[1:][pred[1:] == 2] = 0
    for i, ids in enumerate(pred):
        write_indexed_png(tmp_path / seq.name / f"{i:05d}.png", ids)
    summary = score_davis(mw_davis, tmp_path).summary
    assert summary == summarize_davis(davis_sequence_scores(seq.name, gt, pred))
    assert summary["J-Mean"] == 0.5 and summary["F-Mean"] == 0.5 and summary["J&F-Mean"] == 0.5
    assert summary["J-Recall"] == 0.5 and summary["J-Decay"] == 0.0


def test_cli_writes_and_eval_davis_reads_it(mw_davis, tmp_path, capsys):
    root = tmp_path / "data"
    assert (
        main(
            ["data", "metaworld-davis", "--out", str(root), "--tasks", "drawer-open", "--frames", "4", "--no-progress"]
        )
        == 0
    )
    for sub in ("JPEGImages", "Annotations"):
        left, right = mw_davis / sub / "480p" / "mw-drawer-open-s0", root / sub / "480p" / "mw-drawer-open-s0"
        assert sorted(p.name for p in left.iterdir()) == sorted(p.name for p in right.iterdir())
    masks = sorted((root / "Annotations" / "480p" / "mw-drawer-open-s0").iterdir())
    ref = sorted((mw_davis / "Annotations" / "480p" / "mw-drawer-open-s0").iterdir())
    assert all(np.array_equal(read_label_map(a), read_label_map(b)) for a, b in zip(masks, ref, strict=True))
    shutil.rmtree(root / "JPEGImages")  # a cut export: the rerun re-renders what is missing
    out = tmp_path / "eval"
    assert (
        main(
            ["data", "metaworld-davis", "--out", str(root), "--tasks", "drawer-open", "--frames", "4", "--no-progress"]
        )
        == 0
    )
    code = main(
        ["eval", "davis", "--model", "vit_t16_metaworld", "--data", str(root), "--out", str(out), "--no-progress"]
    )
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert 0.0 < summary["global"]["J&F-Mean"] <= 1.0
    assert len(list((out / "mw-drawer-open-s0").glob("*.png"))) == 4


def test_the_scripted_experts_print_no_gain_warning():
    import warnings

    from rsp_zoo.envs.metaworld import RobotEnv, scripted_policy

    with RobotEnv("hammer", size=32) as env, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        obs, expert = env.reset(0), scripted_policy("hammer")
        for _ in range(30):
            obs, _ = env.step(expert.get_action(obs))
    assert not [w for w in caught if "Constant" in str(w.message)]
