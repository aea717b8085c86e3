"""A config field and its command-line flag: the metadata ``training/config.py`` declares each field with.

:func:`option` makes a dataclass field whose metadata is its flag (spellings, help, choices), its
valid values (type and bounds, checked by :func:`check_fields`) and what a resumed run may do with it
(``FIXED``, ``WARN``, ``FREE``). ``training/pretrain.py`` generates the parser from this metadata;
:func:`load_config_file` reads a ``--config`` file into the same sections.
"""

from __future__ import annotations

import json
import math
from dataclasses import Field, field, fields
from pathlib import Path
from typing import Any

# What a resumed run may change (a field's ``resume``): FIXED fields are refused (the weights'
# shapes, the data stream), WARN fields are taken with a warning (they weigh the loss or steer the
# optimiser), FREE fields are how the run is carried out.
FIXED, WARN, FREE = "fixed", "warn", "free"


def option(
    default: Any,
    help: str,
    *flags: str,
    choices: tuple[str, ...] | None = None,
    kind: type | None = None,
    low: float | None = None,
    above: float | None = None,
    below: float | None = None,
    high: float | None = None,
    resume: str = FREE,
    negative: tuple[str, ...] = (),
) -> Any:
    """A config field and its flag.

    Args:
        default: the value with no flag given.
        help: the flag's help line.
        flags: its spellings, the first the one messages name (default ``--NAME``).
        choices: the values it takes, when they are a few strings.
        kind: the value's type, for ``None`` defaults.
        low, above, below, high: bounds, ``low <= v``, ``above < v``, ``v < below``, ``v <= high``.
        resume: what a resumed run may do with it: ``FIXED``, ``WARN`` or ``FREE``.
        negative: the bare negative spellings of a boolean (the authors' ``--no_pin_mem``).
    """
    meta = {"help": help, "flags": flags, "choices": choices, "kind": kind or type(default), "resume": resume}
    meta.update(low=low, above=above, below=below, high=high, negative=negative)
    return field(default=default, metadata=meta)


def flags_of(f: Field) -> tuple[str, ...]:
    """A field's command-line spellings, the first the one messages name."""
    return f.metadata["flags"] or (f"--{f.name}",)


# (bound, a failing comparison, how the message says the rule)
_BOUNDS = (("low", float.__lt__, ">="), ("above", float.__le__, ">"), ("below", float.__ge__, "<"),
           ("high", float.__gt__, "<="))  # fmt: skip


def check_fields(obj: Any, section: str) -> None:
    """Type, finiteness, bounds and choices of every field of ``obj``, from its metadata; one line naming the flag."""
    for f in fields(obj):
        meta, value = f.metadata, getattr(obj, f.name)
        where = f"{flags_of(f)[0]} ({section}.{f.name})"
        if value is None and f.default is None:
            continue
        kind = meta["kind"]
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
            object.__setattr__(obj, f.name, value)  # a config file's 1 for 1.0
        if not isinstance(value, kind) or (kind is int and isinstance(value, bool)):
            raise ValueError(f"{where} must be of type {kind.__name__}, got {value!r}")
        if kind is float and not math.isfinite(value):
            raise ValueError(f"{where} must be a finite number, got {value}")
        if meta["choices"] and value not in meta["choices"]:
            raise ValueError(f"{where} must be one of {', '.join(meta['choices'])}; got {value!r}")
        for bound, fails, says in _BOUNDS:
            limit = meta[bound]
            if limit is not None and fails(float(value), float(limit)):
                raise ValueError(f"{where} must be {says} {limit}, got {value}")


def load_config_file(path: str | Path) -> dict[str, dict[str, Any]]:
    """The sections of a ``--config`` file (``.json``, or ``.yaml`` / ``.yml``), as mappings to merge flags into."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise ValueError(f"--config {path}: cannot read it ({err.strerror or err})") from None
    suffix = path.suffix.lower()
    if suffix == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise ValueError(f"--config {path} is not valid JSON: {err}") from None
    elif suffix in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError as err:
            raise ValueError(f"--config {path} is not valid YAML: {' '.join(str(err).split())}") from None
    else:
        raise ValueError(f"--config {path}: name a .json, .yaml or .yml file")
    if data is None:
        return {}
    if not isinstance(data, dict) or not all(isinstance(v, dict) or v is None for v in data.values()):
        raise ValueError(f"--config {path} must map the sections model, data, optim, run to their fields")
    return {name: dict(values or {}) for name, values in data.items()}
