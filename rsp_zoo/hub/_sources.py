"""Where a registry model's weights come from, verified, and how they get into the zoo cache.

``SOURCES`` is the one ordered table: the package's own file, a user model's file, the zoo cache,
the Hugging Face Hub cache, a Hub download (pinned revision; ``HF_HUB_OFFLINE`` is honoured), the
authors' release link. Each source says whether it has the weights, fetches them, verifies them
against the manifest's sha256 (and size) and says what a user can do when it has none. A cached file
with the wrong hash is deleted (with its import record) when weights are resolved; looking at the
cache (``cached_path``: ``rsp-zoo list``/``info``/``verify``) never deletes. Only ``resolve_weights``
uses the network. ``store_weights`` and ``import_release`` write into the cache (``rsp_zoo.hub._cache``):
of concurrent imports the last writer's file stays, with its record.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rsp_zoo.data._fileio import atomic_write, locked, sha256_file
from rsp_zoo.errors import CheckpointError, ChecksumError, WeightsUnavailableError
from rsp_zoo.hub._cache import (
    SHA256_RE,
    check_file,
    check_release_file,
    lock_folder,
    record_release,
    safetensors_bytes,
    write_incoming,
    zoo_folder,
)
from rsp_zoo.hub._hf import OFFLINE_ENV, downloads_off, hf_cache_dir, hf_cached, hf_download
from rsp_zoo.hub._registry import HOME_ENV, cache_dir, inside_cache, model_info
from rsp_zoo.hub._release_download import TransferError, download_url, fetch_file

if TYPE_CHECKING:  # torch, timm and safetensors are imported where weights are read or written
    import torch

__all__ = [
    "HOME_ENV",
    "SOURCES",
    "cache_dir",
    "cached_path",
    "download",
    "how_to_get",
    "import_release",
    "resolve_weights",
    "safetensors_bytes",
    "sha256_file",
    "source_label",
    "store_weights",
]


# ----------------------------------------------------------------------------------------------
# Where a registry model's weights come from: SOURCES, tried top to bottom.


class _Source:
    """One place a registry model's weights can come from.

    ``available`` looks on disk only; ``fetch`` gives the file (a remote source downloads it);
    ``verify`` checks it against the manifest, deleting a bad copy of a cache when ``delete_bad``;
    ``how_to_get`` is what a user can do to get the weights this way, or None; ``label`` names a source the
    entry declares, for ``rsp-zoo list``.
    """

    remote = False  # fetch sends requests: only resolve_weights asks a remote source

    def available(self, entry: dict[str, Any]) -> bool:
        return self._path(entry) is not None

    def fetch(self, entry: dict[str, Any], *, progress: bool) -> Path:
        path = self._path(entry)
        assert path is not None, "fetch a local source only when it is available"
        return path

    def verify(self, entry: dict[str, Any], path: Path, *, delete_bad: bool) -> Path:
        return path

    def how_to_get(self, entry: dict[str, Any]) -> str | None:
        return None

    def label(self, entry: dict[str, Any]) -> str | None:
        """How ``rsp-zoo list`` names this source when the entry declares it (a cache is never declared)."""
        return None

    def _path(self, entry: dict[str, Any]) -> Path | None:
        """A local source's file, if it is there."""
        return None


class _PackageFile(_Source):
    """A file shipped inside the package (``source.package_file``)."""

    def _shipped(self, entry: dict[str, Any]) -> Path | None:
        rel = entry["source"]["package_file"]
        return None if rel is None else Path(str(resources.files("rsp_zoo").joinpath(rel)))

    def _path(self, entry: dict[str, Any]) -> Path | None:
        shipped = self._shipped(entry)
        return shipped if shipped is not None and shipped.is_file() else None

    def verify(self, entry: dict[str, Any], path: Path, *, delete_bad: bool) -> Path:
        what, fix = f"the file shipped for {entry['name']}", "Reinstall rsp-zoo."
        return check_file(path, entry["sha256"], entry["size_bytes"], what=what, fix=fix, root=None)

    def how_to_get(self, entry: dict[str, Any]) -> str | None:
        shipped = self._shipped(entry)
        if shipped is None or shipped.is_file():
            return None
        return f"the file shipped with the package ({shipped}) is missing: reinstall rsp-zoo"

    def label(self, entry: dict[str, Any]) -> str | None:
        return "package" if entry["source"]["package_file"] else None


class _UserFile(_Source):
    """A user model's own file (``source.local_file``, see ``registry.add_user_model``)."""

    def _path(self, entry: dict[str, Any]) -> Path | None:
        local = entry["source"].get("local_file")
        return Path(local) if local and Path(local).is_file() else None

    def verify(self, entry: dict[str, Any], path: Path, *, delete_bad: bool) -> Path:
        what = f"the file registered for {entry['name']}"
        fix = f"Export {entry['name']} again, or remove it from {cache_dir() / 'user_manifest.json'}."
        return check_file(path, entry["sha256"], entry["size_bytes"], what=what, fix=fix, root=None)

    def how_to_get(self, entry: dict[str, Any]) -> str | None:
        local = entry["source"].get("local_file")
        return f"its file {local} is missing: export it again" if local else None

    def label(self, entry: dict[str, Any]) -> str | None:
        return "user file" if entry["source"].get("local_file") else None


class _ZooCache(_Source):
    """``cache_dir()/weights/NAME/SHA256.safetensors``, written by :func:`store_weights`: a file's name is its hash."""

    def _path(self, entry: dict[str, Any]) -> Path | None:
        folder = zoo_folder(entry)
        if entry["sha256"]:
            candidates = [folder / f"{entry['sha256']}.safetensors"]
        else:  # no hash in the manifest (a release not pinned yet): the newest import
            files = [p for p in folder.glob("*.safetensors") if SHA256_RE.fullmatch(p.stem)]
            candidates = sorted(files, key=lambda p: p.lstat().st_mtime_ns, reverse=True)
        return next((p for p in candidates if p.is_file()), None)

    def verify(self, entry: dict[str, Any], path: Path, *, delete_bad: bool) -> Path:
        what = f"cached weights of {entry['name']}"
        fix = f"Import or download {entry['name']} again ({how_to_get(entry)})."
        root = cache_dir() if delete_bad else None
        return check_file(path, entry["sha256"] or path.stem, entry["size_bytes"], what=what, fix=fix, root=root)


class _HubCache(_Source):
    """The Hugging Face Hub cache's copy of ``source.hf_hub`` (repo, filename, pinned revision)."""

    def _path(self, entry: dict[str, Any]) -> Path | None:
        hub = entry["source"]["hf_hub"]
        return None if hub is None else hf_cached(hub["repo_id"], hub["filename"], hub["revision"])

    def verify(self, entry: dict[str, Any], path: Path, *, delete_bad: bool) -> Path:
        what = f"Hub-cached weights of {entry['name']}"
        fix = f"Run `rsp-zoo download {entry['name']}` to fetch it again."
        root = Path(hf_cache_dir()) if delete_bad else None
        return check_file(path, entry["sha256"], entry["size_bytes"], what=what, fix=fix, root=root)


class _HubDownload(_Source):
    """A download of ``source.hf_hub`` into the Hub cache (``HF_HUB_OFFLINE`` is honoured)."""

    remote = True

    def available(self, entry: dict[str, Any]) -> bool:
        return entry["source"]["hf_hub"] is not None

    def fetch(self, entry: dict[str, Any], *, progress: bool) -> Path:
        if downloads_off():
            raise WeightsUnavailableError(
                f"{entry['name']} is not cached and downloads are off ({OFFLINE_ENV} or HF_HUB_OFFLINE is set), so it "
                f"cannot be downloaded: unset it, or {how_to_get(entry)} (the Hub cache is {hf_cache_dir()})."
            )
        hub = entry["source"]["hf_hub"]
        return hf_download(hub["repo_id"], hub["filename"], hub["revision"], progress=progress)

    def verify(self, entry: dict[str, Any], path: Path, *, delete_bad: bool) -> Path:
        what = f"downloaded weights of {entry['name']}"
        fix = "The download was corrupted or the Hub copy changed; run `rsp-zoo download` again or report it."
        return check_file(path, entry["sha256"], entry["size_bytes"], what=what, fix=fix, root=Path(hf_cache_dir()))

    def how_to_get(self, entry: dict[str, Any]) -> str | None:
        if entry["source"]["hf_hub"] is None:
            return None
        return f"`rsp-zoo download {entry['name']}` on a machine with network access"

    def label(self, entry: dict[str, Any]) -> str | None:
        hub = entry["source"]["hf_hub"]
        return f"hf-hub:{hub['repo_id']}@{hub['revision'][:8]}" if hub else None


def _manual_route(entry: dict[str, Any]) -> str:
    return f"download {entry['source']['release_url']} in a browser and run `rsp-zoo import {entry['name']} FILE`"


class _Release(_Source):
    """The authors' release file from ``source.release_url`` (no Hub copy), imported into the zoo cache.

    The file goes to ``cache_dir()/downloads/`` (``release_download`` resumes a cut transfer), is
    checked against ``release_sha256`` / ``release_size_bytes`` when the manifest pins them, and
    :func:`import_release` writes the encoder-only safetensors; the pickle is deleted afterwards.
    One process fetches a model at a time (a file lock); the others use its result.
    """

    remote = True

    def available(self, entry: dict[str, Any]) -> bool:
        return entry["source"]["hf_hub"] is None and bool(entry["source"]["release_url"])

    def fetch(self, entry: dict[str, Any], *, progress: bool) -> Path:
        name, link = entry["name"], entry["source"]["release_url"]
        if downloads_off():
            raise WeightsUnavailableError(
                f"{name} is not cached and downloads are off ({OFFLINE_ENV} or HF_HUB_OFFLINE is set): unset it, "
                f"or {_manual_route(entry)}."
            )
        folder = inside_cache(cache_dir() / "downloads")
        folder.mkdir(parents=True, exist_ok=True)
        with locked(folder / f"{name}.lock"):
            done = _local_copy(entry, delete_bad=True)
            if done is not None:  # another process fetched it while this one waited for the lock
                return done
            try:
                path = fetch_file(download_url(link), folder / f"{name}.pth", progress=progress)
            except TransferError as err:
                raise WeightsUnavailableError(
                    f"could not download the release file of {name} from {link}: {err}. "
                    f"Run the command again, or {_manual_route(entry)}."
                ) from err
            try:
                release_sha, release_size = check_release_file(entry, path), path.stat().st_size
                weights = import_release(name, path)
            finally:
                path.unlink(missing_ok=True)  # only the safetensors is kept (the pickle is large and untrusted)
            record_release(entry, weights, release_sha, release_size)
        return weights

    def how_to_get(self, entry: dict[str, Any]) -> str | None:
        link = entry["source"]["release_url"]
        if not link:
            return None
        return f"download the authors' release file from {link} and run `rsp-zoo import {entry['name']} FILE`"

    def label(self, entry: dict[str, Any]) -> str | None:
        return "release (rsp-zoo import)" if entry["source"]["release_url"] else None


# Read top to bottom: the first available source gives the weights (a bad local copy is an error,
# not a reason to look further). The local ones need no network; store_weights has verified the
# release's import already.
SOURCES: tuple[_Source, ...] = (_PackageFile(), _UserFile(), _ZooCache(), _HubCache(), _HubDownload(), _Release())


def _local_copy(entry: dict[str, Any], *, delete_bad: bool) -> Path | None:
    """The first verified local copy; with ``delete_bad`` a bad cached copy is deleted, else only reported."""
    for source in SOURCES:
        if not source.remote and source.available(entry):
            return source.verify(entry, source.fetch(entry, progress=False), delete_bad=delete_bad)
    return None


def cached_path(name: str) -> Path | None:
    """A verified local copy of a model's weights, or None when there is none. No network, no deletion.

    Raises:
        ChecksumError: a local copy exists but has the wrong hash (it is left in place; loading removes it).
    """
    return _local_copy(model_info(name), delete_bad=False)


def resolve_weights(entry: dict[str, Any], *, progress: bool = True) -> Path:
    """A verified local weights file for a registry entry (``model_info(name)``), downloading if needed.

    Raises:
        WeightsUnavailableError: not cached and it cannot be fetched (offline, not found, rate
            limited, server error, no hosted copy); the message says which, and what to do.
        ChecksumError: the only copy has the wrong sha256 (it is deleted).
    """
    for source in SOURCES:
        if source.available(entry):
            return source.verify(entry, source.fetch(entry, progress=progress), delete_bad=True)
    raise WeightsUnavailableError(f"no weights of {entry['name']} are available here: {how_to_get(entry)}.")


def how_to_get(entry: dict[str, Any]) -> str:
    """What a user can do to get a model's weights (for error messages), from its manifest entry."""
    ways = [way for source in SOURCES if (way := source.how_to_get(entry))]
    if not ways:
        # Callers end the sentence themselves.
        return (entry["source"]["release_note"] or f"no hosted copy of {entry['name']} exists yet").rstrip(".")
    return "; or ".join(ways)


def source_label(entry: dict[str, Any]) -> str:
    """Where a model's weights come from, as ``rsp-zoo list`` shows it: the first source the entry declares."""
    return next((label for source in SOURCES if (label := source.label(entry))), "none yet")


def download(name: str, *, progress: bool = True) -> Path:
    """Fetch (if needed) and verify a model's weights; returns the local file. See :func:`resolve_weights`."""
    return resolve_weights(model_info(name), progress=progress)


# ----------------------------------------------------------------------------------------------
# Writing into the zoo cache.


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
    if isinstance(weights, Mapping):
        return _store(model_info(name), weights, metadata, provenance, source="the weights given")
    return _store(model_info(name), Path(weights), metadata, provenance, source=str(weights))


def _store(
    entry: dict[str, Any],
    weights: Mapping[str, torch.Tensor] | Path,
    metadata: Mapping[str, str] | None,
    provenance: Mapping[str, Any] | None,
    *,
    source: str,
) -> tuple[Path, str, int]:
    """:func:`store_weights`; ``source`` names the weights in a refusal of non-finite values."""
    folder = zoo_folder(entry)
    folder.mkdir(parents=True, exist_ok=True)
    tmp = write_incoming(folder, weights, metadata, source=source)
    try:
        sha, size = sha256_file(tmp, use_memo=False), tmp.stat().st_size
        if entry["sha256"] and sha != entry["sha256"]:
            raise ChecksumError(
                f"the weights given for {entry['name']} have sha256 {sha}, but the manifest records "
                f"{entry['sha256']}: they are not the published weights ({how_to_get(entry)}). Nothing was kept."
            )
        path = folder / f"{sha}.safetensors"
        record = {"name": entry["name"], "sha256": sha, "size_bytes": size, **(provenance or {})}
        with lock_folder(folder):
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
    cache as :func:`store_weights` writes, with an import record of where it came from.

    Args:
        name: the registry model the file is the release of (e.g. ``vit_s16_k400``).
        file: the downloaded file.

    Returns:
        The safetensors file written into the cache (its name is its sha256).

    Raises:
        CheckpointError: unsafe or malformed file, non-finite weights, or one that does not fit.
        ChecksumError: the manifest records other weights for this model.
    """
    from rsp_zoo.hub import _convert as convert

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
    args = checkpoint.get("args")
    provenance = {
        "imported_from": str(file.resolve()),
        "source_sha256": sha256_file(file),
        "epoch": checkpoint.get("epoch") if isinstance(checkpoint.get("epoch"), (int, float)) else None,
        "args_model": getattr(args, "model", None),
    }
    metadata = {"format": "pt", "architecture": entry["architecture"]}
    # Checked finite as it is written, after the cast: 1e300 in float64 is Inf here.
    return _store(entry, encoder, metadata, provenance, source=f"{file} (as torch.float32)")[0]
