"""A minimal Hugging Face Hub stand-in on 127.0.0.1 for the real huggingface_hub download code.

It answers ``HEAD``/``GET /{repo_id}/resolve/{revision}/{filename}`` with the headers
``hf_hub_download`` reads (X-Repo-Commit, ETag = the file's sha256, Content-Length) and honours
``Range`` so interrupted transfers can resume. Faults are injected per test.
"""

from __future__ import annotations

import hashlib
import re
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

COMMIT = "0123456789abcdef0123456789abcdef01234567"


@dataclass
class Hosted:
    """One hosted file: what the Hub says it is (``content``) and what it actually sends."""

    content: bytes
    corrupt: bool = False  # send other bytes of the same length
    cuts_left: int = 0  # this many GETs stop half-way
    delay_s: float = 0.0  # pause between chunks, so concurrent clients overlap

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.content).hexdigest()

    def body(self) -> bytes:
        if not self.corrupt:
            return self.content
        return bytes(b ^ 0xFF for b in self.content[:64]) + self.content[64:]


@dataclass
class FakeHub:
    """Files by (repo_id, filename); ``endpoint`` once started. Counts GET requests."""

    files: dict[tuple[str, str], Hosted] = field(default_factory=dict)
    gets: int = 0
    endpoint: str = ""
    _server: ThreadingHTTPServer | None = None

    def start(self) -> FakeHub:
        hub = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:  # keep test output clean
                pass

            def _lookup(self) -> Hosted | None:
                parts = self.path.split("?")[0].strip("/").split("/")
                if len(parts) < 5 or parts[2] != "resolve":
                    return None
                # A pinned revision is a commit id: the Hub answers with that commit, a branch with its head.
                self.commit = parts[3] if re.fullmatch(r"[0-9a-f]{40}", parts[3]) else COMMIT
                return hub.files.get(("/".join(parts[:2]), "/".join(parts[4:])))

            def _headers(self, hosted: Hosted, status: int, length: int, extra: dict[str, str]) -> None:
                self.send_response(status)
                self.send_header("X-Repo-Commit", self.commit)
                self.send_header("ETag", f'"{hosted.sha256}"')
                self.send_header("Content-Length", str(length))
                self.send_header("Accept-Ranges", "bytes")
                for key, value in extra.items():
                    self.send_header(key, value)
                self.end_headers()

            def do_HEAD(self) -> None:
                hosted = self._lookup()
                if hosted is None:
                    self.send_error(404)
                    return
                self._headers(hosted, 200, len(hosted.content), {})

            def do_GET(self) -> None:
                hosted = self._lookup()
                if hosted is None:
                    self.send_error(404)
                    return
                hub.gets += 1
                body, start = hosted.body(), 0
                ranged = self.headers.get("Range")
                if ranged and ranged.startswith("bytes="):
                    start = int(ranged[len("bytes=") :].split("-")[0])
                part = body[start:]
                status, extra = (
                    (206, {"Content-Range": f"bytes {start}-{len(body) - 1}/{len(body)}"}) if start else (200, {})
                )
                self._headers(hosted, status, len(part), extra)
                send_body(self, part, hosted, chunk=1 << 16)

        self._server, self.endpoint = serve(Handler)
        return self

    def stop(self) -> None:
        shut_down(self._server)


def serve(handler: type[BaseHTTPRequestHandler]) -> tuple[ThreadingHTTPServer, str]:
    """Start a threaded server on a free 127.0.0.1 port; returns it and its endpoint URL."""
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, f"http://127.0.0.1:{server.server_address[1]}"


def shut_down(server: ThreadingHTTPServer | None) -> None:
    if server is not None:
        server.shutdown()
        server.server_close()


def send_body(handler: BaseHTTPRequestHandler, part: bytes, hosted: Any, *, chunk: int) -> bool:
    """Write a response body in chunks, as a slow or broken server would.

    ``hosted.cuts_left`` > 0: send half the body, drop the connection and count the cut down;
    ``hosted.delay_s``: sleep after every chunk. Returns whether the body was cut.
    """
    cut = hosted.cuts_left > 0
    if cut:
        hosted.cuts_left -= 1
        part = part[: len(part) // 2]
    for offset in range(0, len(part), chunk):
        handler.wfile.write(part[offset : offset + chunk])
        if hosted.delay_s:
            time.sleep(hosted.delay_s)
    if cut:  # drop the connection with the body unfinished
        handler.wfile.flush()
        handler.close_connection = True
        handler.connection.shutdown(2)
    return cut
