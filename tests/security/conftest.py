"""Fixtures of the security regression tests (tests/conftest.py's isolation applies here too)."""

from __future__ import annotations

import pytest
from _recording_server import RecordingServer


@pytest.fixture
def recorder(monkeypatch):
    """A request-recording server, with HF_ENDPOINT pointed at it."""
    server = RecordingServer().start()
    monkeypatch.setenv("HF_ENDPOINT", server.endpoint)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    yield server
    server.stop()
