"""The default model's report (training/recipes/default_model_report.py) on a tiny checkpoint: held-out views."""

from __future__ import annotations

import json

import pytest
from PIL import Image

import rsp_zoo.eval.robot  # noqa: F401  (first: it picks MuJoCo's headless EGL before mujoco loads)

pytest.importorskip("metaworld", reason="the robot extra is not installed: pip install 'rsp-zoo[robot]'")

from training.checkpoint import save_checkpoint
from training.config import model_config
from training.model import RSP, release_state_dict
from training.recipes import default_model_report
from training.robot_video import metaworld


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    cfg = model_config(
        "rsp_vit_tiny_patch16", img_size=64, depth=2, decoder_embed_dim=64, decoder_depth=1, decoder_num_heads=2
    )
    model = RSP(cfg)
    path = tmp_path_factory.mktemp("ckpt") / "checkpoint-00000001.pth"
    return save_checkpoint(path, {"model": release_state_dict(model), "model_config": cfg.to_dict()})


def test_held_out_cameras_are_measured_at_each_short_side(tmp_path, checkpoint):
    data = tmp_path / "data"
    job = metaworld.Job("reach", "held_out", 1, 64, 8, 2, 0.3, data, views=1, appearance=True)
    metaworld.run_job(job)
    out = tmp_path / "report"
    report = default_model_report.main([
        str(checkpoint), "--held_out", str(data / "held_out"), "--out", str(out),
        "--pairs_per_video", "1", "--prior_samples", "1", "--sequences_per_clip", "0", "--random_seeds", "0",
        "--davis_cameras", "random", "--davis_tasks", "reach", "--davis_seeds", "5", "6", "--davis_frames", "3",
        "--short_sides", "64", "48",
    ])  # fmt: skip
    assert sorted(report["prediction"]) == ["reach", "reach/views"]  # top_cap2 and corner; the held-out view
    assert report["prediction"]["reach/views"]["pairs"] == 1
    assert sorted(report["label_propagation"]) == ["metaworld_davis_random@48px", "metaworld_davis_random@64px"]
    for result in report["label_propagation"].values():
        assert 0 <= result["trained"]["J&F-Mean"] <= 1 and len(result["random_init_runs"]) == 1
        paired = result["trained - best random init"]
        assert paired["sequences"] == 2 and paired["ci95"][0] <= paired["mean"] <= paired["ci95"][1]
    listed = (out / "metaworld_davis_random" / "ImageSets" / "2017" / "val.txt").read_text().split()
    assert listed == ["mw-reach-s5-random", "mw-reach-s6-random"]  # one pose per seed


def test_training_layouts_are_refused_as_held_out_cameras(tmp_path, checkpoint):
    seed = str(metaworld.layout_seed("train", 3))
    with pytest.raises(SystemExit):
        default_model_report.main(
            [str(checkpoint), "--held_out", str(tmp_path), "--out", str(tmp_path), "--davis_seeds", seed]
        )


def test_random_inits_measured_while_training_are_kept_and_the_trained_encoder_recomputed(tmp_path, checkpoint):
    out = tmp_path / "report"
    flags = [
        str(checkpoint), "--held_out", str(tmp_path / "data" / "held_out"), "--out", str(out),
        "--sequences_per_clip", "0", "--random_seeds", "0", "--davis_cameras", "random", "--davis_tasks", "reach",
        "--davis_seeds", "5", "--davis_frames", "3", "--short_sides", "48",
    ]  # fmt: skip
    early = default_model_report.main([*flags, "--baseline_only"])  # no held-out videos yet: no prediction
    assert "prediction" not in early and (out / "baseline.json").is_file()
    assert "trained" not in early["label_propagation"]["metaworld_davis_random@48px"]
    runs = out / "davis_runs_metaworld_davis_random_48px"
    (random_summary,) = runs.glob("random_init_seed0-*/summary.json")
    scored = random_summary.stat().st_mtime_ns
    metaworld.run_job(metaworld.Job("reach", "held_out", 1, 64, 8, 2, 0.3, tmp_path / "data"))
    final = default_model_report.main(flags)["label_propagation"]["metaworld_davis_random@48px"]
    assert final["random_init_runs"] == early["label_propagation"]["metaworld_davis_random@48px"]["random_init_runs"]
    assert random_summary.stat().st_mtime_ns == scored  # kept from disk, not even rescored
    assert json.loads((runs / "trained" / "summary.json").read_text())["run"]["computed"] == ["mw-reach-s5-random"]
    first = min((out / "metaworld_davis_random" / "JPEGImages").glob("*/mw-reach-s5-random/*"))
    Image.open(first).save(first, quality=20)  # other frames under the same name: a new random-init folder
    default_model_report.main([*flags, "--baseline_only"])
    assert len(list(runs.glob("random_init_seed0-*"))) == 2


def test_a_training_state_asset_is_measured_as_its_checkpoint_would_be():
    """What a GPU stage sends back is the asset, not the checkpoint: the report reads it, every part, in fp32."""
    from pathlib import Path

    from training.state_asset import read_state_asset

    asset = Path(__file__).resolve().parents[2] / "training" / "assets" / "vit_t16_metaworld.rsp.safetensors"
    if not asset.exists():
        pytest.skip("no stage has been kept yet")
    model = default_model_report.load_rsp(asset)
    tensors, cfg, _ = read_state_asset(asset)
    assert model.cfg == cfg and not model.training
    assert release_state_dict(model).keys() == tensors.keys()
    assert all(v.dtype.is_floating_point and v.dtype != tensors[k].dtype for k, v in release_state_dict(model).items())
    assert all((v == tensors[k].float()).all() for k, v in release_state_dict(model).items())


def test_the_paired_difference_is_to_the_best_random_init_sequence_by_sequence():
    def summary(scores):  # a DAVIS summary: global J&F (here the sequences' mean) and per sequence
        per_sequence = {f"seq{i}": {"J&F-Mean": v} for i, v in enumerate(scores)}
        return {"global": {"J&F-Mean": sum(scores) / len(scores)}, "per_sequence": per_sequence}

    trained = summary([0.5, 0.6, 0.7, 0.8])
    weaker, best = summary([0.1, 0.1, 0.1, 0.1]), summary([0.4, 0.6, 0.8, 0.6])
    paired = default_model_report.paired_to_best_random_init(trained, [weaker, best], [3, 7])
    assert paired["random_init_seed"] == 7 and paired["sequences"] == 4
    assert paired["mean"] == pytest.approx(0.05)  # (0.1 + 0 - 0.1 + 0.2) / 4, not the weaker init's 0.55
    lo, hi = paired["ci95"]
    assert -0.1 <= lo < 0.05 < hi <= 0.2  # the per-sequence differences bound the resampled means
    same = default_model_report.paired_to_best_random_init(best, [best], [0])
    assert same["mean"] == 0 and same["ci95"] == [0, 0]
