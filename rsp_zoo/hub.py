"""The one place weight files are resolved and verified.

Sources, in the order they are tried:

1. a file shipped inside the package (``source.package_file``), which needs no network;
2. the zoo cache, ``cache_dir()/weights/NAME/SHA256.safetensors``: files written by
   :func:`store_weights` (the release importer, ``rsp-zoo import``). Files are content-addressed,
   so a file's name is its own checksum;
3. the Hugging Face Hub (``source.hf_hub``: repo, filename and a pinned revision), through
   ``huggingface_hub`` and its own cache (``$HF_HUB_CACHE``, ``$HF_HOME/hub``); ``HF_HUB_OFFLINE``
   is honoured.

Every file is checked against its sha256 (and size) before it is used; a file with the wrong hash
is deleted and refused. Writes go to a temporary name in the target folder and are renamed into
place, so an interrupted write never leaves a file under its final name, and concurrent
processes end with one good copy.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from .errors import CheckpointError, ChecksumError, WeightsUnavailableError
from .fileio import atomic_write
from .registry import model_info, resolve_name

HOME_ENV = "RSP_ZOO_HOME"
HF_PREFIX = "hf-hub:"
_SHA256_RE = re.compile(r"[0-9a-f]{64}")
_CHUNK = 1 << 20
# (real path, size, mtime_ns, inode) -> sha256, so one process hashes a file once.
_VERIFIED: dict[tuple[str, int, int, int], str] = {}


def cache_dir() -> Path:
    """The zoo's cache folder: ``$RSP_ZOO_HOME``, else ``$XDG_CACHE_HOME/rsp_zoo`` (``~/.cache/rsp_zoo``)."""
    override = os.environ.get(HOME_ENV)
    if override:
        return Path(override).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "rsp_zoo"


def sha256_file(path: str | Path, *, use_memo: bool = True) -> str:
    """Hex sha256 of a file; remembered per (path, size, mtime) within the process unless ``use_memo=False``."""
    stat = os.stat(path)
    key = (os.path.realpath(path), stat.st_size, stat.st_mtime_ns, stat.st_ino)
    if use_memo and key in _VERIFIED:
        return _VERIFIED[key]
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(_CHUNK):
            digest.update(chunk)
    _VERIFIED[key] = digest.hexdigest()
    return _VERIFIED[key]


def _check(path: Path, sha256: str, size: int | None, *, what: str, fix: str, delete: bool) -> Path:
    """Return ``path`` if it has the expected sha256/size; otherwise delete it (when asked) and raise."""
    actual_size = path.stat().st_size
    actual = sha256_file(path) if size is None or actual_size == size else None
    if actual == sha256:
        return path
    found = f"sha256 {actual}" if actual else f"{actual_size} bytes"
    expected = f"sha256 {sha256}" if actual else f"{size} bytes"
    if delete:
        _remove(path)
    kept = "It was deleted. " if delete else ""
    raise ChecksumError(f"{what} {path} has {found}, expected {expected}. {kept}{fix}")


def _remove(path: Path) -> None:
    # A Hub snapshot entry is a symlink to a blob: remove both, or the bad blob would be linked again.
    target = Path(os.path.realpath(path))
    for p in {path, target}:
        try:
            p.unlink()
        except FileNotFoundError:
            pass


# ----------------------------------------------------------------------------------------------
# Hugging Face Hub plumbing. huggingface_hub reads its environment at import time, so the
# endpoint, cache and offline flag are read here at call time and passed explicitly.


def hf_offline() -> bool:
    """Whether Hub access is switched off (``HF_HUB_OFFLINE`` / ``TRANSFORMERS_OFFLINE``, read now)."""
    from huggingface_hub import constants

    flags = (os.environ.get("HF_HUB_OFFLINE"), os.environ.get("TRANSFORMERS_OFFLINE"))
    return constants.HF_HUB_OFFLINE or any(f is not None and f.upper() in {"1", "ON", "YES", "TRUE"} for f in flags)


def hf_cache_dir() -> str:
    """The Hub cache ``huggingface_hub`` would use with the current environment."""
    if os.environ.get("HF_HUB_CACHE"):
        return os.environ["HF_HUB_CACHE"]
    if os.environ.get("HF_HOME"):
        return os.path.join(os.environ["HF_HOME"], "hub")
    from huggingface_hub import constants

    return constants.HF_HUB_CACHE


def _hf_download(repo_id: str, filename: str, revision: str, *, local_only: bool, progress: bool) -> Path | None:
    """``hf_hub_download`` with the call-time environment; None when ``local_only`` and not cached."""
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    from .version import __version__

    try:
        path = hf_hub_download(
            repo_id,
            filename,
            revision=revision,
            cache_dir=hf_cache_dir(),
            endpoint=os.environ.get("HF_ENDPOINT") or None,
            local_files_only=local_only,
            library_name="rsp-zoo",
            library_version=__version__,
            tqdm_class=None if progress else _QuietTqdm,
        )
    except LocalEntryNotFoundError:
        if local_only:
            return None
        raise
    return Path(path)


def _quiet_tqdm_class() -> type:
    from tqdm.auto import tqdm

    class QuietTqdm(tqdm):  # type: ignore[misc, valid-type]
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            kwargs["disable"] = True
            super().__init__(*args, **kwargs)

    return QuietTqdm


_QuietTqdm = _quiet_tqdm_class()


# ----------------------------------------------------------------------------------------------
# Resolution of registry entries.


def _package_file(entry: dict[str, Any]) -> Path | None:
    rel = entry["source"]["package_file"]
    if rel is None:
        return None
    return Path(str(resources.files("rsp_zoo").joinpath(rel)))


def _zoo_candidates(entry: dict[str, Any]) -> list[Path]:
    folder = cache_dir() / "weights" / entry["name"]
    if entry["sha256"]:
        return [folder / f"{entry['sha256']}.safetensors"]
    files = [p for p in folder.glob("*.safetensors") if _SHA256_RE.fullmatch(p.stem)]
    return sorted(files, key=lambda p: p.stat().st_mtime_ns, reverse=True)


def cached_path(name: str) -> Path | None:
    """A verified local copy of a model's weights, or None when there is none (no network is used).

    Raises:
        ChecksumError: a local copy exists but has the wrong hash (a cached one is deleted first).
    """
    return _cached(model_info(name))


def _cached(entry: dict[str, Any]) -> Path | None:
    name, sha, size = entry["name"], entry["sha256"], entry["size_bytes"]
    shipped = _package_file(entry)
    if shipped is not None and shipped.is_file():
        return _check(shipped, sha, size, what=f"the file shipped for {name}", fix="Reinstall rsp-zoo.", delete=False)
    for path in _zoo_candidates(entry):
        if path.is_file():
            fix = f"Import or download {name} again ({how_to_get(entry)})."
            return _check(path, sha or path.stem, size, what=f"cached weights of {name}", fix=fix, delete=True)
    hub = entry["source"]["hf_hub"]
    if hub is not None:
        path = _hf_download(hub["repo_id"], hub["filename"], hub["revision"], local_only=True, progress=False)
        if path is not None:
            fix = f"Run `rsp-zoo download {name}` to fetch it again."
            return _check(path, sha, size, what=f"Hub-cached weights of {name}", fix=fix, delete=True)
    return None


def how_to_get(entry: dict[str, Any]) -> str:
    """What a user can do to get a model's weights (for error messages), from its manifest entry."""
    name, source = entry["name"], entry["source"]
    ways = []
    shipped = _package_file(entry)
    if shipped is not None and not shipped.is_file():
        ways.append(f"the file shipped with the package ({shipped}) is missing: reinstall rsp-zoo")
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
        WeightsUnavailableError: not cached and it cannot be fetched (offline, or no hosted copy);
            the message says what to do.
        ChecksumError: the only copy has the wrong sha256 (it is deleted).
    """
    path = _cached(entry)
    if path is not None:
        return path
    name, hub = entry["name"], entry["source"]["hf_hub"]
    if hub is None:
        raise WeightsUnavailableError(f"no weights of {name} are available here: {how_to_get(entry)}.")
    if hf_offline():
        raise WeightsUnavailableError(
            f"{name} is not cached and HF_HUB_OFFLINE is set, so it cannot be downloaded: unset HF_HUB_OFFLINE, "
            f"or {how_to_get(entry)} (the Hub cache is {hf_cache_dir()})."
        )
    try:
        path = _hf_download(hub["repo_id"], hub["filename"], hub["revision"], local_only=False, progress=progress)
    except Exception as err:  # the network library's many failure types all mean "not fetched"
        raise WeightsUnavailableError(
            f"downloading {name} from {hub['repo_id']}@{hub['revision']} failed ({type(err).__name__}: {err}); "
            "nothing was kept under the final name, run the command again to retry."
        ) from err
    assert path is not None
    fix = "The download was corrupted or the Hub copy changed; run `rsp-zoo download` again or report it."
    return _check(
        path, entry["sha256"], entry["size_bytes"], what=f"downloaded weights of {name}", fix=fix, delete=True
    )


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


def _require_safetensors(path: Path, *, shown_as: Path) -> None:
    """Delete ``path`` and raise CheckpointError unless it is a readable safetensors file."""
    from safetensors import safe_open

    try:
        with safe_open(path, "pt") as handle:
            handle.keys()
    except Exception as err:  # safetensors raises its own error types for a bad header
        path.unlink(missing_ok=True)
        raise CheckpointError(f"{shown_as} is not a readable safetensors file ({err})") from err


def store_weights(
    name: str,
    weights: Mapping[str, torch.Tensor] | str | Path,
    *,
    metadata: Mapping[str, str] | None = None,
    provenance: Mapping[str, Any] | None = None,
) -> tuple[Path, str, int]:
    """Write a model's encoder weights into the zoo cache as safetensors, atomically.

    Args:
        name: registry name (or alias) the weights belong to.
        weights: a timm-keyed state dict, or an existing ``.safetensors`` file to copy.
        metadata: safetensors header metadata (only with a state dict).
        provenance: where the weights came from, written beside the file as JSON for humans.

    Returns:
        (path, sha256, size in bytes) of the stored file. When the manifest records a sha256 for
        the model, the stored file must have it.

    Raises:
        ChecksumError: the weights are not the ones the manifest records (nothing is kept).
    """
    entry = model_info(name)
    folder = cache_dir() / "weights" / entry["name"]
    if isinstance(weights, Mapping):
        blob = safetensors_bytes(weights, metadata)
        sha, size = hashlib.sha256(blob).hexdigest(), len(blob)
        path = atomic_write(folder / f"{sha}.safetensors", blob)
    else:
        digest = hashlib.sha256()

        def copy(handle: Any) -> None:
            with open(weights, "rb") as src:
                while chunk := src.read(_CHUNK):
                    digest.update(chunk)
                    handle.write(chunk)

        tmp = atomic_write(folder / f".incoming-{os.getpid()}-{time.monotonic_ns()}", copy)
        _require_safetensors(tmp, shown_as=Path(weights))
        sha, size = digest.hexdigest(), tmp.stat().st_size
        path = folder / f"{sha}.safetensors"
        os.replace(tmp, path)
    if entry["sha256"] and sha != entry["sha256"]:
        path.unlink(missing_ok=True)
        raise ChecksumError(
            f"the weights given for {entry['name']} have sha256 {sha}, but the manifest records {entry['sha256']}: "
            f"they are not the published weights ({how_to_get(entry)}). Nothing was kept."
        )
    record = {"name": entry["name"], "sha256": sha, "size_bytes": size, **(provenance or {})}
    atomic_write(folder / f"{sha}.json", json.dumps(record, indent=2))
    for old in folder.glob("*.safetensors"):  # one good copy per model
        if old != path:
            old.unlink(missing_ok=True)
            old.with_suffix(".json").unlink(missing_ok=True)
    return path, sha, size


# ----------------------------------------------------------------------------------------------
# hf-hub:ORG/REPO names.


def parse_hf_name(spec: str) -> tuple[str, str | None]:
    """``hf-hub:ORG/REPO[@REVISION]`` -> (repo id, revision or None)."""
    body = spec[len(HF_PREFIX) :] if spec.startswith(HF_PREFIX) else spec
    repo_id, _, revision = body.partition("@")
    if repo_id.count("/") != 1 or not all(repo_id.split("/")):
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
    offline = hf_offline()
    try:
        config_path = _hf_download(repo_id, "config.json", revision, local_only=offline, progress=progress)
        weights = _hf_download(repo_id, "model.safetensors", revision, local_only=offline, progress=progress)
    except Exception as err:  # the network library's many failure types all mean "not fetched"
        raise WeightsUnavailableError(f"could not fetch {spec} ({type(err).__name__}: {err})") from err
    if config_path is None or weights is None:
        raise WeightsUnavailableError(
            f"{spec} is not in the Hub cache ({hf_cache_dir()}) and HF_HUB_OFFLINE is set: unset it to download."
        )
    blob_sha = Path(os.path.realpath(weights)).name
    if not _SHA256_RE.fullmatch(blob_sha):
        raise ChecksumError(f"the Hub gave no sha256 for {spec}'s model.safetensors, so it cannot be verified")
    _check(weights, blob_sha, None, what=f"{spec} weights", fix="Load it again to re-download.", delete=True)
    return weights, json.loads(config_path.read_text())
