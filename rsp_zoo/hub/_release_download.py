"""Transport of the authors' release files: a link (Google Drive aware) fetched to a local file.

The bytes are streamed under a ``.partial`` name beside the destination; a cut transfer resumes
with an HTTP Range request only when the server repeats the strong ETag and size of the first
response and the bytes it sends again before the resume point equal the kept ones; otherwise it
starts again. Google Drive answers a large file's link with a "can't scan for viruses" page
holding a form (``confirm``, ``uuid``, the download host); the form is followed. A quota or
permission page, or any other HTML where a checkpoint was expected, is a :class:`TransferError`
saying which. What is fetched, checked and imported is ``rsp_zoo.weights``' release source.
"""

from __future__ import annotations

import errno
import html
import http.client
import http.cookiejar
import json
import os
import re
import urllib.error
import urllib.parse
import urllib.request
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

from rsp_zoo.data._fileio import atomic_write
from rsp_zoo.errors import CachePathError, RspZooError

DRIVE_ENDPOINT_ENV = "RSP_ZOO_DRIVE_ENDPOINT"  # where Drive links are fetched from (a loopback server in tests)
DRIVE_ENDPOINT = "https://drive.google.com"
_DRIVE_HOSTS = ("drive.google.com", "docs.google.com")
# Where Drive's "download anyway" form may lead: Google's own download hosts (https), or the test endpoint.
_DOWNLOAD_HOSTS = (*_DRIVE_HOSTS, "drive.usercontent.google.com")
_DOWNLOAD_HOST_SUFFIX = ".googleusercontent.com"
_OVERLAP = 1 << 16  # bytes fetched again before a resume point and compared with the kept part
_DRIVE_ID_RES = (re.compile(r"/file/d/([\w-]+)"), re.compile(r"[?&]id=([\w-]+)"))
_CHUNK = 1 << 20
_TIMEOUT_S = 60
_MAX_PAGE_BYTES = 1 << 20
_MAX_CONFIRM_PAGES = 3


class TransferError(RspZooError):
    """Why a transfer failed, in words; ``rsp_zoo.weights`` adds the link and the manual route."""


def download_url(release_url: str) -> str:
    """The URL that serves a release link's bytes: a Drive share link becomes its ``uc?export=download`` form.

    Drive links are rewritten onto ``$RSP_ZOO_DRIVE_ENDPOINT`` when it is set; other http(s) links are used as given.
    """
    parsed = urllib.parse.urlparse(release_url)
    if parsed.scheme not in ("http", "https"):
        raise ValueError(f"release link {release_url!r} is not an http(s) URL")
    if parsed.hostname not in _DRIVE_HOSTS:
        return release_url
    file_id = next((m.group(1) for r in _DRIVE_ID_RES if (m := r.search(release_url))), None)
    if file_id is None:
        raise ValueError(f"release link {release_url!r} names no Google Drive file id")
    endpoint = (os.environ.get(DRIVE_ENDPOINT_ENV) or DRIVE_ENDPOINT).rstrip("/")
    return f"{endpoint}/uc?{urllib.parse.urlencode({'export': 'download', 'id': file_id})}"


# ----------------------------------------------------------------------------------------------
# Drive's pages.


class _FormParser(HTMLParser):
    """The page's forms: each one's action and named inputs."""

    def __init__(self) -> None:
        super().__init__()
        self.forms: list[tuple[str, dict[str, str]]] = []
        self._in_form = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = {k: v or "" for k, v in attrs}
        if tag == "form":
            self.forms.append((values.get("action", ""), {}))
            self._in_form = True
        elif tag == "input" and self._in_form and values.get("name"):
            self.forms[-1][1][values["name"]] = values.get("value", "")

    def handle_endtag(self, tag: str) -> None:
        if tag == "form":
            self._in_form = False


# Drive's older warning page: a "download anyway" link instead of a form (the confirm code is also set as a cookie).
_CONFIRM_LINK_RE = re.compile(r'href="(/uc\?export=download[^"]*?confirm=[^"]+)"')


def _confirm_url(page: str, page_url: str) -> str | None:
    """Where the "download anyway" form (or link) of Drive's virus-scan page leads; None if it has none."""
    parser = _FormParser()
    parser.feed(page)
    target = next(
        (f"{action}?{urllib.parse.urlencode(fields)}" for action, fields in parser.forms if "confirm" in fields), None
    )
    if target is None and (match := _CONFIRM_LINK_RE.search(page)):
        target = html.unescape(match.group(1))
    if target is None:
        return None
    url = urllib.parse.urljoin(page_url, target)
    if not _google_download_host(url):
        host = urllib.parse.urlparse(url).netloc or url
        raise TransferError(f"the page's download form leads to {host}, which is not one of Google's download hosts")
    return url


def _google_download_host(url: str) -> bool:
    """Whether ``url`` is on one of Google's download hosts over https (or on ``$RSP_ZOO_DRIVE_ENDPOINT``)."""
    parsed = urllib.parse.urlparse(url)
    endpoint = os.environ.get(DRIVE_ENDPOINT_ENV)
    if endpoint and (parsed.scheme, parsed.netloc) == urllib.parse.urlparse(endpoint)[:2]:
        return True
    host = parsed.hostname or ""
    return parsed.scheme == "https" and (host in _DOWNLOAD_HOSTS or host.endswith(_DOWNLOAD_HOST_SUFFIX))


def _page_problem(page: str, status: int) -> str:
    text = page.lower()
    if "quota" in text or "too many users" in text:
        return "Google Drive's download quota for this file is used up for now (it resets within a day)"
    if status in (401, 403) or "you need access" in text or "accounts.google.com" in text or "sign in" in text:
        return f"the file is not shared publicly (HTTP {status}, Google Drive asks to sign in)"
    if status == 404:
        return "there is no file at this link (HTTP 404)"
    return f"the link answered with a web page (HTTP {status}), not the checkpoint"


# ----------------------------------------------------------------------------------------------
# The transfer.


def _open(
    opener: urllib.request.OpenerDirector, url: str, offset: int, validator: str | None
) -> http.client.HTTPResponse | None:
    """The response to a GET (from ``offset`` when resuming); None when the server cannot resume there."""
    from rsp_zoo import __version__

    headers = {"User-Agent": f"rsp-zoo/{__version__}"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
        headers["If-Range"] = validator or ""  # a changed file comes back whole (200), not as a mismatched tail
    try:
        return opener.open(urllib.request.Request(url, headers=headers), timeout=_TIMEOUT_S)
    except urllib.error.HTTPError as err:
        if err.code == 416 and offset:  # the kept part is not a prefix of the file (any longer): start again
            return None
        page = err.read(_MAX_PAGE_BYTES).decode("utf-8", "replace")
        raise TransferError(_page_problem(page, err.code)) from err
    except (urllib.error.URLError, OSError) as err:
        raise TransferError(f"network error ({getattr(err, 'reason', err)})") from err


def _strong_etag(response: http.client.HTTPResponse) -> str | None:
    """The response's ETag if it is a strong one (a weak ``W/`` tag may name other bytes)."""
    etag = response.headers.get("ETag")
    return etag if etag and etag.startswith('"') else None


def _resumes(response: http.client.HTTPResponse, start: int, kept: dict[str, Any]) -> bool:
    """Whether a ranged response continues the kept transfer: a 206 from ``start`` of the same file.

    Same file: the strong ETag and the total size that the first response gave, both repeated.
    """
    match = re.fullmatch(r"bytes (\d+)-(\d+)/(\d+)", response.headers.get("Content-Range", "").strip())
    return (
        response.status == 206
        and match is not None
        and int(match[1]) == start
        and int(match[3]) == kept["total"]
        and int(match[2]) == kept["total"] - 1
        and _strong_etag(response) == kept["etag"]
    )


def _link_refused(path: Path) -> CachePathError:
    return CachePathError(f"{path} is a symlink: remove it (the zoo writes nothing through a link)")


def _kept_transfer(partial: Path, record: Path) -> dict[str, Any] | None:
    """The kept part's size and the validator of its first response; None when it cannot be resumed safely."""
    for path in (partial, record):
        if path.is_symlink():
            raise _link_refused(path)
    try:
        kept = json.loads(record.read_text())
        size = partial.stat().st_size
    except (OSError, ValueError):
        return None
    if not (isinstance(kept, dict) and isinstance(kept.get("etag"), str) and isinstance(kept.get("total"), int)):
        return None
    return {**kept, "size": size} if 0 < size < kept["total"] else None


def _tail(partial: Path, count: int) -> bytes:
    with open(partial, "rb") as handle:
        handle.seek(-count, os.SEEK_END)
        return handle.read(count)


def _total_size(response: http.client.HTTPResponse, start: int) -> int | None:
    match = re.search(r"/(\d+)$", response.headers.get("Content-Range", ""))
    if match:
        return int(match.group(1))
    length = response.headers.get("Content-Length")
    return start + int(length) if length and length.isdigit() else None


def _stream(
    response: http.client.HTTPResponse, first: bytes, partial: Path, start: int, *, label: str, progress: bool
) -> None:
    from tqdm.auto import tqdm

    total = _total_size(response, start)
    written = start
    bar = tqdm(
        total=total, initial=start, unit="B", unit_scale=True, unit_divisor=1024, desc=label,
        disable=None if progress else True,  # None: off when stderr is not a terminal
    )  # fmt: skip
    # O_NOFOLLOW: a .partial that is a link (to a file outside the cache) is never written through.
    flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if start else os.O_TRUNC) | getattr(os, "O_NOFOLLOW", 0)
    try:
        fd = os.open(partial, flags, 0o666)
    except OSError as err:
        if err.errno == errno.ELOOP:
            raise _link_refused(partial) from None
        raise
    with bar, os.fdopen(fd, "ab" if start else "wb") as handle:
        chunk = first or response.read(_CHUNK)
        try:
            while chunk:
                handle.write(chunk)
                written += len(chunk)
                bar.update(len(chunk))
                chunk = response.read(_CHUNK)
        except (http.client.IncompleteRead, OSError) as err:
            raise TransferError(f"the transfer was cut at {written} of {total or '?'} bytes ({err})") from err
        finally:
            handle.flush()
            os.fsync(handle.fileno())
    if total is not None and written != total:
        raise TransferError(f"the transfer was cut at {written} of {total} bytes")


def fetch_file(url: str, dest: Path, *, progress: bool = True) -> Path:
    """Download ``url`` to ``dest``, following Drive's confirmation form; resumes a previous cut transfer.

    The bytes go to ``.DEST.partial`` beside ``dest`` (kept after a failure, so the next call resumes)
    and are renamed to ``dest`` once complete. A transfer resumes only when its first response gave a
    strong ETag and a total size, the server repeats both, and the bytes it sends again before the
    resume point equal the kept ones; otherwise it starts again from the first byte.

    Raises:
        TransferError: the transfer failed or the link gave a web page; the message says why.
        CachePathError: the ``.partial`` (or its record) is a symlink.
    """
    partial = dest.with_name(f".{dest.name}.partial")
    record = dest.with_name(f".{dest.name}.validator")
    kept = _kept_transfer(partial, record)
    overlap = min(kept["size"], _OVERLAP) if kept else 0
    start = kept["size"] - overlap if kept else 0
    # Cookies only from this transfer's own answers (Drive's older flow sets its confirm code as one).
    opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar()))
    pages = 0
    while True:
        response = _open(opener, url, start, kept["etag"] if kept else None)
        if response is None:  # 416: the kept part is not a prefix of the file (any longer)
            kept, overlap, start = None, 0, 0
            continue
        with response:
            first = response.read(_CHUNK)
            is_page = "html" in response.headers.get("Content-Type", "") or first.lstrip()[:1] == b"<"
            if is_page and response.status != 206:  # a checkpoint (zip or pickle) never starts with "<"
                pages += 1
                if pages > _MAX_CONFIRM_PAGES:
                    raise TransferError(f"Google Drive answered with {pages} confirmation pages in a row")
                page = (first + response.read(_MAX_PAGE_BYTES)).decode("utf-8", "replace")
                url = _confirm_url(page, response.geturl()) or ""
                if not url:
                    raise TransferError(_page_problem(page, response.status))
                continue
            if kept and response.status == 206:
                try:
                    while len(first) < overlap and (more := response.read(_CHUNK)):
                        first += more
                except (http.client.IncompleteRead, OSError) as err:
                    raise TransferError(f"the resumed transfer was cut at once ({err})") from err
                if _resumes(response, start, kept) and first[:overlap] == _tail(partial, overlap):
                    _stream(response, first[overlap:], partial, kept["size"], label=dest.name, progress=progress)
                    break
                kept, overlap, start = None, 0, 0  # not the kept file's continuation: start again from byte 0
                continue
            # The whole file (200), a fresh start: remember what a later resume must find again.
            etag, total = _strong_etag(response), _total_size(response, 0)
            record.unlink(missing_ok=True)
            if etag and total:
                atomic_write(record, json.dumps({"etag": etag, "total": total}))
            _stream(response, first, partial, 0, label=dest.name, progress=progress)
            break
    os.replace(partial, dest)
    record.unlink(missing_ok=True)
    return dest
