"""The calibration cache file, ``cache_dir()/calibration.json``: read it and check what it says.

The file is the user's, so :mod:`rsp_zoo.runtime._calibrate` trusts none of it as is: a file that is not
one this code writes, an entry that is no record of a gated measurement (:func:`entry_problem`),
or an entry whose key was edited away from its id (:func:`key_problem`) is named, in one line,
and measured again. An entry names the gate that admitted its choice (``"exact"`` or ``"task"``);
the thresholds are the code's (:data:`rsp_zoo.runtime._gate.GATES`), never numbers read from the file.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Any

from rsp_zoo.runtime._engine import BACKEND_PRECISIONS
from rsp_zoo.runtime._gate import GATES, MEASURES, Agreement, gate_problem

CACHE_FILE = "calibration.json"
CACHE_VERSION = 2  # 2: entries name their gate and record the task measures
MAX_CACHE_BYTES = 16 << 20  # 256 entries take well under 1 MiB: a larger file is not one this code wrote
ENGINE_LABELS = frozenset(
    f"{backend} {precision}" for backend, kinds in BACKEND_PRECISIONS.items() for precision in kinds
)


def cache_path() -> Path:
    """``cache_dir()/calibration.json`` (``$RSP_ZOO_HOME`` moves it with the rest of the cache)."""
    from rsp_zoo.hub._registry import cache_dir

    return cache_dir() / CACHE_FILE


def entry_id(key: dict[str, Any]) -> str:
    """The name of ``key``'s entry: a digest of the key, so an entry whose key was edited no longer matches it."""
    return hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]


def _kind(value: Any) -> str:
    """What a JSON value is, in JSON's words (for the warnings)."""
    kinds = {dict: "an object", list: "an array", str: "a string", bool: "a boolean", type(None): "null"}
    return kinds.get(type(value), "a number")


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 70 else text[:67] + "..."


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def read_entries(path: Path) -> tuple[dict[str, Any], str | None]:
    """The cache's entries and what is wrong with the file: None when nothing is, or when it is missing
    or another version's (a plain miss); the entries are {} whenever the file cannot be used."""
    try:
        size = path.stat().st_size
        if size > MAX_CACHE_BYTES:
            return {}, f"is {size} bytes, more than a calibration cache holds"
        data = json.loads(path.read_bytes())
    except FileNotFoundError:
        return {}, None
    except OSError as err:
        return {}, f"cannot be read ({err.strerror or type(err).__name__})"
    except (ValueError, RecursionError) as err:  # truncated, not UTF-8, another program's file, nested too deep
        return {}, f"is not JSON ({str(err).splitlines()[0][:120] if str(err) else type(err).__name__})"
    if not isinstance(data, dict):
        return {}, f"holds {_kind(data)}, not an object"
    if not _number(data.get("version")):
        return {}, f"field 'version' is {_show(data.get('version'))}, not a number"
    if data["version"] != CACHE_VERSION:  # written by another rsp-zoo: measured again and replaced
        return {}, None
    if not isinstance(data.get("entries"), dict):
        return {}, f"field 'entries' is {_kind(data.get('entries'))}, not an object"
    return data["entries"], None


def _table_problem(entry: dict[str, Any], name: str) -> str | None:
    """Why ``entry[name]`` (rates or cosines: engine label -> number) is unusable."""
    table = entry[name]
    if not isinstance(table, dict):
        return f"field {name!r} is {_kind(table)}, not an object"
    for label, value in table.items():
        if label not in ENGINE_LABELS:
            return f"field {name!r} names {_show(label)}, which is no engine"
        if name == "rates" and not (_number(value) and 0 < value < math.inf):
            return f"field 'rates' gives {label} {_show(value)}, not a positive finite img/s"
        # NaN is a cosine measure() records for an engine whose output was not finite (and rejected).
        if name == "cosines" and not (_number(value) and (math.isnan(value) or -1.001 <= value <= 1.001)):
            return f"field 'cosines' gives {label} {_show(value)}, not a cosine"
    return None


def _measures_problem(entry: dict[str, Any]) -> str | None:
    """Why ``entry["measures"]`` (engine label -> {task measure: a number, or null where the batch could
    not give it}) is unusable."""
    table = entry.get("measures", {})
    if not isinstance(table, dict):
        return f"field 'measures' is {_kind(table)}, not an object"
    for label, values in table.items():
        known = isinstance(values, dict) and set(values) <= set(MEASURES)
        if label not in ENGINE_LABELS or not known or not all(v is None or _number(v) for v in values.values()):
            return f"field 'measures' gives {_show(label)} {_show(values)}, not the task measures"
    return None


def _held(entry: dict[str, Any], label: str) -> str | None:
    """Why the record of ``label`` in ``entry`` fails the code's gate of the entry's name (None: it holds it).
    A task-gate record must give every measure the gate checks (a missing one fails it)."""
    measures = entry.get("measures", {}).get(label, {})
    return gate_problem(GATES[entry["gate"]], Agreement(entry["cosines"][label], measures))


def entry_problem(entry: Any, reference: str) -> str | None:
    """Why a cache entry is no record of a gated measurement (None: it is one).

    ``reference`` is the label of the engine every other is compared with (``"torch fp32"``): every
    timed engine but the reference, the chosen one included, must hold the code's gate of the name
    the entry gives, on the measures it recorded, whatever else the entry says about itself.
    """
    if not isinstance(entry, dict):
        return f"the entry is {_kind(entry)}, not an object"
    names = ("engine", "gate", "key", "measured_batch", "rates", "cosines")
    missing = [name for name in names if name not in entry]
    if missing:
        return f"field {missing[0]!r} is missing"
    engine = entry["engine"]
    label = " ".join(engine) if isinstance(engine, list) and all(isinstance(v, str) for v in engine) else None
    if label is None or len(engine) != 2 or label not in ENGINE_LABELS:
        return f"field 'engine' is {_show(engine)}, not one of {', '.join(sorted(ENGINE_LABELS))}"
    if not isinstance(entry["key"], dict):
        return f"field 'key' is {_kind(entry['key'])}, not an object"
    if not isinstance(entry["gate"], str) or entry["gate"] not in GATES:
        return f"field 'gate' is {_show(entry['gate'])}, not one of {', '.join(GATES)}"
    key_gate = entry["key"].get("gate")
    if isinstance(key_gate, dict) and key_gate.get("name") != entry["gate"]:
        return f"field 'gate' is {entry['gate']!r}, but the key was gated by {_show(key_gate.get('name'))}"
    batch = entry["measured_batch"]
    if not (isinstance(batch, int) and not isinstance(batch, bool) and batch >= 1):
        return f"field 'measured_batch' is {_show(batch)}, not a batch size"
    problem = _table_problem(entry, "rates") or _table_problem(entry, "cosines") or _measures_problem(entry)
    if problem:
        return problem
    rates, cosines = entry["rates"], entry["cosines"]
    if reference not in rates:
        return f"field 'rates' has no {reference} (the reference is always timed)"
    for timed in rates:
        if timed not in cosines:
            return f"field 'cosines' has no {timed}, which field 'rates' times"
        failed = _held(entry, timed) if timed != reference else None
        if failed:
            return f"{timed} is timed, but its record fails the {entry['gate']} gate: {failed}"
    if label not in rates:
        return f"field 'engine' is {label}, which the accuracy gate never passed (not in field 'rates')"
    for name, kind in {"rejected": dict, "measured_at": str, "seconds": (int, float)}.items():
        if name in entry and not isinstance(entry[name], kind):
            return f"field {name!r} is {_kind(entry[name])}"
    bad_reason = any(not isinstance(v, str) for v in entry.get("rejected", {}).values())
    return "field 'rejected' gives a reason that is not a string" if bad_reason else None


def key_problem(recorded: dict[str, Any], wanted: dict[str, Any]) -> str | None:
    """Which field of an entry's key was edited away from the key its id was made from (None: none)."""
    for name in sorted(set(recorded) | set(wanted)):
        if recorded.get(name, "(none)") != wanted.get(name, "(none)"):
            return f"field 'key.{name}' is {_show(recorded.get(name))}, not this run's {_show(wanted.get(name))}"
    return None
