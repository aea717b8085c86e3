"""Hugging Face Hub access: call-time environment, cache look-ups, classified failures, ``hf-hub:`` names.

huggingface_hub reads its environment at import time, so the endpoint, cache and offline flag are
read here at call time and passed explicitly. Cache look-ups read the disk only (no request);
a download starts with one quick metadata request, retried briefly on 429/5xx, so a failure is
reported in seconds and as what it is (not found, access denied, rate limited, server error,
no connection), instead of huggingface_hub's long back-off and generic "check your connection".
"""

from __future__ import annotations

import json
import os
import re
import time
from pathlib import Path
from typing import Any

from rsp_zoo.errors import CheckpointError, ChecksumError, WeightsUnavailableError
from rsp_zoo.hub._cache import SHA256_RE, check_file
from rsp_zoo.hub._registry import list_models, model_info, resolve_name

HF_PREFIX = "hf-hub:"
OFFLINE_ENV = "RSP_ZOO_OFFLINE"
# Status codes worth a short retry; anything else is answered at once.
_RETRY_STATUS = frozenset({429, 500, 502, 503, 504})
_RETRY_WAITS_S = (0.5, 1.5)


def downloads_off() -> bool:
    """Whether downloads are switched off: ``RSP_ZOO_OFFLINE`` (every download of the zoo), or the Hub's own
    ``HF_HUB_OFFLINE`` / ``TRANSFORMERS_OFFLINE`` (read now, so a test or a user may set them late)."""
    from huggingface_hub import constants

    flags = (os.environ.get(OFFLINE_ENV), os.environ.get("HF_HUB_OFFLINE"), os.environ.get("TRANSFORMERS_OFFLINE"))
    return constants.HF_HUB_OFFLINE or any(f is not None and f.upper() in {"1", "ON", "YES", "TRUE"} for f in flags)


def hf_cache_dir() -> str:
    """The Hub cache ``huggingface_hub`` would use with the current environment."""
    if os.environ.get("HF_HUB_CACHE"):
        return os.environ["HF_HUB_CACHE"]
    if os.environ.get("HF_HOME"):
        return os.path.join(os.environ["HF_HOME"], "hub")
    from huggingface_hub import constants

    return constants.HF_HUB_CACHE


def hf_cached(repo_id: str, filename: str, revision: str) -> Path | None:
    """The Hub-cache copy of a file, looked up on disk only (no request is sent)."""
    from huggingface_hub import try_to_load_from_cache

    found = try_to_load_from_cache(repo_id, filename, cache_dir=hf_cache_dir(), revision=revision)
    return Path(found) if isinstance(found, str) else None


def _http_status(err: BaseException) -> int | None:
    """The HTTP status behind a huggingface_hub error (it often wraps the real one), or None."""
    seen: BaseException | None = err
    while seen is not None:
        response = getattr(seen, "response", None)
        if response is not None and getattr(response, "status_code", None):
            return int(response.status_code)
        seen = seen.__cause__ or seen.__context__
    return None


def _hub_failure(err: BaseException, repo_id: str, filename: str, revision: str) -> WeightsUnavailableError:
    """A one-line WeightsUnavailableError that says which kind of failure it was and what to do."""
    where = f"{filename} of {repo_id}@{revision} on {os.environ.get('HF_ENDPOINT') or 'the Hub'}"
    status = _http_status(err)
    if status == 404 or type(err).__name__ in {
        "RepositoryNotFoundError",
        "RevisionNotFoundError",
        "EntryNotFoundError",
    }:
        text = f"{where} was not found (HTTP {status}): check the repo id, the revision and the file name"
    elif status in (401, 403):
        text = f"{where} refused access (HTTP {status}): it is private or gated; set HF_TOKEN, or check the repo id"
    elif status == 429:
        text = f"{where}: rate limited by the server (HTTP 429); try again later"
    elif status is not None and status >= 500:
        text = f"{where}: server error (HTTP {status}); the server has a problem, try again later"
    else:
        reason = " ".join(str(err).split())[:200] or type(err).__name__
        text = f"could not fetch {where} ({reason}): check your connection and run the command again to retry"
    return WeightsUnavailableError(f"{text}. Nothing was kept under the final name.")


def _probe(repo_id: str, filename: str, revision: str) -> None:
    """One quick metadata request, retried twice on 429/5xx, so that failures are fast and classified."""
    from huggingface_hub import get_hf_file_metadata, hf_hub_url

    endpoint = os.environ.get("HF_ENDPOINT") or None
    url = hf_hub_url(repo_id, filename, revision=revision, endpoint=endpoint)
    for wait in (*_RETRY_WAITS_S, None):
        try:
            get_hf_file_metadata(url, endpoint=endpoint, timeout=10, retry_on_errors=False)
            return
        except Exception as err:  # huggingface_hub / httpx raise many types; classified by _hub_failure
            if wait is None or _http_status(err) not in _RETRY_STATUS:
                raise _hub_failure(err, repo_id, filename, revision) from None
            time.sleep(wait)


def hf_download(repo_id: str, filename: str, revision: str, *, progress: bool) -> Path:
    """``hf_hub_download`` with the call-time environment, after a quick classified probe."""
    from huggingface_hub import hf_hub_download

    from rsp_zoo import __version__

    _probe(repo_id, filename, revision)
    try:
        path = hf_hub_download(
            repo_id,
            filename,
            revision=revision,
            cache_dir=hf_cache_dir(),
            endpoint=os.environ.get("HF_ENDPOINT") or None,
            library_name="rsp-zoo",
            library_version=__version__,
            tqdm_class=None if progress else _QuietTqdm,
        )
    except Exception as err:  # the network library's many failure types all mean "not fetched"
        raise _hub_failure(err, repo_id, filename, revision) from None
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
# hf-hub:ORG/REPO names: a registry model's hosted copy, or a timm-layout repo outside the registry.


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
        path = hf_cached(repo_id, "model.safetensors", revision)
        if config_path is None or path is None:
            raise WeightsUnavailableError(
                f"{spec} is not in the Hub cache ({hf_cache_dir()}) and HF_HUB_OFFLINE is set: unset it to download."
            )
    else:
        try:
            config_path = hf_download(repo_id, "config.json", revision, progress=progress)
            path = hf_download(repo_id, "model.safetensors", revision, progress=progress)
        except WeightsUnavailableError as err:
            raise WeightsUnavailableError(f"{spec}: {err}") from None
    blob_sha = Path(os.path.realpath(path)).name
    if not SHA256_RE.fullmatch(blob_sha):
        raise ChecksumError(f"the Hub gave no sha256 for {spec}'s model.safetensors, so it cannot be verified")
    fix = "Load it again to re-download."
    check_file(path, blob_sha, None, what=f"{spec} weights", fix=fix, root=Path(hf_cache_dir()))
    try:
        config = json.loads(config_path.read_text())
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{spec}: its config.json is not valid JSON ({err})") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{spec}: its config.json must be a JSON object")
    return path, config
