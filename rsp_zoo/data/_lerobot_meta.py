"""Checks of a LeRobot dataset for :mod:`rsp_zoo.data._lerobot`: its paths, info.json, episodes and data table.

- A dataset is read only inside its root: every file (``meta/info.json``, the episodes metadata,
  the data parquet, each video the ``video_path`` template names) is resolved, links followed,
  and refused when it leads out of the (resolved) root.
- ``video_path`` is expanded only from LeRobot's own fields, as plain names with at most an
  integer width (``{video_key}``, ``{chunk_index:03d}``): no attribute or index access, no
  conversion, no positional field. A camera key is one path component.
- The metadata is checked against itself: fps a number > 0; episode indices unique integers;
  lengths > 0; timestamps finite and ordered; the episodes of one video file following each
  other without overlapping, as their ``dataset_from_index`` ranges do; the data table's
  ``index`` unique and non-null (in v3.0 ``dataset_from_index + frame_index``), each episode's
  ``frame_index`` exactly ``0 .. length - 1``. Each video's frame rate must be ``fps``.

Every failure is a :class:`~rsp_zoo.errors.DatasetError` naming the file, the field and the episode.
"""

from __future__ import annotations

import json
import math
import numbers
import re
import string
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rsp_zoo.errors import DatasetError

if TYPE_CHECKING:
    from rsp_zoo.data._lerobot import Clip

VERSIONS = ("v3.0", "v2.1", "v2.0")
INFO = Path("meta") / "info.json"
INDEX_COLUMNS = ("index", "episode_index", "frame_index")
DEFAULT_CHUNKS_SIZE = 1000  # LeRobot's, when a v2 info.json does not record it
# The fields of LeRobot's video_path template per version, and those that tell its files apart.
TEMPLATE_FIELDS = {
    "v3.0": ("video_key", "chunk_index", "file_index"),
    "v2": ("video_key", "episode_chunk", "episode_index"),
}
REQUIRED_FIELDS = {"v3.0": ("video_key", "chunk_index", "file_index"), "v2": ("video_key", "episode_index")}
_WIDTH = re.compile(r"(?:0?[1-9]\d?)?d")  # :d, :3d, :03d, :06d


def _pyarrow() -> Any:
    """``pyarrow`` with ``pyarrow.parquet`` loaded: an optional dependency, so its absence names the extra."""
    try:
        import pyarrow
        import pyarrow.parquet
    except ModuleNotFoundError:
        raise ModuleNotFoundError(
            "reading LeRobot datasets needs pyarrow: pip install 'rsp-zoo[lerobot]'", name="pyarrow"
        ) from None
    return pyarrow


@dataclass(frozen=True)
class Info:
    """What :func:`read_info` keeps of ``meta/info.json``, checked."""

    version: str
    family: str  # "v3.0" or "v2" (v2.0 and v2.1 share the layout)
    fps: float
    cameras: tuple[str, ...]
    video_path: str
    chunks_size: int


# ----------------------------------------------------------------------------------------------- paths


def inside(root: Path, relative: str | Path, what: str) -> Path:
    """``root / relative`` resolved (links followed); DatasetError when it leads out of ``root`` (resolved)."""
    path = (root / relative).resolve()
    if not path.is_relative_to(root):
        raise DatasetError(
            f"the LeRobot dataset {root}: {what} {Path(relative).as_posix()!r} leads out of the dataset root "
            f"(to {path}); only files inside it are read"
        )
    return path


def parquet_files(root: Path, folder: str) -> list[Path]:
    """The ``*.parquet`` files under ``root / folder``, sorted, each checked to lie inside ``root``."""
    if not (root / folder).exists():
        return []
    inside(root, folder, "the folder")
    files = sorted((root / folder).rglob("*.parquet"))
    for path in files:
        inside(root, path.relative_to(root), "the file")
    return files


def read_parquet(path: Path, required: Sequence[str], optional: Sequence[str] = ()) -> Any:
    """The ``required`` columns of a parquet file, with those of ``optional`` it has; DatasetError naming it."""
    pa = _pyarrow()
    pq = pa.parquet
    try:
        names = pq.read_schema(path).names
        missing = [c for c in required if c not in names]
        if not missing:
            return pq.read_table(path, columns=[*required, *(c for c in optional if c in names)])
    except (OSError, pa.ArrowException) as err:
        raise DatasetError(f"{path}: cannot read it as parquet: {err}") from None
    raise DatasetError(f"{path}: lacks the columns {missing}")


# ----------------------------------------------------------------------------------------------- fields


def _show(value: Any) -> str:
    return "null" if value is None else repr(value)


def _kind(value: Any) -> str:
    kinds = {type(None): "null", bool: "boolean", int: "number", float: "number", str: "string", list: "list"}
    return kinds.get(type(value), type(value).__name__)


def _get(record: Mapping[str, Any], key: str, where: str) -> Any:
    if key not in record:
        raise DatasetError(f"{where}: has no {key}")
    return record[key]


def json_object(value: Any, where: str) -> dict[str, Any]:
    """``value`` when it is a JSON object; DatasetError naming ``where`` otherwise."""
    if not isinstance(value, dict):
        raise DatasetError(f"{where}: must hold a JSON object, not a {_kind(value)}")
    return value


def integer(record: Mapping[str, Any], key: str, where: str, minimum: int = 0) -> int:
    """``record[key]``, an integer >= ``minimum``; DatasetError naming ``where`` and ``key`` otherwise."""
    value = _get(record, key, where)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise DatasetError(f"{where}: {key} must be an integer >= {minimum}, not {_show(value)}")
    return int(value)


def number(record: Mapping[str, Any], key: str, where: str, positive: bool = False) -> float:
    """``record[key]``, a finite number >= 0 (> 0 when ``positive``); DatasetError otherwise."""
    value = _get(record, key, where)
    real = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if not real or value < 0 or (positive and value == 0):
        raise DatasetError(f"{where}: {key} must be a number {'> 0' if positive else '>= 0'}, not {_show(value)}")
    return float(value)


# ----------------------------------------------------------------------------------------------- info.json


def read_info(root: Path) -> Info:
    """``root/meta/info.json``, checked: a supported version, fps, the video features, ``video_path``."""
    where = str(root / INFO)
    try:
        info = json.loads(inside(root, INFO, "the file").read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DatasetError(f"{where}: cannot read it as JSON: {err}") from None
    json_object(info, where)
    version = str(_get(info, "codebase_version", where))
    if version not in VERSIONS:
        raise DatasetError(
            f"{where}: LeRobot format {version} is not supported (only {', '.join(VERSIONS)}): convert it "
            "with LeRobot's own converter (python -m lerobot.scripts.convert_dataset_v21_to_v30)"
        )
    family = "v3.0" if version == "v3.0" else "v2"
    fps = number(info, "fps", where, positive=True)
    features = _get(info, "features", where)
    if not isinstance(features, dict):
        raise DatasetError(
            f"{where}: features must be an object of feature key -> {{dtype, shape}}, not a {_kind(features)}"
        )
    for key, feature in features.items():
        if not isinstance(feature, dict):
            raise DatasetError(f"{where}: feature {key!r} must be an object with a dtype, not a {_kind(feature)}")
    cameras = tuple(key for key, feature in features.items() if feature.get("dtype") == "video")
    if not cameras:
        images = [key for key, feature in features.items() if feature.get("dtype") == "image"]
        stored = f": its cameras {images} are stored as images in parquet, which is not read" if images else ""
        raise DatasetError(f"the LeRobot dataset {root} has no video camera{stored}")
    for camera in cameras:
        if not camera or camera in (".", "..") or any(c in camera for c in "/\\\0"):
            raise DatasetError(f"{where}: the video feature key {camera!r} must be one plain name (no '/', no '..')")
    template = _get(info, "video_path", where)
    check_template(template, family, where)
    chunks = integer(info, "chunks_size", where, 1) if family == "v2" and "chunks_size" in info else DEFAULT_CHUNKS_SIZE
    return Info(version, family, fps, cameras, template, chunks)


def check_template(template: Any, family: str, where: str) -> None:
    """Whether ``template`` uses only LeRobot's fields of ``family``, as plain names with an integer width."""
    fields, required = TEMPLATE_FIELDS[family], REQUIRED_FIELDS[family]
    if not isinstance(template, str):
        raise DatasetError(f"{where}: video_path must be a string, not {_show(template)}")
    allowed = (
        f"a LeRobot {family} video_path has only the fields {', '.join(fields)}, as plain names like {{file_index:03d}}"
    )
    try:
        parsed = [(name, spec, conv) for _, name, spec, conv in string.Formatter().parse(template) if name is not None]
    except ValueError as err:  # an unmatched brace
        raise DatasetError(f"{where}: video_path {template!r} is not a template: {err}") from None
    for name, spec, conversion in parsed:
        if name not in fields:
            raise DatasetError(f"{where}: video_path {template!r} uses the field {{{name}}}: {allowed}")
        if conversion is not None or (spec and (name == "video_key" or not _WIDTH.fullmatch(spec))):
            shown = f"{name}{'!' + conversion if conversion else ''}{':' + spec if spec else ''}"
            raise DatasetError(f"{where}: video_path {template!r} formats {{{shown}}}: {allowed}")
    missing = [name for name in required if name not in {p[0] for p in parsed}]
    if missing:
        raise DatasetError(f"{where}: video_path {template!r} lacks {missing}: each camera and file needs its own path")


def video_file(info: Info, **values: int | str) -> str:
    """``video_path`` expanded (:func:`check_template` passed it): the video's path relative to the root."""
    return info.video_path.format(**values)


# ----------------------------------------------------------------------------------------------- episodes


def check_episodes(clips: Mapping[str, Sequence[Clip]], where: Mapping[int, str]) -> None:
    """Episodes unique, and following each other without overlap in each video file and in the global index.

    ``clips``: each camera's clips in episode order; ``where``: the metadata file of each episode.
    """
    first = next(iter(clips.values()))
    seen: set[int] = set()
    for clip in first:
        if clip.episode_index in seen:
            raise DatasetError(f"{where[clip.episode_index]}: episode {clip.episode_index} is listed twice")
        seen.add(clip.episode_index)
    _check_ranges(first, where, lambda c: (None, c.from_index), "dataset_from_index", "rows of the data table")
    for camera_clips in clips.values():
        _check_ranges(camera_clips, where, lambda c: (c.video, c.start_frame), "frame", "frames of the video")


def _check_ranges(
    clips: Sequence[Clip], where: Mapping[int, str], key: Callable[[Clip], tuple[Any, int]], field: str, what: str
) -> None:
    """In episode order, each clip's range ``key(clip) = (group, start)`` begins at or after the previous one's end."""
    last: dict[Any, Clip] = {}
    for clip in clips:
        group, start = key(clip)
        previous = last.get(group)
        if previous is not None and start < key(previous)[1] + previous.length:
            begin = key(previous)[1]
            of = f" of {clip.camera} in {group}" if group else ""
            raise DatasetError(
                f"{where[clip.episode_index]}: episode {clip.episode_index}{of} starts at {field} {start}, before "
                f"the end of episode {previous.episode_index} ({field} {begin} .. {begin + previous.length - 1}): "
                f"the {what} of the episodes must follow each other in episode order without overlapping"
            )
        last[group] = clip


# ----------------------------------------------------------------------------------------------- the data table


def read_frame_table(
    root: Path, lengths: Mapping[int, int], episodes: str, starts: Mapping[int, int] | None = None
) -> dict[str, np.ndarray]:
    """``index``, ``episode_index``, ``frame_index`` of every row of ``data/**.parquet``, by ``index``, checked.

    ``lengths``: each episode's length in the episodes metadata (``episodes`` names it in messages);
    ``starts``: each episode's ``dataset_from_index`` where the metadata records it (v3.0).
    """
    pa = _pyarrow()
    files = parquet_files(root, "data")
    if not files:
        raise DatasetError(f"the LeRobot dataset {root} has no data/**.parquet files")
    parts: dict[str, list[np.ndarray]] = {c: [] for c in (*INDEX_COLUMNS, "file", "row")}
    for file, path in enumerate(files):
        table = read_parquet(path, INDEX_COLUMNS)
        for name in INDEX_COLUMNS:
            column = table.column(name)
            if not pa.types.is_integer(column.type):
                raise DatasetError(f"{path}: the column {name} must hold integers, not {column.type}")
            if column.null_count:  # to_numpy would make it -2**63
                row = int(np.flatnonzero(column.is_null().to_numpy(zero_copy_only=False))[0])
                raise DatasetError(f"{path}: row {row}: {name} is null")
            parts[name].append(column.to_numpy().astype(np.int64))
        parts["file"].append(np.full(table.num_rows, file))
        parts["row"].append(np.arange(table.num_rows))
    columns = {name: np.concatenate(values) for name, values in parts.items()}
    order = np.argsort(columns["index"], kind="stable")
    columns = {name: values[order] for name, values in columns.items()}
    _check_rows(columns, files, lengths, episodes, starts)
    return {name: columns[name] for name in INDEX_COLUMNS}


def _check_rows(
    table: dict[str, np.ndarray],
    files: Sequence[Path],
    lengths: Mapping[int, int],
    episodes: str,
    starts: Mapping[int, int] | None,
) -> None:
    """Each row of a listed episode, inside it, once; ``index`` unique, >= 0 (v3.0: from + frame); no frame missing."""
    index, episode, frame = table["index"], table["episode_index"], table["frame_index"]

    def at(i: int) -> str:
        return f"{files[table['file'][i]]}: row {table['row'][i]} (index {index[i]}, episode {episode[i]})"

    ids = np.array(sorted(lengths), dtype=np.int64)
    expected = np.array([lengths[e] for e in ids.tolist()], dtype=np.int64)
    known = np.isin(episode, ids)
    if not known.all():
        i = int(np.argmin(known))
        raise DatasetError(f"{at(i)}: {episodes} does not list episode {episode[i]}")
    position = np.searchsorted(ids, episode)
    length = expected[position]
    outside = (frame < 0) | (frame >= length)
    if outside.any():
        i = int(np.argmax(outside))
        raise DatasetError(
            f"{at(i)}: frame_index {frame[i]} is outside the episode's frames 0 .. {length[i] - 1} "
            f"(length {length[i]} in {episodes})"
        )
    if len(index) and index[0] < 0:
        raise DatasetError(f"{at(0)}: index must be >= 0, not {index[0]}")
    by_frame = np.lexsort((frame, episode))
    same_frame = (np.diff(episode[by_frame]) == 0) & (np.diff(frame[by_frame]) == 0)
    same_index = index[1:] == index[:-1]  # the table is sorted by index
    for name, order, same in (
        ("index", np.arange(len(index)), same_index),
        ("episode_index and frame_index", by_frame, same_frame),
    ):
        if same.any():
            i = int(np.argmax(same))
            raise DatasetError(f"{at(order[i + 1])}: has the {name} of {at(order[i])}: each frame has one row")
    if starts is not None:
        first = np.array([starts[e] for e in ids.tolist()], dtype=np.int64)[position]
        wrong = index != first + frame
        if wrong.any():
            i = int(np.argmax(wrong))
            raise DatasetError(
                f"{at(i)}: index {index[i]} is not dataset_from_index + frame_index ({first[i]} + {frame[i]}, "
                f"dataset_from_index in {episodes})"
            )
    counts = np.bincount(position, minlength=len(ids))
    if (counts != expected).any():
        i = int(np.argmax(counts != expected))
        raise DatasetError(
            f"{episodes}: episode {ids[i]} has length {expected[i]}, but the data table has {counts[i]} rows of it"
        )
