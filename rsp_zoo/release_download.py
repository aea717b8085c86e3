"""Transport of the authors' release files: a link (Google Drive aware) fetched to a local file.

The bytes are streamed under a ``.partial`` name beside the destination; a cut transfer resumes
with an HTTP Range request (guarded by the server's ETag or Last-Modified), or restarts when the
server cannot resume. Google Drive answers a large file's link with a "can't scan for viruses" page
holding a form (``confirm``, ``uuid``, the download host); the form is followed. A quota or
permission page, or any other HTML where a checkpoint was expected, is a :class:`TransferError`
saying which. What is fetched, checked and imported is ``rsp_zoo.weights``' release source.
"""

from __future__ import annotations

import html
import http.client
import http.cookiejar
import os
import re
import urllib.error
import urllib.parse
import urllib.request
from html.parser import HTMLParser
from pathlib import Path

from .errors import RspZooError
from .fileio import atomic_write

DRIVE_ENDPOINT_ENV = "RSP_ZOO_DRIVE_ENDPOINT"  # where Drive links are fetched from (a loopback server in tests)
DRIVE_ENDPOINT = "https://drive.google.com"
_DRIVE_HOSTS = ("drive.google.com", "docs.google.com")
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
    return url if urllib.parse.urlparse(url).scheme in ("http", "https") else None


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
    from .version import __version__

    headers = {"User-Agent": f"rsp-zoo/{__version__}"}
    if offset:
        headers["Range"] = f"bytes={offset}-"
        if validator:  # a changed file comes back whole (200) instead of as a mismatched tail
            headers["If-Range"] = validator
    try:
        return opener.open(urllib.request.Request(url, headers=headers), timeout=_TIMEOUT_S)
    except urllib.error.HTTPError as err:
        if err.code == 416 and offset:  # the kept part is not a prefix of the file (any longer): start again
            return None
        page = err.read(_MAX_PAGE_BYTES).decode("utf-8", "replace")
        raise TransferError(_page_problem(page, err.code)) from err
    except (urllib.error.URLError, OSError) as err:
        raise TransferError(f"network error ({getattr(err, 'reason', err)})") from err


def _resume_offset(response: http.client.HTTPResponse, offset: int) -> int:
    """Where the body starts: ``offset`` when the server resumed there (206), else 0."""
    match = re.match(r"bytes (\d+)-", response.headers.get("Content-Range", ""))
    return offset if response.status == 206 and match and int(match.group(1)) == offset else 0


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
    with bar, open(partial, "ab" if start else "wb") as handle:
        chunk = first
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
    and are renamed to ``dest`` once complete.

    Raises:
        TransferError: the transfer failed or the link gave a web page; the message says why.
    """
    partial = dest.with_name(f".{dest.name}.partial")
    validator_file = dest.with_name(f".{dest.name}.validator")
    offset = partial.stat().st_size if partial.is_file() else 0
    validator = validator_file.read_text() if offset and validator_file.is_file() else None
    # Cookies only from this transfer's own answers (Drive's older flow sets its confirm code as one).
    opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor(http.cookiejar.CookieJar()))
    for _ in range(_MAX_CONFIRM_PAGES + 1):
        response = _open(opener, url, offset, validator)
        if response is None:
            partial.unlink(missing_ok=True)
            offset, validator = 0, None
            response = _open(opener, url, offset, validator)
        with response:
            start = _resume_offset(response, offset)
            first = response.read(_CHUNK)
            is_page = "html" in response.headers.get("Content-Type", "") or first.lstrip()[:1] == b"<"
            if is_page and response.status != 206:  # a checkpoint (zip or pickle) never starts with "<"
                page = (first + response.read(_MAX_PAGE_BYTES)).decode("utf-8", "replace")
                url = _confirm_url(page, response.geturl()) or ""
                if not url:
                    raise TransferError(_page_problem(page, response.status))
                continue
            new_validator = response.headers.get("ETag") or response.headers.get("Last-Modified")
            if new_validator:
                atomic_write(validator_file, new_validator)
            _stream(response, first, partial, start, label=dest.name, progress=progress)
        os.replace(partial, dest)
        validator_file.unlink(missing_ok=True)
        return dest
    raise TransferError(f"Google Drive answered with {_MAX_CONFIRM_PAGES + 1} confirmation pages in a row")
