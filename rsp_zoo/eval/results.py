"""A benchmark's scores: the global and per-sequence numbers, and the CSV tables they are written as."""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rsp_zoo.data._fileio import atomic_write

Table = tuple[list[str], list[list[Any]]]  # header, rows


@dataclass
class Scores:
    """What scoring a results folder gives.

    Attributes:
        summary: the global scores under the benchmark's official names (``J&F-Mean``, ``mIoU``, ``PCK@0.1``).
        per_sequence: each video's scores.
        tables: CSV file name -> (header, rows), written by :meth:`write_tables`.
    """

    summary: dict[str, Any]
    per_sequence: dict[str, dict[str, Any]]
    tables: dict[str, Table] = field(default_factory=dict)

    def write_tables(self, folder: str | os.PathLike) -> list[Path]:
        """Write every table into ``folder`` (atomically); returns their paths."""
        return [write_csv(Path(folder) / name, header, rows) for name, (header, rows) in self.tables.items()]


def write_csv(path: Path, header: Sequence[str], rows: Iterable[Sequence[Any]]) -> Path:
    """A CSV table (floats with 6 decimals), written atomically."""
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(header)
    writer.writerows([f"{v:.6f}" if isinstance(v, float) else v for v in row] for row in rows)
    return atomic_write(path, text.getvalue())


def sequence_table(per_sequence: Mapping[str, Mapping[str, Any]]) -> Table:
    """``per_sequence`` as a table: a ``Sequence`` column, then one column per score."""
    columns = list(next(iter(per_sequence.values()), {}))
    return ["Sequence", *columns], [[name, *(scores[c] for c in columns)] for name, scores in per_sequence.items()]
