"""results/*.json: every measured table carries its date, CPU and command, and the docs show it as stored."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
import render_results  # noqa: E402 (a benchmark script, found through the path set above)

FILES = sorted(f"results/{p.name}" for p in (ROOT / "results").glob("*.json"))


@pytest.mark.parametrize("name", FILES)
def test_each_results_file_records_its_run_and_is_shown_in_a_doc(name):
    data = render_results.load(name)
    assert data["cpu"] and data["command"] and data["rows"]
    keys = {c[0] for c in data["columns"]}
    assert all(set(row) <= keys for row in data["rows"]), "a row has a key no column shows"
    assert name in render_results.rendered_files(), f"{name} is in no doc; add its markers"


def test_the_docs_tables_match_the_results_files():
    stale = [str(p.relative_to(ROOT)) for p in render_results.stale_docs()]
    assert not stale, f"run python benchmarks/render_results.py: {stale}"


def test_a_missing_field_is_named(tmp_path, monkeypatch):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "x.json").write_text('{"benchmark": "x", "rows": []}')
    monkeypatch.setattr(render_results, "ROOT", tmp_path)
    with pytest.raises(ValueError, match="missing title, date, cpu, command, conditions, columns"):
        render_results.load("results/x.json")
