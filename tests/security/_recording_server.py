"""An HTTP server on 127.0.0.1 that records every request and answers each path with a fixed status."""

from __future__ import annotations

from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from _core_hfserver import serve, shut_down


@dataclass
class RecordingServer:
    """Answers ``status`` (or ``bodies[path]`` with 200) and appends "METHOD path" to ``requests``."""

    status: int = 404
    bodies: dict[str, bytes] = field(default_factory=dict)
    requests: list[str] = field(default_factory=list)
    endpoint: str = ""
    _server: ThreadingHTTPServer | None = None

    def start(self) -> RecordingServer:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args) -> None:
                pass

            def _answer(self, with_body: bool) -> None:
                server.requests.append(f"{self.command} {self.path}")
                body = server.bodies.get(self.path.split("?")[0])
                status = 200 if body is not None else server.status
                body = body if body is not None else b'{"error": "test server"}'
                self.send_response(status)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if with_body:
                    self.wfile.write(body)

            def do_GET(self) -> None:
                self._answer(True)

            def do_HEAD(self) -> None:
                self._answer(False)

        self._server, self.endpoint = serve(Handler)
        return self

    def stop(self) -> None:
        shut_down(self._server)
