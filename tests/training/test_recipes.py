"""The default model's shell recipes build the commands they document (a fake Python records each one)."""

from __future__ import annotations

import os
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
RECIPES = ROOT / "training" / "recipes"
ASSET = ROOT / "training" / "assets" / "vit_t16_metaworld.rsp.safetensors"
# What the recipes read from the environment (their headers list them).
RECIPE_VARIABLES = set(
    "STEPS EPISODES VIEWS APPEARANCE TRAIN_FLAGS CAMERAS PROBE_FLAGS STATE_CAMERAS REPORT_FLAGS RENDER_SIZE "
    "INPUT_SIZE LR INIT_FROM STATE_ASSET STAGE_NOTE DEVICE BATCH WARMUP MEASURE BUDGET WORK RESERVE".split()
)
# A fake Python that records its arguments and leaves what the GPU stage copies: the trainer's log, the exports.
FAKE_PYTHON = """#!/bin/sh
printf "%s\\n" "$*" >> {log}
prev=""
for a in "$@"; do
  case "$prev" in
    --output_dir) mkdir -p "$a" && echo '{{"step": 30, "loss": 0.1, "step_s": 0.5}}' > "$a/log.jsonl" ;;
    --out|--manifest) mkdir -p "$(dirname "$a")" && : > "$a" ;;
  esac
  prev=$a
done
case "$*" in *fit_steps*) echo 123 ;; esac
"""

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="the recipes are bash scripts")


def run_recipe(tmp_path: Path, script: str, **env: str) -> list[list[str]]:
    """The argument lists the recipe passes to Python, in order; nothing is run."""
    log = tmp_path / "calls.txt"
    fake = tmp_path / "python"
    fake.write_text(FAKE_PYTHON.format(log=shlex.quote(str(log))))
    fake.chmod(0o755)
    clean = {k: v for k, v in os.environ.items() if k not in RECIPE_VARIABLES}  # the caller's own settings
    subprocess.run(
        ["bash", str(RECIPES / script), str(tmp_path / "out")],
        env={**clean, "PYTHON": str(fake), **env},
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    )
    return [line.split() for line in log.read_text().splitlines()]


def call_of(calls: list[list[str]], word: str) -> list[str]:
    found = [c for c in calls if word in c]
    assert found, f"no call with {word!r} in {calls}"
    return found[0]


def flag(call: list[str], name: str) -> str:
    return call[call.index(name) + 1]


def test_first_recipe_keeps_the_shipped_models_settings(tmp_path):
    calls = run_recipe(tmp_path, "vit_t16_metaworld.sh")
    train = call_of(calls, "training/pretrain.py")
    assert (flag(train, "--input_size"), flag(train, "--lr"), flag(train, "--max_steps")) == ("112", "1e-3", "9000")
    assert (flag(train, "--device"), flag(train, "--batch_size"), flag(train, "--warmup_steps")) == ("cpu", "8", "200")
    assert "--init_from" not in train
    assert flag(call_of(calls, "training.robot_video.metaworld"), "--size") == "128"
    assert any("metaworld" in c and "eval" in c for c in calls), "the probe runs by default"
    assert not any("--state" in c for c in calls), "no training state is exported unless asked"


def test_a_stage_continues_the_training_state_at_its_own_size_and_exports_the_next_one(tmp_path):
    calls = run_recipe(tmp_path, "vit_t16_metaworld_stage.sh", STEPS="30")
    train = call_of(calls, "training/pretrain.py")
    # The first stage has only the shipped encoder to start from; later ones the asset an earlier stage kept.
    assert flag(train, "--init_from") == ("training/assets/vit_t16_metaworld.rsp.safetensors" if ASSET.exists()
                                          else "vit_t16_metaworld")  # fmt: skip
    assert (flag(train, "--input_size"), flag(train, "--max_steps")) == ("160", "30")
    assert flag(call_of(calls, "training.robot_video.metaworld"), "--size") == "160"
    state = call_of(calls, "--state")
    assert state[state.index("--state") - 1].endswith("checkpoint-00000030.pth")
    assert flag(state, "--out") == str(tmp_path / "out" / "export" / "vit_t16_metaworld.rsp.safetensors")
    assert not any("metaworld" in c and "--protocol" in c for c in calls), "the stage leaves the probe out"
    report = call_of(calls, "training.recipes.default_model_report")
    assert report[report.index("--short_sides") + 1 :] == ["480", "160"]
    assert [flag(c, "--camera") for c in calls if "metaworld-state" in c] == ["random", "top_cap2"]


def test_a_stage_can_be_given_its_source(tmp_path):
    train = call_of(
        run_recipe(tmp_path, "vit_t16_metaworld_stage.sh", INIT_FROM="vit_s16_k400"), "training/pretrain.py"
    )
    assert flag(train, "--init_from") == "vit_s16_k400"


def test_a_gpu_stage_trains_on_the_gpu_with_every_core_and_returns_only_what_it_trained(tmp_path):
    out = tmp_path / "out"
    calls = run_recipe(tmp_path, "vit_t16_metaworld_gpu_stage.sh", STEPS="30", WORK=str(tmp_path / "work"))
    assert calls[0][1:] == ["require", "check", "render1", "render2"], "the carried parts are checked first"
    train = call_of(calls, "training/pretrain.py")
    assert (flag(train, "--device"), flag(train, "--batch_size"), flag(train, "--max_steps")) == ("cuda", "64", "30")
    assert flag(train, "--warmup_steps") == "3" and flag(train, "--num_workers") == str(os.cpu_count() - 1)
    assert flag(train, "--output_dir").startswith(str(tmp_path / "work")), "checkpoints stay on the machine"
    assert not any("default_model_report" in " ".join(c) or "metaworld-state" in c for c in calls), "measured here"
    assert sorted(p.name for p in out.iterdir()) == [
        "log.jsonl", "manifest.json", "vit_t16_metaworld.rsp.safetensors", "vit_t16_metaworld.safetensors"
    ]  # fmt: skip
    work = tmp_path / "work"
    (work / "robot_data" / "rendered.mp4").write_bytes(b"v")
    (work / "stage" / "train_vit_t16_metaworld" / "checkpoint-00000030.pth").write_bytes(b"c")
    run_recipe(tmp_path, "vit_t16_metaworld_gpu_stage.sh", STEPS="30", WORK=str(work))  # a repeated call
    assert (work / "robot_data" / "rendered.mp4").exists(), "the video is kept"
    assert not (work / "stage" / "train_vit_t16_metaworld" / "checkpoint-00000030.pth").exists(), "not resumed"


def test_a_gpu_stage_measures_a_step_then_fits_its_steps_to_the_budget_left(tmp_path):
    calls = run_recipe(tmp_path, "vit_t16_metaworld_gpu_stage.sh", WORK=str(tmp_path / "work"), BUDGET="400")
    calibrate, stage = [c for c in calls if "training/pretrain.py" in c]
    assert (flag(calibrate, "--max_steps"), flag(calibrate, "--log_every")) == ("60", "10")
    fit = call_of(calls, "training.recipes.fit_steps")
    assert fit[2].endswith("calibrate/train_vit_t16_metaworld/log.jsonl") and 0 < int(flag(fit, "--seconds")) <= 340
    assert (flag(stage, "--max_steps"), flag(stage, "--warmup_steps")) == ("123", "12")  # what fit_steps printed
    for run in ("calibrate", "stage"):  # one rendering, kept for a repeated call
        assert (tmp_path / "work" / run / "robot_data").resolve() == tmp_path / "work" / "robot_data"
