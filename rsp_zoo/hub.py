"""The one place weight files are resolved, verified and written into the cache.

Sources, in the order they are tried:

1. a file shipped inside the package (``source.package_file``), or a user model's own file
   (``source.local_file``, see ``registry.add_user_model``), which need no network;
2. the zoo cache, ``cache_dir()/weights/NAME/SHA256.safetensors``: files written by
   :func:`store_weights` (the release importer, ``rsp-zoo import``). Files are content-addressed,
   so a file's name is its own checksum;
3. the Hugging Face Hub (``source.hf_hub``: repo, filename and a pinned revision), through
   ``huggingface_hub`` and its own cache (``$HF_HUB_CACHE``, ``$HF_HOME/hub``); ``HF_HUB_OFFLINE``
   is honoured.

Every file is checked against its sha256 (and size) before it is used. A cached file with the wrong
hash is deleted (with its import record) and refused when weights are resolved; looking at the cache
(``cached_path``: ``rsp-zoo list``/``info``/``verify``) never deletes, and a deletion never follows a
link out of the cache. Writes go to a temporary name in the target folder and are renamed into
place under a per-model lock, so an interrupted write never leaves a file under its final name, and
of concurrent imports the last writer's file stays, with its record. Only ``resolve_weights`` uses
the network; Hub failures are told apart (not found, rate limited, server error) and retried briefly.
"""

from __future__ import annotations

import json
import os
import re
import time
from collections.abc import Mapping
from contextlib import AbstractContextManager
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import CheckpointError, ChecksumError, WeightsUnavailableError
from .fileio import atomic_write, locked, sha256_file
from .hfhub import downloads_off, hf_cache_dir, hf_cached, hf_download
from .registry import HOME_ENV, cache_dir, check_name, inside_cache, model_info, resolve_name

if TYPE_CHECKING:  # torch, timm and safetensors are imported where weights are read or written
    import torch

__all__ = ["HOME_ENV", "cache_dir", "cached_path", "download", "import_release", "resolve_weights", "store_weights"]

HF_PREFIX = "hf-hub:"

_SHA256_RE = re.compile(r"[0-9a-f]{64}")
_CHUNK = 1 << 20


def _check(path: Path, sha256: str, size: int | None, *, what: str, fix: str, root: Path | None) -> Path:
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


# ----------------------------------------------------------------------------------------------
# Resolution of registry entries.


def _package_file(entry: dict[str, Any]) -> Path | None:
    rel = entry["source"]["package_file"]
    if rel is None:
        return None
    return Path(str(resources.files("rsp_zoo").joinpath(rel)))


def _zoo_folder(entry: dict[str, Any]) -> Path:
    """The model's cache folder; CachePathError when it (or ``weights/``) is a link out of the cache."""
    return inside_cache(cache_dir() / "weights" / check_name(entry["name"]))


def _zoo_candidates(entry: dict[str, Any]) -> list[Path]:
    folder = _zoo_folder(entry)
    if entry["sha256"]:
        return [folder / f"{entry['sha256']}.safetensors"]
    files = [p for p in folder.glob("*.safetensors") if _SHA256_RE.fullmatch(p.stem)]
    return sorted(files, key=lambda p: p.lstat().st_mtime_ns, reverse=True)


def cached_path(name: str) -> Path | None:
    """A verified local copy of a model's weights, or None when there is none. No network, no deletion.

    Raises:
        ChecksumError: a local copy exists but has the wrong hash (it is left in place; loading removes it).
    """
    return _cached(model_info(name), repair=False)


def import_record(path: Path) -> dict[str, Any] | None:
    """The JSON record ``store_weights`` wrote beside a cached file; None if there is none or it is unreadable."""
    try:
        record = json.loads(path.with_suffix(".json").read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) else None


def _cached(entry: dict[str, Any], *, repair: bool) -> Path | None:
    """The first verified local copy; with ``repair`` a bad cached copy is deleted, else only reported."""
    name, sha, size, source = entry["name"], entry["sha256"], entry["size_bytes"], entry["source"]
    shipped = _package_file(entry)
    if shipped is not None and shipped.is_file():
        return _check(shipped, sha, size, what=f"the file shipped for {name}", fix="Reinstall rsp-zoo.", root=None)
    local = source.get("local_file")
    if local and Path(local).is_file():
        fix = f"Export {name} again, or remove it from {cache_dir() / 'user_manifest.json'}."
        return _check(Path(local), sha, size, what=f"the file registered for {name}", fix=fix, root=None)
    for path in _zoo_candidates(entry):
        if path.is_file():
            fix = f"Import or download {name} again ({how_to_get(entry)})."
            root = cache_dir() if repair else None
            return _check(path, sha or path.stem, size, what=f"cached weights of {name}", fix=fix, root=root)
    hub = source["hf_hub"]
    if hub is not None:
        path = hf_cached(hub["repo_id"], hub["filename"], hub["revision"])
        if path is not None:
            fix = f"Run `rsp-zoo download {name}` to fetch it again."
            root = Path(hf_cache_dir()) if repair else None
            return _check(path, sha, size, what=f"Hub-cached weights of {name}", fix=fix, root=root)
    return None


def how_to_get(entry: dict[str, Any]) -> str:
    """What a user can do to get a model's weights (for error messages), from its manifest entry."""
    name, source = entry["name"], entry["source"]
    ways = []
    shipped = _package_file(entry)
    if shipped is not None and not shipped.is_file():
        ways.append(f"the file shipped with the package ({shipped}) is missing: reinstall rsp-zoo")
    if source.get("local_file"):
        ways.append(f"its file {source['local_file']} is missing: export it again")
    if source["hf_hub"] is not None:
        ways.append(f"`rsp-zoo download {name}` on a machine with network access")
    if source["release_url"]:
        ways.append(
            f"download the authors' release file from {source['release_url']} and run `rsp-zoo import {name} FILE`"
        )
    if not ways:
        # Callers end the sentence themselves.
        return (source["release_note"] or f"no hosted copy of {name} exists yet").rstrip(".")
    return "; or ".join(ways)


def resolve_weights(entry: dict[str, Any], *, progress: bool = True) -> Path:
    """A verified local weights file for a registry entry (``model_info(name)``), downloading if needed.

    Raises:
        WeightsUnavailableError: not cached and it cannot be fetched (offline, not found, rate
            limited, server error, no hosted copy); the message says which, and what to do.
        ChecksumError: the only copy has the wrong sha256 (it is deleted).
    """
    path = _cached(entry, repair=True)
    if path is not None:
        return path
    name, hub = entry["name"], entry["source"]["hf_hub"]
    if hub is None and entry["source"]["release_url"]:
        from .release_download import fetch_release  # the authors' file from its link, then import_release

        return fetch_release(
            entry, importer=import_release, cached=lambda: _cached(entry, repair=True), progress=progress
        )
    if hub is None:
        raise WeightsUnavailableError(f"no weights of {name} are available here: {how_to_get(entry)}.")
    if downloads_off():
        raise WeightsUnavailableError(
            f"{name} is not cached and downloads are off (RSP_ZOO_OFFLINE or HF_HUB_OFFLINE is set), so it cannot "
            f"be downloaded: unset it, or {how_to_get(entry)} (the Hub cache is {hf_cache_dir()})."
        )
    path = hf_download(hub["repo_id"], hub["filename"], hub["revision"], progress=progress)
    fix = "The download was corrupted or the Hub copy changed; run `rsp-zoo download` again or report it."
    what = f"downloaded weights of {name}"
    return _check(path, entry["sha256"], entry["size_bytes"], what=what, fix=fix, root=Path(hf_cache_dir()))


def download(name: str, *, progress: bool = True) -> Path:
    """Fetch (if needed) and verify a model's weights; returns the local file. See :func:`resolve_weights`."""
    return resolve_weights(model_info(name), progress=progress)


# ----------------------------------------------------------------------------------------------
# Writing into the zoo cache.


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


def _locked(folder: Path) -> AbstractContextManager[None]:
    """Hold the model folder's lock: renames into the folder and its clean-up happen one process at a time."""
    return locked(folder / ".lock")


def _incoming(folder: Path, weights: Mapping[str, torch.Tensor] | Path, metadata: Mapping[str, str] | None) -> Path:
    """Write the weights under a private temporary name in ``folder``, checked (readable, finite)."""
    from . import convert

    tmp = folder / f".incoming-{os.getpid()}-{time.monotonic_ns()}.partial"
    if isinstance(weights, Mapping):
        convert.check_finite(weights, "the weights given")
        return atomic_write(tmp, safetensors_bytes(weights, metadata))
    convert.read_safetensors(weights)  # one-line refusal of a broken or non-finite file, before copying

    def copy(handle: Any) -> None:
        with open(weights, "rb") as src:
            while chunk := src.read(_CHUNK):
                handle.write(chunk)

    return atomic_write(tmp, copy)


def store_weights(
    name: str,
    weights: Mapping[str, torch.Tensor] | str | Path,
    *,
    metadata: Mapping[str, str] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> tuple[Path, str, int]:
    """Write a model's encoder weights into the zoo cache as safetensors, atomically.

    Of concurrent calls for one model, each leaves a complete file and the last one's stays (the
    others' files and records are removed as older copies): one good copy per model.

    Args:
        name: registry name (or alias) the weights belong to.
        weights: a timm-keyed state dict, or an existing ``.safetensors`` file to copy.
        metadata: safetensors header metadata (only with a state dict).
        provenance: where the weights came from, written beside the file as JSON (the import record).

    Returns:
        (path, sha256, size in bytes) of the stored file. When the manifest records a sha256 for
        the model, the stored file must have it.

    Raises:
        ChecksumError: the weights are not the ones the manifest records (nothing is kept).
        CheckpointError: a file that is not valid safetensors, or weights holding NaN/Inf.
    """
    entry = model_info(name)
    folder = _zoo_folder(entry)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = _incoming(folder, weights if isinstance(weights, Mapping) else Path(weights), metadata)
    try:
        sha, size = sha256_file(tmp, use_memo=False), tmp.stat().st_size
        if entry["sha256"] and sha != entry["sha256"]:
            raise ChecksumError(
                f"the weights given for {entry['name']} have sha256 {sha}, but the manifest records "
                f"{entry['sha256']}: they are not the published weights ({how_to_get(entry)}). Nothing was kept."
            )
        path = folder / f"{sha}.safetensors"
        record = {"name": entry["name"], "sha256": sha, "size_bytes": size, **(provenance or {})}
        with _locked(folder):
            if path.is_symlink():
                path.unlink()
            os.replace(tmp, path)
            atomic_write(path.with_suffix(".json"), json.dumps(record, indent=2))
            for old in folder.glob("*.safetensors"):  # one good copy per model: older ones go
                if old != path:
                    old.unlink(missing_ok=True)
                    old.with_suffix(".json").unlink(missing_ok=True)
    finally:
        tmp.unlink(missing_ok=True)
    return path, sha, size


def import_release(name: str, file: str | Path) -> Path:
    """Import the authors' release checkpoint (``.pth``) or an encoder ``.safetensors`` of a registry model.

    The encoder is read without running code (``convert``), must hold only finite values and fit the
    model's timm architecture exactly (no missing, extra or mis-shaped key), and is written into the
    cache through :func:`store_weights` with an import record of where it came from.

    Args:
        name: the registry model the file is the release of (e.g. ``vit_s16_k400``).
        file: the downloaded file.

    Returns:
        The safetensors file written into the cache (its name is its sha256).

    Raises:
        CheckpointError: unsafe or malformed file, non-finite weights, or one that does not fit.
        ChecksumError: the manifest records other weights for this model.
    """
    from . import convert

    entry = model_info(name)
    file = convert.require_file(file, "release checkpoint")
    if file.suffix == ".safetensors":
        checkpoint: dict[str, Any] = {"model": convert.read_safetensors(file)}
    else:
        checkpoint = convert.read_release(file)
    encoder = convert.encoder_state_dict(checkpoint["model"])
    named = convert.architecture_from_args(checkpoint.get("args"))
    if named is not None and named != entry["architecture"]:
        raise CheckpointError(
            f"{file} is a {named} checkpoint (args.model), but {entry['name']} is a {entry['architecture']}"
        )
    convert.check_fits(encoder, entry["architecture"], entry["model_kwargs"], str(file))
    # float32, as the model that loads it: equal weights give an equal file whatever the release's dtype.
    encoder = {k: v.float() if v.is_floating_point() else v for k, v in encoder.items()}
    convert.check_finite(encoder, f"{file} (as torch.float32)")  # after the cast: 1e300 in float64 is Inf here
    args = checkpoint.get("args")
    provenance = {
        "imported_from": str(file.resolve()),
        "source_sha256": sha256_file(file),
        "epoch": checkpoint.get("epoch") if isinstance(checkpoint.get("epoch"), (int, float)) else None,
        "args_model": getattr(args, "model", None),
    }
    metadata = {"format": "pt", "architecture": entry["architecture"]}
    return store_weights(entry["name"], encoder, metadata=metadata, provenance=provenance)[0]


# ----------------------------------------------------------------------------------------------
# hf-hub:ORG/REPO names.


# One part of a Hub repo id, as the Hub allows it: letters, digits, '-', '_', '.'; not first or last; no '--' or '..'.
_REPO_PART_RE = re.compile(r"(?!.*(--|\.\.))[A-Za-z0-9](?:[A-Za-z0-9._-]{0,94}[A-Za-z0-9])?")


def is_repo_id(text: str) -> bool:
    """Whether ``text`` is a Hub repo id ``ORG/REPO`` (each part as the Hub allows it: no '..', no leading '.')."""
    parts = text.split("/")
    return len(parts) == 2 and all(_REPO_PART_RE.fullmatch(part) for part in parts)


def parse_hf_name(spec: str) -> tuple[str, str | None]:
    """``hf-hub:ORG/REPO[@REVISION]`` -> (repo id, revision or None)."""
    body = spec[len(HF_PREFIX) :] if spec.startswith(HF_PREFIX) else spec
    repo_id, _, revision = body.partition("@")
    if not is_repo_id(repo_id):
        raise ValueError(f"{spec!r} is not a Hub model name: expected 'hf-hub:ORG/REPO' or 'hf-hub:ORG/REPO@REVISION'")
    return repo_id, revision or None


def registry_name_for_hf(spec: str) -> str | None:
    """The registry name whose hosted copy is ``spec``'s repo (and revision, if given), else None."""
    from .registry import list_models

    repo_id, revision = parse_hf_name(spec)
    for name in list_models():
        hub = model_info(name)["source"]["hf_hub"]
        if hub and hub["repo_id"] == repo_id and revision in (None, hub["revision"]):
            return resolve_name(name)
    return None


def resolve_hf_repo(spec: str, *, progress: bool = True) -> tuple[Path, dict[str, Any]]:
    """Weights and timm ``config.json`` of a Hub repo that is not in the registry.

    The repo follows timm's layout (``config.json`` + ``model.safetensors``). With no manifest
    sha256 to compare with, the file is checked against the sha256 the Hub reports for it (the
    git-lfs object id, which names the blob in the Hub cache).

    Returns:
        (verified weights path, parsed config.json).
    """
    repo_id, revision = parse_hf_name(spec)
    revision = revision or "main"
    if downloads_off():
        config_path = hf_cached(repo_id, "config.json", revision)
        weights = hf_cached(repo_id, "model.safetensors", revision)
        if config_path is None or weights is None:
            raise WeightsUnavailableError(
                f"{spec} is not in the Hub cache ({hf_cache_dir()}) and HF_HUB_OFFLINE is set: unset it to download."
            )
    else:
        try:
            config_path = hf_download(repo_id, "config.json", revision, progress=progress)
            weights = hf_download(repo_id, "model.safetensors", revision, progress=progress)
        except WeightsUnavailableError as err:
            raise WeightsUnavailableError(f"{spec}: {err}") from None
    blob_sha = Path(os.path.realpath(weights)).name
    if not _SHA256_RE.fullmatch(blob_sha):
        raise ChecksumError(f"the Hub gave no sha256 for {spec}'s model.safetensors, so it cannot be verified")
    fix = "Load it again to re-download."
    _check(weights, blob_sha, None, what=f"{spec} weights", fix=fix, root=Path(hf_cache_dir()))
    try:
        config = json.loads(config_path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{spec}: its config.json is not valid JSON ({err})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{spec}: its config.json must be a JSON object")
    return weights, config
