"""The zoo cache's files: checked against their sha256, deleted when bad, written atomically.

Files are content-addressed (``cache_dir()/weights/NAME/SHA256.safetensors``), so a file's name is
its own checksum. A deletion never follows a link out of the cache it belongs to. Writes go to a
temporary name in the target folder, renamed into place by :func:`rsp_zoo.weights.store_weights`
under the folder's lock, so an interrupted write never leaves a file under its final name.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from collections.abc import Mapping
from contextlib import AbstractContextManager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rsp_zoo.data._fileio import atomic_write, locked, sha256_file
from rsp_zoo.errors import ChecksumError
from rsp_zoo.hub._registry import cache_dir, check_name, inside_cache

if TYPE_CHECKING:  # torch and safetensors are imported where weights are read or written
    import torch

SHA256_RE = re.compile(r"[0-9a-f]{64}")
_CHUNK = 1 << 20


def check_file(path: Path, sha256: str, size: int | None, *, what: str, fix: str, root: Path | None) -> Path:
    """Return ``path`` if it has the expected sha256/size; otherwise remove it (when ``root`` is given) and raise.

    ``root`` is the cache folder ``path`` belongs to: a link's target is removed only if it lies inside.
    """
    actual_size = path.stat().st_size
    actual = sha256_file(path) if size is None or actual_size == size else None
    if actual == sha256:
        return path
    found = f"sha256 {actual}" if actual else f"{actual_size} bytes"
    expected = f"sha256 {sha256}" if actual else f"{size} bytes"
    if root is not None:
        _remove(path, root)
    kept = "It was deleted. " if root is not None else ""
    raise ChecksumError(f"{what} {path} has {found}, expected {expected}. {kept}{fix}")


def _remove(path: Path, root: Path) -> None:
    """Delete a bad cache file and its import record; a link is unlinked itself, its target only inside ``root``.

    A Hub snapshot entry is a link to a blob in the same cache: both go, or the bad blob would be linked again.
    """
    target = Path(os.path.realpath(path))
    doomed = [path, path.with_suffix(".json")] if path.suffix == ".safetensors" else [path]
    if path.is_symlink() and target.is_relative_to(os.path.realpath(root)):
        doomed.append(target)
    for p in doomed:
        p.unlink(missing_ok=True)


def zoo_folder(entry: dict[str, Any]) -> Path:
    """The model's cache folder; CachePathError when it (or ``weights/``) is a link out of the cache."""
    return inside_cache(cache_dir() / "weights" / check_name(entry["name"]))


def import_record(path: Path) -> dict[str, Any] | None:
    """The JSON record ``store_weights`` wrote beside a cached file; None if there is none or it is unreadable."""
    try:
        record = json.loads(path.with_suffix(".json").read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def _canonical_header(blob: bytes) -> bytes:
    """The same safetensors file with its JSON header in one canonical form.

    safetensors writes the metadata from a hash map, so with several metadata keys the bytes (and
    the sha256) would change from run to run; sorted keys make equal weights give equal files.
    """
    length = int.from_bytes(blob[:8], "little")
    header = json.dumps(json.loads(blob[8 : 8 + length]), sort_keys=True, separators=(",", ":")).encode()
    header += b" " * (-len(header) % 8)  # keep the tensor data 8-byte aligned, as safetensors does
    return len(header).to_bytes(8, "little") + header + blob[8 + length :]


def safetensors_bytes(tensors: Mapping[str, torch.Tensor], metadata: Mapping[str, str] | None = None) -> bytes:
    """A safetensors file's bytes, header in canonical form: equal weights and metadata give an equal sha256."""
    from safetensors.torch import save

    tensors = {k: v.detach().to("cpu").contiguous() for k, v in sorted(tensors.items())}
    return _canonical_header(save(tensors, metadata=dict(metadata or {"format": "pt"})))


def lock_folder(folder: Path) -> AbstractContextManager[None]:
    """Hold the model folder's lock: renames into the folder and its clean-up happen one process at a time."""
    return locked(folder / ".lock")


def write_incoming(
    folder: Path, weights: Mapping[str, torch.Tensor] | Path, metadata: Mapping[str, str] | None, *, source: str
) -> Path:
    """Write the weights under a private temporary name in ``folder``, checked (readable, finite)."""
    from rsp_zoo.hub import _convert as convert

    tmp = folder / f".incoming-{os.getpid()}-{time.monotonic_ns()}.partial"
    if isinstance(weights, Mapping):
        convert.check_finite(weights, source)
        return atomic_write(tmp, safetensors_bytes(weights, metadata))
    convert.check_finite(convert.read_safetensors(weights), source)  # a one-line refusal, before copying

    def copy(handle: Any) -> None:
        with open(weights, "rb") as src:
            while chunk := src.read(_CHUNK):
                handle.write(chunk)

    return atomic_write(tmp, copy)


# ----------------------------------------------------------------------------------------------
# The authors' release files (fetched by rsp_zoo.weights).


def check_release_file(entry: dict[str, Any], path: Path) -> str:
    """The file's sha256, after checking it against the pinned ``release_sha256``/``release_size_bytes``."""
    sha, size = entry.get("release_sha256"), entry.get("release_size_bytes")
    actual_size = path.stat().st_size
    actual = sha256_file(path, use_memo=False)
    if sha is not None and (actual != sha or actual_size != size):
        path.unlink(missing_ok=True)
        raise ChecksumError(
            f"the release file of {entry['name']} from {entry['source']['release_url']} has sha256 {actual} "
            f"({actual_size} bytes), but the manifest pins {sha} ({size} bytes); it was deleted. "
            "Run the command again, or report it if the authors changed the file."
        )
    return actual


def record_release(entry: dict[str, Any], weights: Path, release_sha: str, release_size: int) -> None:
    """Note where the cached safetensors came from in its JSON record; say how to pin an unpinned release."""
    record_path = weights.with_suffix(".json")
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    url = entry["source"]["release_url"]
    record.update(
        imported_from=url,
        release_url=url,
        release_sha256=release_sha,
        release_size_bytes=release_size,
        release_pinned=entry.get("release_sha256") is not None,
    )
    atomic_write(record_path, json.dumps(record, indent=2))
    if entry.get("release_sha256") is None:
        pins = {
            "release_sha256": release_sha,
            "release_size_bytes": release_size,
            "sha256": record.get("sha256", weights.stem),
            "size_bytes": record.get("size_bytes", weights.stat().st_size),
        }
        print(
            f"rsp-zoo: note: the release of {entry['name']} is not pinned yet. To pin it, put these fields "
            f"in its weights_manifest.json entry: {json.dumps(pins)[1:-1]}",
            file=sys.stderr,
        )


def release_status(entry: dict[str, Any], *, imported: bool) -> dict[str, Any] | None:
    """The release of a model for ``rsp-zoo info``: its link, whether it is pinned, and its state.

    Args:
        entry: the model's manifest entry.
        imported: whether a verified copy of the weights is cached.
    """
    link = entry["source"]["release_url"]
    if not link:
        return None
    partial = cache_dir() / "downloads" / f".{entry['name']}.pth.partial"
    if imported:
        state = "imported"
    elif partial.is_file():
        state = f"partly downloaded ({partial.stat().st_size} bytes; the next load resumes)"
    else:
        state = "not yet fetched"
    return {"url": link, "pinned": entry.get("release_sha256") is not None, "state": state}
