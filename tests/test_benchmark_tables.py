"""benchmarks/run_all.py's table: every inference and training row carries its matmul limit."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import run_all  # noqa: E402 (a benchmark script, found through the path set above)


def _inference_row(path: str, rate: float, batch: int = 1, **extra) -> dict:
    row = {"path": path, "batch": batch, "images_per_s": rate, "ratio": rate / 5.0, "ms_per_batch": 1e3 * batch / rate}
    return {**row, "setup_s": 3.0, "limit_kind": "fp32 torch", "limit_images_per_s": 10.0, **extra}


def test_inference_rows_carry_the_limit_and_the_chosen_engine():
    data = {
        "model": "vit_s16_k400",
        "cpu": "AMD EPYC, 2 cores, no bf16 units (AVX2)",
        "default_path": "engine auto (calibrated)",
        "results": [
            _inference_row("eager fp32", 5.0),
            _inference_row("engine auto (calibrated)", 8.0, chosen="auto: 224x224 b1 openvino fp32"),
            {"path": "fp32 torch.compile", "batch": 1, "note": "unavailable (no compiler)"},
        ],
    }
    (row,) = run_all.inference_rows(data, peak=1.5)
    assert row["ratio"] == pytest.approx(1.6)
    assert row["limit"] == "10.0 img/s fp32 torch, 80% of it"
    assert "(the default: auto: 224x224 b1 openvino fp32)" in row["measurement"]
    assert "(50% of its limit)" in row["baseline"]


def test_training_rows_carry_the_limit(capsys):
    def result(name: str, rate: float, limit_s: float | None) -> dict:
        return {"row": name, "pairs_per_s": rate, "step_s": 8 / rate, "peak_gib": 4.0, "flops": 9.4e11,
                "limit_s": limit_s}  # fmt: skip

    data = {"results": [result("release", 0.2, 8.0), result("ours fp32", 0.4, 8.0), result("authors fp32", 0.2, None)]}
    rows = run_all.train_step_rows(data, 0.0)
    ours = next(r for r in rows if r["measurement"].startswith("ours fp32 vs the authors"))
    assert ours["ratio"] == pytest.approx(2.0) and ours["limit"] == "8.00 s/step (940 GFLOP), 40% of it"
    run_all.print_table(rows)
    printed = capsys.readouterr().out
    assert "| matmul limit |" in printed and "40% of it |" in printed
    assert all(line.count("|") == 8 for line in printed.strip().splitlines())
