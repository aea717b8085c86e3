"""Hugging Face Hub access for ``weights.py``: call-time environment, cache look-ups, classified failures.

huggingface_hub reads its environment at import time, so the endpoint, cache and offline flag are
read here at call time and passed explicitly. Cache look-ups read the disk only (no request);
a download starts with one quick metadata request, retried briefly on 429/5xx, so a failure is
reported in seconds and as what it is (not found, access denied, rate limited, server error,
no connection), instead of huggingface_hub's long back-off and generic "check your connection".
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from .errors import WeightsUnavailableError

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

    from .version import __version__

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
