"""Every example runs, as a newcomer runs it (a subprocess from the repository root), in a small setting."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import rsp_zoo

ROOT = Path(__file__).resolve().parents[1]


def run_example(script: str, *args: str) -> str:
    result = subprocess.run(
        [sys.executable, str(ROOT / "examples" / script), *args], cwd=ROOT, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, f"{script} failed:\n{result.stdout}\n{result.stderr}"
    return result.stdout


def test_quickstart(tmp_path):
    image = tmp_path / "photo.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (120, 90, 3), dtype=np.uint8)).save(image)
    out = run_example("quickstart.py", "--image", str(image))
    _, size, _ = rsp_zoo.model_info(rsp_zoo.DEFAULT_MODEL)["input_size"]
    assert f"input (1, 3, {size}, {size}) -> [CLS] (192,)" in out
    assert f"patch grid (1, {size // 16}, {size // 16}, 192)" in out


def test_robot_features(tmp_path):
    out = run_example("robot_features.py", "--frames", "4", "--out", str(tmp_path / "f.npy"))
    assert "features (4, 192)" in out
    assert np.load(tmp_path / "f.npy").shape == (4, 192)


def test_robot_gym_wraps_a_metaworld_task_and_trains_bc_on_its_features():
    out = run_example("robot_gym.py", "--episodes", "2", "--steps", "5", "--precision", "fp32")
    assert "pixels Box(-inf, inf, (3, 192), float32), state (39,)" in out  # 3 frames of [CLS], D = 192
    assert "random policy: 5 steps" in out and "(engine torch fp32)" in out
    assert "2 expert demos: 10 steps, policy input (580,)" in out  # 3 x 192 + hand xyz and gripper
    mse = float(out.split("BC training: MSE ")[1].split()[0])
    assert 0.0 <= mse < 0.1 and "BC policy: 5 steps" in out


def test_correspondence_draws_a_png(tmp_path):
    png = tmp_path / "c.png"
    out = run_example("correspondence.py", "--size", "64", "96", "--out", str(png))
    assert "mutual matches of 24 patches" in out
    with Image.open(png) as image:
        assert image.size == (192, 64)


def test_label_propagation_writes_an_overlay(tmp_path):
    out = run_example("label_propagation.py", "--frames", "3", "--size", "48", "80", "--out", str(tmp_path))
    assert "J-mean" in out
    with Image.open(tmp_path / "overlay.png") as image:
        assert image.size == (3 * 80, 48)


def test_onnx_export(tmp_path):
    out = run_example("onnx_export.py", "--img-size", "32", "--out", str(tmp_path / "e.onnx"))
    assert "(ok)" in out and "cls (3, 192), patch_tokens (3, 4, 192)" in out


@pytest.mark.slow
def test_demo_main_job(tmp_path):
    out = run_example("demo.py", "--out", str(tmp_path), "--max-frames", "3", "--seq-frames", "3")
    assert "1. embedded 3 frames" in out and "2. label propagation" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames"] == 3 and 0.0 <= summary["J_mean"] <= 1.0
    assert np.load(tmp_path / "embeddings.npy").shape == (3, 192)
    header = json.loads((tmp_path / "embeddings.json").read_text())
    assert [r["frame"] for r in header["inputs"]] == [0, 4, 8]
    assert (tmp_path / "overlay.png").is_file()


def test_readme_first_snippet_runs_and_prints_the_shapes_it_states():
    readme = (ROOT / "README.md").read_text()
    snippet = readme.split("```python\n", 1)[1].split("```", 1)[0]
    result = subprocess.run([sys.executable, "-c", snippet], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    stated = [line.split("# ", 1)[1].split(":", 1)[0] for line in snippet.splitlines() if line.startswith("print(")]
    assert result.stdout.split("\n")[:2] == [s.replace("(", "torch.Size([").replace(")", "])") for s in stated]
