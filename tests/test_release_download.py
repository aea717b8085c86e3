"""release_download.py: the authors' file fetched from its Drive link, verified and imported (a loopback Drive)."""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from _core_helpers import tiny_entry, tiny_state_dict, write_manifest
from _drive_server import DriveFile, FakeDrive
from test_convert import authors_checkpoint

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.errors import CheckpointError, ChecksumError, WeightsUnavailableError
from rsp_zoo.hub import _cache as cache
from rsp_zoo.hub import _hf as hf_hub
from rsp_zoo.hub import _release_download as release_download
from rsp_zoo.hub import _sources as weights

FILE_ID = "1TinyRspReleaseFileId_for-tests"
LINK = f"https://drive.google.com/file/d/{FILE_ID}/view?usp=sharing"


def _checkpoint_bytes(checkpoint: dict) -> bytes:
    buffer = io.BytesIO()
    torch.save(checkpoint, buffer)
    return buffer.getvalue()


@pytest.fixture
def encoder():
    return tiny_state_dict(seed=5)


@pytest.fixture
def drive(monkeypatch):
    server = FakeDrive().start()
    monkeypatch.setenv(release_download.DRIVE_ENDPOINT_ENV, server.endpoint)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv(hf_hub.OFFLINE_ENV, raising=False)
    yield server
    server.stop()


def _register(tmp_path, monkeypatch, **overrides) -> Path:
    source = {"hf_hub": None, "package_file": None, "release_url": LINK, "release_note": None}
    return write_manifest(tmp_path / "manifest.json", monkeypatch, tiny=tiny_entry(source=source, **overrides))


@pytest.fixture
def release(drive, encoder, tmp_path, monkeypatch) -> DriveFile:
    """The tiny model's release checkpoint on the fake Drive (as a large file: the confirm-form flow)."""
    drive.files[FILE_ID] = DriveFile(_checkpoint_bytes(authors_checkpoint(encoder)), mode="confirm")
    _register(tmp_path, monkeypatch)
    return drive.files[FILE_ID]


def _downloads() -> list[str]:
    folder = weights.cache_dir() / "downloads"
    return sorted(p.name for p in folder.iterdir() if not p.name.endswith(".lock")) if folder.is_dir() else []


def _assert_encoder(model: torch.nn.Module, encoder: dict[str, torch.Tensor]) -> None:
    loaded = model.state_dict()
    assert loaded.keys() == encoder.keys()
    for key in ("cls_token", "blocks.1.mlp.fc2.weight", "norm.weight"):
        assert torch.equal(loaded[key], encoder[key]), key


def test_drive_share_links_become_download_urls(monkeypatch):
    monkeypatch.delenv(release_download.DRIVE_ENDPOINT_ENV, raising=False)
    url = release_download.download_url(rsp_zoo.model_info("vit_s16_k400")["source"]["release_url"])
    assert url == "https://drive.google.com/uc?export=download&id=1OZW7UWOLhBxjXukn8CAuCSA9mCV_d9R2"
    assert release_download.download_url("https://example.org/a.pth") == "https://example.org/a.pth"
    monkeypatch.setenv(release_download.DRIVE_ENDPOINT_ENV, "http://127.0.0.1:9/")
    assert release_download.download_url("https://drive.google.com/open?id=abc_D-1").startswith(
        "http://127.0.0.1:9/uc?"
    )
    with pytest.raises(ValueError, match="not an http"):
        release_download.download_url("file:///etc/passwd")


@pytest.mark.parametrize("mode", ["direct", "confirm", "confirm_link"])
def test_first_load_fetches_imports_and_records_then_later_loads_are_offline(
    mode, release, drive, encoder, capsys, monkeypatch
):
    release.mode = mode
    model = rsp_zoo.load("tiny")
    _assert_encoder(model, encoder)
    path = Path(model.pretrained_cfg["file"])
    assert path.parent == weights.cache_dir() / "weights" / "tiny"
    record = json.loads(path.with_suffix(".json").read_text())
    release_sha = hashlib.sha256(release.content).hexdigest()
    assert record["release_sha256"] == release_sha and record["release_size_bytes"] == len(release.content)
    assert record["sha256"] == path.stem and record["release_url"] == LINK and record["release_pinned"] is False
    note = capsys.readouterr().err
    assert "not pinned yet" in note and f'"release_sha256": "{release_sha}"' in note and path.stem in note
    assert _downloads() == []  # the pickle is gone, no partial file remains
    assert drive.body_gets == 1

    drive.stop()  # later loads never touch the network
    monkeypatch.setenv(hf_hub.OFFLINE_ENV, "1")
    _assert_encoder(rsp_zoo.load("tiny"), encoder)
    assert "not pinned" not in capsys.readouterr().err


@pytest.mark.parametrize(
    ("mode", "file_id", "reason"),
    [
        ("quota", FILE_ID, "download quota"),
        ("private", FILE_ID, "not shared publicly"),
        ("html", FILE_ID, "web page"),
        ("direct", "someOtherId", "HTTP 404"),
    ],
)
def test_drive_error_pages_are_one_clear_error(mode, file_id, reason, drive, encoder, tmp_path, monkeypatch):
    drive.files[file_id] = DriveFile(b"never sent", mode=mode)
    _register(tmp_path, monkeypatch)
    with pytest.raises(WeightsUnavailableError) as err:
        rsp_zoo.load("tiny")
    message = str(err.value)
    assert reason in message and LINK in message and "rsp-zoo import tiny FILE" in message and "\n" not in message
    assert _downloads() == [] and weights.cached_path("tiny") is None


def test_cut_transfer_resumes_on_the_next_call(release, drive, encoder):
    release.cuts_left = 1
    with pytest.raises(WeightsUnavailableError, match="cut at"):
        weights.download("tiny", progress=False)
    assert _downloads() == [".tiny.pth.partial", ".tiny.pth.validator"]  # nothing under a final name
    assert "partly downloaded" in cache.release_status(rsp_zoo.model_info("tiny"), imported=False)["state"]
    _assert_encoder(rsp_zoo.load("tiny"), encoder)
    assert drive.ranged_gets == 1 and _downloads() == []


def test_cut_transfer_restarts_when_the_file_changed(release, drive, encoder):
    release.cuts_left = 1
    with pytest.raises(WeightsUnavailableError):
        weights.download("tiny", progress=False)
    release.etag = "changed"  # If-Range no longer matches: the server sends the whole file
    _assert_encoder(rsp_zoo.load("tiny"), encoder)
    assert drive.ranged_gets == 0 and drive.body_gets == 2


def test_a_kept_part_longer_than_the_file_restarts_the_transfer(release, drive, encoder):
    folder = weights.cache_dir() / "downloads"
    folder.mkdir(parents=True)
    (folder / ".tiny.pth.partial").write_bytes(b"\0" * (len(release.content) + 10))
    (folder / ".tiny.pth.validator").write_text(json.dumps({"etag": f'"{release.etag}"', "total": 10}))
    _assert_encoder(rsp_zoo.load("tiny"), encoder)
    assert drive.ranged_gets == 0 and _downloads() == []  # never resumed: the kept part is not a prefix


class _RunsCode:
    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.mkdir, (str(self.marker),))


def test_a_code_running_pickle_is_refused_and_nothing_runs(release, encoder, tmp_path):
    marker = tmp_path / "code-ran"
    checkpoint = authors_checkpoint(encoder)
    checkpoint["args"] = _RunsCode(marker)
    release.content = _checkpoint_bytes(checkpoint)
    with pytest.raises(CheckpointError, match="could run code"):
        rsp_zoo.load("tiny")
    assert not marker.exists()
    assert _downloads() == [] and weights.cached_path("tiny") is None


def test_a_pinned_release_is_checked_before_the_import(release, drive, encoder, tmp_path, monkeypatch, capsys):
    _register(tmp_path, monkeypatch, release_sha256="0" * 64, release_size_bytes=len(release.content))
    with pytest.raises(ChecksumError, match="manifest pins 0000"):
        rsp_zoo.load("tiny")
    assert _downloads() == [] and weights.cached_path("tiny") is None
    sha = hashlib.sha256(release.content).hexdigest()
    _register(tmp_path, monkeypatch, release_sha256=sha, release_size_bytes=len(release.content))
    _assert_encoder(rsp_zoo.load("tiny"), encoder)
    assert "not pinned" not in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["HF_HUB_OFFLINE", "RSP_ZOO_OFFLINE"])
def test_offline_sends_no_request(flag, release, drive, monkeypatch):
    monkeypatch.setenv(flag, "1")
    with pytest.raises(WeightsUnavailableError, match="downloads are off") as err:
        rsp_zoo.load("tiny")
    assert "rsp-zoo import tiny FILE" in str(err.value)
    assert drive.requests == 0


def test_cli_download_and_info(release, drive, capsys):
    assert cli.main(["info", "tiny", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["release"] == {"url": LINK, "pinned": False, "state": "not yet fetched"}
    assert cli.main(["download", "tiny", "--no-progress"]) == 0
    out = capsys.readouterr().out.strip()
    assert out == str(weights.cached_path("tiny"))
    assert cli.main(["info", "tiny", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["release"]["state"] == "imported"


def test_cli_download_error_is_one_line(drive, tmp_path, monkeypatch, capsys):
    drive.files[FILE_ID] = DriveFile(b"", mode="quota")
    _register(tmp_path, monkeypatch)
    assert cli.main(["download", "tiny", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("rsp-zoo: error: could not download") and err.count("\n") == 1 and LINK in err


# Each process imports first, then waits for the others, so that all four ask for the model at once.
_LOAD_IN_A_PROCESS = """
import pathlib, sys, time
import rsp_zoo
folder = pathlib.Path(sys.argv[1])
(folder / f"ready-{sys.argv[2]}").touch()
deadline = time.time() + 120
while not (folder / "go").exists() and time.time() < deadline:
    time.sleep(0.02)
print(time.time())
print(rsp_zoo.load("tiny").pretrained_cfg["file"])
"""


@pytest.mark.slow
def test_four_processes_at_once_download_once(release, drive, tmp_path):
    release.delay_s = 0.01  # about a second of transfer: the others arrive meanwhile and wait on the lock
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parent)}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _LOAD_IN_A_PROCESS, str(tmp_path), str(i)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        for i in range(4)
    ]
    deadline = time.time() + 180
    while len(list(tmp_path.glob("ready-*"))) < 4 and time.time() < deadline and all(p.poll() is None for p in procs):
        time.sleep(0.05)
    (tmp_path / "go").touch()
    results = [p.communicate(timeout=240) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [err.decode()[-2000:] for _, err in results]
    started = [float(out.split()[0]) for out, _ in results]
    assert max(started) < drive.last_body_sent_at  # all four were waiting while the one download ran
    assert len({out.split()[1] for out, _ in results}) == 1
    assert drive.body_gets == 1
    assert sum(b"not pinned yet" in err for _, err in results) == 1
    assert _downloads() == []


def test_torch_hub_fetches_the_release(release, drive, encoder):
    repo_dir = str(Path(__file__).resolve().parents[1])
    _assert_encoder(torch.hub.load(repo_dir, "tiny", source="local"), encoder)
    assert drive.body_gets == 1


def test_manifest_release_fields_are_validated(tmp_path, monkeypatch):
    from rsp_zoo.hub._registry import ManifestError

    for fields, problem in [
        ({"release_sha256": "ABC", "release_size_bytes": 1}, "64 lower-case hex"),
        ({"release_sha256": "a" * 64, "release_size_bytes": None}, "known together"),
    ]:
        _register(tmp_path, monkeypatch, **fields)
        with pytest.raises(ManifestError, match=problem):
            rsp_zoo.model_info("tiny")
    monkeypatch.delenv("RSP_ZOO_MANIFEST")
    assert rsp_zoo.model_info("vit_b16_k400")["release_sha256"] is None  # not pinned yet
