"""Render the measured tables in ``results/*.json`` into the docs that show them.

Each results file is one benchmark on one CPU: its date, CPU, command and conditions, then
``columns`` (``[key, title]`` or ``[key, title, format]``) and ``rows`` (dicts). A doc shows a file
between two markers; everything between them is generated, so the numbers have one home::

    <!-- results/inference_amd-epyc-avx2-2c.json -->
    <!-- /results/inference_amd-epyc-avx2-2c.json -->

Usage::

    python benchmarks/render_results.py          # rewrite the tables in docs/*.md
    python benchmarks/render_results.py --check  # exit 1 if a table is out of date
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
DOCS = ROOT / "docs"
REQUIRED = ("benchmark", "title", "date", "cpu", "command", "conditions", "columns", "rows")
BLOCK = re.compile(r"(<!-- (results/[\w.-]+\.json) -->\n)(.*?)(<!-- /\2 -->)", re.S)


def load(name: str) -> dict[str, Any]:
    """One results file, checked for the fields every file carries."""
    data = json.loads((ROOT / name).read_text())
    missing = [k for k in REQUIRED if k not in data]
    if missing:
        raise ValueError(f"{name}: missing {', '.join(missing)}; every results file records them")
    return data


def _cell(value: Any, fmt: str | None) -> str:
    if value is None:
        return "-"
    return format(value, fmt) if fmt and isinstance(value, (int, float)) else str(value)


def render(name: str) -> str:
    """The markdown of one results file: the table, then a line naming the file, CPU, date and command."""
    data = load(name)
    cols = [(c[0], c[1], c[2] if len(c) > 2 else None) for c in data["columns"]]
    lines = ["| " + " | ".join(title for _, title, _ in cols) + " |", "|" + "---|" * len(cols)]
    for row in data["rows"]:
        lines.append("| " + " | ".join(_cell(row.get(key), fmt) for key, _, fmt in cols) + " |")
    date = data["date"] or "date not recorded"
    lines += ["", f"From [`{name}`](../{name}): {data['cpu']}, {date}; `{data['command']}`; {data['conditions']}."]
    return "\n".join(lines) + "\n"


def update(text: str) -> str:
    """``text`` with every results block regenerated."""
    return BLOCK.sub(lambda m: m.group(1) + render(m.group(2)) + m.group(4), text)


def stale_docs() -> list[Path]:
    """The docs whose results tables differ from their files."""
    return [p for p in sorted(DOCS.rglob("*.md")) if update(p.read_text()) != p.read_text()]


def rendered_files() -> set[str]:
    """Every results file some doc shows."""
    return {m.group(2) for p in DOCS.rglob("*.md") for m in BLOCK.finditer(p.read_text())}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="Render results/*.json into the docs' tables.")
    p.add_argument("--check", action="store_true", help="only report the docs that are out of date")
    args = p.parse_args(argv)
    stale = stale_docs()
    if args.check:
        for path in stale:
            print(f"{path.relative_to(ROOT)}: out of date; run python benchmarks/render_results.py")
        return 1 if stale else 0
    for path in stale:
        path.write_text(update(path.read_text()))
        print(f"rendered {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
