"""The paired MetaWorld probe: common random numbers, the controls' inputs and the --json fields."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _robot import require_robot

import rsp_zoo.eval.robot  # noqa: F401  (first: it picks MuJoCo's headless EGL before mujoco loads)

require_robot()

from rsp_zoo.cli import _main as cli  # noqa: E402
from rsp_zoo.envs.metaworld import RobotEnv, check_camera, random_camera_offset  # noqa: E402
from rsp_zoo.eval.robot import probe  # noqa: E402
from rsp_zoo.eval.robot.demos import DemoSettings, load_or_record_demos  # noqa: E402
from rsp_zoo.eval.robot.protocol import PROTOCOLS  # noqa: E402
from rsp_zoo.eval.robot.sources import OracleState, ProprioOnly  # noqa: E402

SMOKE = PROTOCOLS["smoke"]
SOURCES = ("pretrained", "random-init", "proprio-only", "oracle-state")


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """``rsp-zoo eval metaworld --protocol smoke --aa --json``: its printed object and its folder."""
    out = tmp_path_factory.mktemp("smoke")
    capture = pytest.MonkeyPatch()
    printed: list[str] = []
    capture.setattr("builtins.print", lambda *a, **k: printed.append(" ".join(map(str, a))))
    try:
        argv = ["eval", "metaworld", "--model", "vit_t16_metaworld", "--protocol", "smoke"]
        status = cli.main([*argv, "--aa", "--out", str(out), "--json", "--no-progress"])
    finally:
        capture.undo()
    assert status == 0
    return json.loads(printed[-1]), out


def _interval(stat):
    assert set(stat) >= {"mean", "ci95"}
    lo, hi = stat["ci95"]
    assert -100.0 <= lo <= stat["mean"] <= hi <= 100.0
    return stat


@pytest.mark.slow
def test_json_has_the_named_fields(smoke_run):
    printed, _ = smoke_run
    _interval(printed["paired"]["pretrained - random-init"])
    _interval(printed["paired"]["pretrained - pretrained-aa"])
    assert set(printed["encoders"]) == {*SOURCES, "pretrained-aa", "proprio-only-aa"}
    for tag in SOURCES:
        assert 0.0 <= _interval(printed["encoders"][tag])["mean"] <= 100.0
    task = printed["per_task"]["drawer-open"]
    _interval(task["paired"]["pretrained - random-init"])
    assert all(_interval(task["encoders"][tag]) for tag in SOURCES)
    assert printed["protocol"]["name"] == "smoke" and printed["protocol"]["selection"] == "validation"
    assert "validation layouts" in printed["protocol"]["selection_rule"]
    # Two seeds of 3 episodes: enough to project what the +-5 target on the mean would take.
    projection = printed["power"]["projection"]
    assert projection["target_half_width"] == 5.0
    for design in (projection["at_protocol_episodes"], projection["at_best_episodes"]):
        assert design["seeds"] >= 1 and design["seconds"] > 0
    assert projection["at_protocol_episodes"]["episodes"] == SMOKE.episodes
    assert set(projection["variance_components"]) == {"drawer-open"}
    # The continuous score beside success, with its own A/A pair; the plan before the run and what it achieved.
    progress = printed["progress"]
    _interval(progress["paired"]["pretrained - random-init"])
    _interval(progress["paired"]["pretrained - pretrained-aa"])
    assert set(progress["power"]["aa_pretrained"]) == {"half_width", "contains_zero"}
    assert "best shaped reward" in progress["definition"]
    assert printed["protocol"]["version"] == 2 and "stops at that step" in printed["protocol"]["success_rule"]
    assert printed["plan"]["seeds"] == SMOKE.seeds and printed["plan"]["cpu_s"] > 0
    achieved = printed["achieved"]
    assert achieved["half_width"] == pytest.approx(printed["power"]["min_detectable_difference"], abs=0.01)
    assert achieved["projected_wall_s"] == printed["plan"]["wall_s"] and achieved["cpu_s_this_invocation"] > 0


@pytest.mark.slow
def test_each_episode_records_its_progress_and_steps(smoke_run):
    _, out = smoke_run
    for tag in SOURCES:
        run = json.loads((out / "runs" / tag / "drawer-open" / "seed0.json").read_text())
        success, progress, steps = (np.array(run[k]) for k in ("test_success", "test_progress", "test_steps"))
        assert len(success) == len(progress) == len(steps) == SMOKE.episodes
        assert (progress[success] == 1.0).all() and ((progress >= 0) & (progress <= 1)).all()
        assert (steps[~success] == SMOKE.horizon).all() and (steps <= SMOKE.horizon).all()
        assert run["steps_run"] >= steps.sum()


@pytest.mark.slow
def test_every_source_of_a_seed_gets_the_same_layouts_and_minibatches(smoke_run):
    _, out = smoke_run
    for seed in range(SMOKE.seeds):
        runs = {t: json.loads((out / "runs" / t / "drawer-open" / f"seed{seed}.json").read_text()) for t in SOURCES}
        ref = runs["pretrained"]
        assert ref["layouts"] == probe.layouts(SMOKE, seed)
        assert not set(ref["layouts"]["val"]) & set(ref["layouts"]["test"])  # selection never sees a test layout
        for run in runs.values():
            assert run["layouts"] == ref["layouts"] and run["policy_seed"] == seed
            # The digest is taken from the order train_policy actually drew its minibatches in.
            assert run["minibatch_order_sha256"] == ref["minibatch_order_sha256"]
        aa = json.loads((out / "runs" / "pretrained-aa" / "drawer-open" / f"seed{seed}.json").read_text())
        assert aa["layouts"] == ref["layouts"] and aa["policy_seed"] == seed + probe.AA_SEED_OFFSET
        assert aa["minibatch_order_sha256"] != ref["minibatch_order_sha256"]


@pytest.mark.slow
def test_two_encoders_roll_out_on_identical_layouts(tmp_path, monkeypatch):
    # What the envs were reset to, watched from outside the probe, for two encoders run apart.
    load_or_record_demos(DemoSettings("drawer-open", 0, 64, SMOKE.horizon, SMOKE.demos), tmp_path, progress=False)
    resets: dict[str, list[int]] = {}
    real_reset = RobotEnv.reset
    for tag in ("pretrained", "random-init"):
        seen = resets.setdefault(tag, [])
        monkeypatch.setattr(
            RobotEnv, "reset", lambda self, seed, seen=seen: seen.append(seed) or real_reset(self, seed)
        )
        run = dict(protocol=SMOKE, only=[tag], demo_cache=tmp_path, progress=False)
        probe.run_metaworld("vit_t16_metaworld", tmp_path / tag, workers=1, **run)  # the patched reset is here
    assert resets["pretrained"] == resets["random-init"] and len(resets["pretrained"]) > 0
    expected = [s for seed in range(SMOKE.seeds) for s in probe.layouts(SMOKE, seed)["val"] * 2]
    assert [s for s in resets["pretrained"] if s >= 2 * 10**6] == expected  # 2 checkpoints x the val layouts


def test_proprio_only_never_renders_and_feeds_the_policy_proprioception_alone(tmp_path, monkeypatch):
    demos = load_or_record_demos(DemoSettings("drawer-open", 0, 32, 6, 1), tmp_path, progress=False)
    data = probe.embed_demos(ProprioOnly(), demos)
    assert data["x"].shape == (6, 4)  # no image feature, only hand xyz and gripper
    torch.testing.assert_close(data["x"], torch.from_numpy(demos[0].proprio))

    def no_image(*args, **kwargs):
        raise AssertionError("proprio-only rendered a frame")

    monkeypatch.setattr(RobotEnv, "render", no_image)
    policy = probe.BCPolicy(0)
    envs = [RobotEnv("drawer-open", size=32) for _ in range(2)]
    try:
        episodes = probe.rollout(ProprioOnly(), policy, envs, [1, 2], horizon=5, record=True)
    finally:
        for env in envs:
            env.close()
    assert episodes.success.shape == (2,) and episodes.frames is None


def test_the_oracle_gets_the_simulator_state():
    with RobotEnv("hammer", size=32) as env:
        env.reset(5)
        for _ in range(4):
            env.step(np.array([0.3, 0.2, -0.1, 1.0]))
        sim = env.env
        feats = OracleState().features(None, env.obs[None])[0].numpy()
        hammer = sim.data.body("hammer").xpos  # read from MuJoCo's data, not from the observation
        np.testing.assert_allclose(feats[:3], hammer, atol=1e-5)
        np.testing.assert_allclose(feats[:3], sim._get_pos_objects()[:3], atol=1e-5)
        np.testing.assert_allclose(feats[-3:], sim._target_pos, atol=1e-5)
        assert feats.shape == (17,) and not np.allclose(feats[-3:], 0.0)


def test_a_random_camera_is_a_new_view_per_layout_and_the_same_view_for_a_layout():
    with RobotEnv("drawer-open", size=32, camera="random") as env:
        views = []
        for seed in (3, 4, 3):
            env.reset(seed)
            views.append(env.render())
        cam = env.env.data.cam("random")
        target = env.env.data.body("tablelink").xpos
        np.testing.assert_allclose(cam.xpos - target, random_camera_offset(3), atol=1e-6)
    assert (views[0] == views[2]).all() and not (views[0] == views[1]).all()
    with RobotEnv("drawer-open", size=32) as fixed:
        fixed.reset(3)
        assert not (fixed.render() == views[0]).all()
    with pytest.raises(ValueError, match="'random'"):
        RobotEnv("drawer-open", size=32, camera="no_such_camera")
    with pytest.raises(ValueError, match="empty --camera"):
        check_camera(" ")
