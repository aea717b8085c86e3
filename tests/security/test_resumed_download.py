"""A cut download resumes only into the same file; Drive's confirm form is followed to Google's hosts only."""

from __future__ import annotations

import io
import json

import pytest
import torch
from _core_helpers import tiny_entry, tiny_state_dict, write_manifest
from _drive_server import DriveFile, FakeDrive
from test_convert import authors_checkpoint

import rsp_zoo
from rsp_zoo.errors import WeightsUnavailableError
from rsp_zoo.hub import _release_download as release_download
from rsp_zoo.hub import _sources as weights

LINK = "https://drive.google.com/file/d/tinyId/view"


def _release(seed: int) -> bytes:
    buffer = io.BytesIO()
    torch.save(authors_checkpoint(tiny_state_dict(seed=seed)), buffer)
    return buffer.getvalue()


@pytest.fixture
def drive(tmp_path, monkeypatch):
    server = FakeDrive().start()
    monkeypatch.setenv(release_download.DRIVE_ENDPOINT_ENV, server.endpoint)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    source = {"hf_hub": None, "package_file": None, "release_url": LINK, "release_note": None}
    write_manifest(tmp_path / "m.json", monkeypatch, tiny=tiny_entry(source=source))
    yield server
    server.stop()


def _cut(drive, content: bytes, etag: str = "same") -> DriveFile:
    drive.files["tinyId"] = hosted = DriveFile(content, cuts_left=1, etag=etag)
    with pytest.raises(WeightsUnavailableError, match="cut at"):
        weights.download("tiny", progress=False)
    return hosted


def _equal(model, seed: int) -> bool:
    expected = tiny_state_dict(seed=seed)
    return all(torch.equal(model.state_dict()[k], v) for k, v in expected.items())


def test_another_files_tail_under_the_same_etag_is_not_spliced_on(drive):
    first, second = _release(seed=1), _release(seed=2)
    assert len(first) == len(second)
    hosted = _cut(drive, first)
    hosted.content = second  # the server now serves other bytes under the same strong ETag and size
    model = rsp_zoo.load("tiny")
    assert _equal(model, seed=2)  # the whole second file, not the first file's head on the second's tail
    assert drive.ranged_gets == 1 and drive.body_gets == 3  # tried to resume, saw the mismatch, started again


def test_the_same_file_resumes(drive):
    _cut(drive, _release(seed=1))
    assert _equal(rsp_zoo.load("tiny"), seed=1)
    assert drive.ranged_gets == 1 and drive.body_gets == 2


@pytest.mark.parametrize("etag", ["W/weak", None])
def test_no_resume_without_a_strong_validator(etag, drive, monkeypatch):
    hosted = _cut(drive, _release(seed=1), etag="x")
    assert (weights.cache_dir() / "downloads" / ".tiny.pth.validator").is_file()
    # The record of the first response is gone or weak: a later resume has nothing to check against.
    record = weights.cache_dir() / "downloads" / ".tiny.pth.validator"
    if etag is None:
        record.unlink()
    else:
        record.write_text(json.dumps({"etag": 'W/"x"', "total": len(hosted.content)}))
    assert _equal(rsp_zoo.load("tiny"), seed=1)
    assert drive.ranged_gets == 0


def test_a_resume_with_another_total_size_starts_again(drive):
    hosted = _cut(drive, _release(seed=1))
    hosted.content = _release(seed=2) + b"\0" * 64  # same ETag, other size
    assert _equal(rsp_zoo.load("tiny"), seed=2)
    assert drive.ranged_gets == 1 and drive.body_gets == 3


@pytest.mark.parametrize(
    "action",
    ["https://evil.example/download", "http://drive.usercontent.google.com/download", "//evil.example/x"],
)
def test_the_confirm_form_is_followed_to_googles_download_hosts_only(action):
    page = f'<form action="{action}"><input name="confirm" value="t"><input name="id" value="x"></form>'
    with pytest.raises(release_download.TransferError, match="not one of Google's download hosts"):
        release_download._confirm_url(page, "https://drive.google.com/uc?id=x")


def test_googles_own_download_host_is_followed():
    page = '<form action="https://drive.usercontent.google.com/download"><input name="confirm" value="t"></form>'
    url = release_download._confirm_url(page, "https://drive.google.com/uc?id=x")
    assert url == "https://drive.usercontent.google.com/download?confirm=t"
