"""A Google Drive stand-in on 127.0.0.1 for rsp_zoo.hub._release_download.

``GET /uc?export=download&id=ID`` answers as Drive does for the file's ``mode``:

- ``direct``: the bytes (a small file);
- ``confirm``: the "can't scan for viruses" page, whose form (``id``, ``export``, ``confirm``,
  ``uuid``) leads to ``GET /download?...`` on the same server, which sends the bytes;
- ``confirm_link``: Drive's older page, a "download anyway" link to ``/uc?...&confirm=CODE``;
- ``quota``: the "Quota exceeded" page; ``private``: a 403 sign-in page;
- ``html``: an HTML body sent as ``application/octet-stream`` (where a checkpoint was expected).

An unknown id is a 404 page. Bytes honour ``Range`` (206) with an ETag for ``If-Range``; a file can
be made to stop half-way (``cuts_left``) or to trickle (``delay_s``) so concurrent clients overlap.
"""

from __future__ import annotations

import threading
import time
import urllib.parse
import uuid
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from _core_hfserver import send_body

CONFIRM_PAGE = """<!DOCTYPE html><html><head><title>Google Drive - Virus scan warning</title></head><body>
<p>Google Drive can't scan this file for viruses.</p><p>{name} is too large for Google to scan.</p>
<form id="download-form" action="{action}" method="get">
<input type="submit" id="uc-download-link" value="Download anyway"/>
<input type="hidden" name="id" value="{id}"><input type="hidden" name="export" value="download">
<input type="hidden" name="confirm" value="t"><input type="hidden" name="uuid" value="{uuid}">
</form></body></html>"""
QUOTA_PAGE = """<!DOCTYPE html><html><head><title>Google Drive - Quota exceeded</title></head><body>
<p>Sorry, you can't view or download this file at this time.</p><p>Too many users have viewed or downloaded
this file recently. Please try accessing the file again later.</p></body></html>"""
PRIVATE_PAGE = """<!DOCTYPE html><html><head><title>Google Drive: Sign-in</title></head><body>
<a href="https://accounts.google.com/ServiceLogin">Sign in</a> You need access</body></html>"""
NOT_FOUND_PAGE = "<!DOCTYPE html><html><head><title>Not Found</title></head><body>Error 404</body></html>"


@dataclass
class DriveFile:
    content: bytes
    mode: str = "direct"  # direct | confirm | confirm_link | quota | private | html
    cuts_left: int = 0
    delay_s: float = 0.0
    etag: str = field(default_factory=lambda: uuid.uuid4().hex)


@dataclass
class FakeDrive:
    """Files by Drive id; ``endpoint`` once started. Counts requests, GETs that sent bytes, and resumed GETs."""

    files: dict[str, DriveFile] = field(default_factory=dict)
    requests: int = 0
    body_gets: int = 0
    ranged_gets: int = 0
    last_body_sent_at: float = 0.0  # time.time() when a GET last finished sending file bytes
    endpoint: str = ""
    _uuids: dict[str, str] = field(default_factory=dict)
    _server: ThreadingHTTPServer | None = None

    def start(self) -> FakeDrive:
        drive = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:
                pass

            def _page(self, status: int, page: str, content_type: str = "text/html; charset=utf-8") -> None:
                body = page.encode()
                self.send_response(status)
                self.send_header("Content-Type", content_type)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self) -> None:
                drive.requests += 1
                url = urllib.parse.urlparse(self.path)
                query = dict(urllib.parse.parse_qsl(url.query))
                hosted = drive.files.get(query.get("id", ""))
                if hosted is None or url.path not in ("/uc", "/download"):
                    self._page(404, NOT_FOUND_PAGE)
                elif url.path == "/download":
                    if query.get("confirm") != "t" or query.get("uuid") != drive._uuids.get(query["id"]):
                        self._page(400, "<html><body>Bad request</body></html>")
                    else:
                        self._bytes(hosted)
                elif hosted.mode == "confirm_link" and query.get("confirm") == drive._uuids.get(query["id"]):
                    self._bytes(hosted)
                elif hosted.mode == "confirm_link":
                    drive._uuids[query["id"]] = token = uuid.uuid4().hex[:4]
                    link = f"/uc?export=download&amp;confirm={token}&amp;id={query['id']}"
                    self._page(
                        200, f'<html><body><a id="uc-download-link" href="{link}">Download anyway</a></body></html>'
                    )
                elif hosted.mode == "confirm":
                    drive._uuids[query["id"]] = token = uuid.uuid4().hex
                    action = f"{drive.endpoint}/download"
                    self._page(200, CONFIRM_PAGE.format(name="rsp.pth", action=action, id=query["id"], uuid=token))
                elif hosted.mode == "quota":
                    self._page(200, QUOTA_PAGE)
                elif hosted.mode == "private":
                    self._page(403, PRIVATE_PAGE)
                elif hosted.mode == "html":
                    self._page(200, NOT_FOUND_PAGE.replace("Not Found", "Google Drive"), "application/octet-stream")
                else:
                    self._bytes(hosted)

            def _bytes(self, hosted: DriveFile) -> None:
                drive.body_gets += 1
                body, start = hosted.content, 0
                ranged = self.headers.get("Range", "")
                if_range = self.headers.get("If-Range")
                if ranged.startswith("bytes=") and if_range in (None, f'"{hosted.etag}"'):
                    start = int(ranged[len("bytes=") :].split("-")[0])
                    drive.ranged_gets += 1
                if start >= len(body):
                    self._page(416, "<html><body>Range not satisfiable</body></html>")
                    return
                part = body[start:]
                self.send_response(206 if start else 200)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(len(part)))
                self.send_header("ETag", f'"{hosted.etag}"')
                if start:
                    self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
                self.end_headers()
                send_body(self, part, hosted, chunk=1 << 14)
                drive.last_body_sent_at = time.time()

        self._server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self._server.daemon_threads = True
        self.endpoint = f"http://127.0.0.1:{self._server.server_address[1]}"
        threading.Thread(target=self._server.serve_forever, daemon=True).start()
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()
