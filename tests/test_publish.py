"""publish.py: a registry model as a timm Hub folder, loaded by plain timm and by rsp_zoo from a loopback Hub."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from _core_hfserver import COMMIT, FakeHub, Hosted

import rsp_zoo
from rsp_zoo.cli import _main as cli
from rsp_zoo.hub import _publish as publish

MODEL = rsp_zoo.DEFAULT_MODEL
REPO = "rsp-test/published"

# Plain timm with rsp_zoo made unimportable: the folder must be enough on its own.
_TIMM_ONLY = """
import sys
sys.modules["rsp_zoo"] = None
import numpy as np, timm, torch
model = timm.create_model("hf-hub:{repo}", pretrained=True).eval()
with torch.no_grad():
    np.save(sys.argv[2], model(torch.from_numpy(np.load(sys.argv[1]))).numpy())
print(model.pretrained_cfg["mean"], model.pretrained_cfg["crop_pct"], model.pretrained_cfg["interpolation"])
"""


def with_uploads(server: FakeHub) -> FakeHub:
    """Add the Hub's upload API (create repo, YAML check, preupload, commit of base64 "regular" files) to a FakeHub."""
    base = server._server.RequestHandlerClass

    class UploadHandler(base):
        def _json(self, payload: dict) -> None:
            body = json.dumps(payload).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def do_POST(self) -> None:
            body = self.rfile.read(int(self.headers.get("Content-Length", 0)))
            parts = self.path.split("?")[0].strip("/").split("/")
            if parts[:3] == ["api", "repos", "create"]:
                repo = json.loads(body)
                self._json({"url": f"{server.endpoint}/{repo.get('organization')}/{repo['name']}"})
            elif parts == ["api", "validate-yaml"]:  # the model card's metadata is checked before the upload
                self._json({"errors": [], "warnings": []})
            elif parts[:2] == ["api", "models"] and parts[4] == "preupload":
                files = json.loads(body)["files"]
                self._json(
                    {"files": [{"path": f["path"], "uploadMode": "regular", "shouldIgnore": False} for f in files]}
                )
            elif parts[:2] == ["api", "models"] and parts[4] == "commit":
                repo_id = "/".join(parts[2:4])
                for line in body.decode().splitlines():
                    item = json.loads(line)
                    if item["key"] == "file":
                        content = base64.b64decode(item["value"]["content"])
                        server.files[(repo_id, item["value"]["path"])] = Hosted(content)
                self._json({"commitUrl": f"{server.endpoint}/{repo_id}/commit/{COMMIT}", "commitOid": COMMIT})
            else:
                self.send_error(404)

    server._server.RequestHandlerClass = UploadHandler
    return server


@pytest.fixture
def fake_hub(monkeypatch):
    server = with_uploads(FakeHub().start())
    monkeypatch.setenv("HF_ENDPOINT", server.endpoint)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    yield server
    server.stop()


@pytest.fixture(scope="module")
def images() -> np.ndarray:
    return np.random.default_rng(0).standard_normal((2, 3, 112, 112)).astype(np.float32)


def _features(model: torch.nn.Module, images: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return model(torch.from_numpy(images)).numpy()


@pytest.mark.slow
def test_published_folder_loads_in_plain_timm_and_in_rsp_zoo(fake_hub, images, tmp_path, capsys):
    out = tmp_path / "folder"
    assert cli.main(["publish", MODEL, "--out", str(out), "--repo-id", REPO]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(publish.FILES)
    entry = rsp_zoo.model_info(MODEL)
    config = json.loads((out / "config.json").read_text())
    assert config["architecture"] == entry["architecture"] and config["num_classes"] == 0
    cfg = config["pretrained_cfg"]
    assert cfg["mean"] == entry["mean"] and cfg["std"] == entry["std"] and cfg["crop_pct"] == entry["crop_pct"]
    assert cfg["input_size"] == entry["input_size"] and cfg["interpolation"] == entry["interpolation"]
    card = (out / "README.md").read_text()
    assert rsp_zoo.weights.sha256_file(out / "model.safetensors") == entry["sha256"]  # the verified file, unchanged
    assert entry["sha256"] in card and f"{entry['golden']['cls_norm']:.6f}" in card and "library_name: timm" in card
    for name in publish.FILES:
        fake_hub.files[(REPO, name)] = Hosted((out / name).read_bytes())

    expected = _features(rsp_zoo.load(MODEL), images)
    np.save(tmp_path / "images.npy", images)
    env = {**os.environ, "HF_ENDPOINT": fake_hub.endpoint, "HF_HOME": str(tmp_path / "timm-hf")}
    script = _TIMM_ONLY.format(repo=REPO)
    args = [sys.executable, "-c", script, str(tmp_path / "images.npy"), str(tmp_path / "timm.npy")]
    run = subprocess.run(args, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "bicubic" in run.stdout and "0.875" in run.stdout
    assert np.abs(np.load(tmp_path / "timm.npy") - expected).max() <= 1e-6

    model = rsp_zoo.load(f"hf-hub:{REPO}")
    assert np.abs(_features(model, images) - expected).max() <= 1e-6
    assert model.pretrained_cfg["crop_pct"] == entry["crop_pct"]


def test_push_uploads_the_folder_and_prints_the_revision_to_pin(fake_hub, images, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HF_TOKEN", "hf_loopback_test_token")
    out = tmp_path / "folder"
    assert cli.main(["publish", MODEL, "--out", str(out), "--repo-id", "rsp-test/pushed", "--push"]) == 0
    printed = capsys.readouterr().out
    assert f'"revision": "{COMMIT}"' in printed
    for name in publish.FILES:
        assert fake_hub.files[("rsp-test/pushed", name)].content == (out / name).read_bytes()
    pushed = rsp_zoo.load(f"hf-hub:rsp-test/pushed@{COMMIT}")
    assert np.abs(_features(pushed, images) - _features(rsp_zoo.load(MODEL), images)).max() <= 1e-6


def test_push_needs_a_repo_id(tmp_path, capsys):
    assert cli.main(["publish", MODEL, "--out", str(tmp_path / "f"), "--push"]) == 1
    assert "--push needs --repo-id" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        cli.main(["publish", MODEL, "--out", str(tmp_path / "f"), "--repo-id", "no-slash"])
    assert exit_.value.code == 2 and "expected ORG/REPO" in capsys.readouterr().err
