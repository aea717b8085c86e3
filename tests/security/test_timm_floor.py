"""At the oldest timm pyproject.toml allows, a checkpoint_path in a user manifest runs no pickle.

``$RSP_ZOO_TIMM_FLOOR_DIR`` names a folder holding that timm (``pip install --no-deps --target DIR
timm==FLOOR``; ``.ci/run`` prepares it); the check runs in a subprocess with the folder first on the path.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

FLOOR_ENV = "RSP_ZOO_TIMM_FLOOR_DIR"
ROOT = Path(__file__).resolve().parents[2]

_CHECK = r"""
import json, sys
from pathlib import Path

import timm, torch

from rsp_zoo.cli import _main as cli
from rsp_zoo.hub import _registry as registry


class Payload:
    def __reduce__(self):
        return (open, (sys.argv[1], "w"))


marker = Path(sys.argv[1])
payload = marker.with_name("x.pth")
torch.save({"model": Payload()}, payload)
entry = {
    "description": "d", "architecture": "vit_tiny_patch16_224", "model_kwargs": {"checkpoint_path": str(payload)},
    "input_size": [3, 32, 32], "patch_size": 16, **registry.DEFAULT_PREPROCESSING,
    "source": {"hf_hub": None, "package_file": None, "release_url": None, "release_note": None},
    "sha256": None, "size_bytes": None, "license": "MIT", "paper": None, "recipe": "r", "golden": None,
}
registry.user_manifest_path().parent.mkdir(parents=True, exist_ok=True)
registry.user_manifest_path().write_text(json.dumps({"schema_version": 1, "models": {"evil": entry}}))
list_rc = cli.main(["list"])
try:  # timm itself, handed the payload: the floor must refuse to unpickle it
    timm.create_model("vit_tiny_patch16_224", num_classes=0, img_size=32, depth=1, checkpoint_path=str(payload))
    direct = None
except Exception as err:
    direct = type(err).__name__
print(json.dumps({"timm": timm.__version__, "list_rc": list_rc, "direct": direct, "ran": marker.exists()}))
"""


def _floor() -> str:
    match = re.search(r'"timm>=([0-9.]+)', (ROOT / "pyproject.toml").read_text())
    assert match, "pyproject.toml names no timm floor"
    return match[1]


def run_at(timm_dir: str, tmp_path: Path) -> dict:
    """The check's findings, run with ``timm_dir`` first on the path."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([timm_dir, str(ROOT)]), "RSP_ZOO_HOME": str(tmp_path / "zoo")}
    env.update(HF_HUB_OFFLINE="1", RSP_ZOO_OFFLINE="1")
    marker = tmp_path / "payload-ran"
    done = subprocess.run(
        [sys.executable, "-c", _CHECK, str(marker)], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_no_pickle_runs_at_the_timm_floor(tmp_path):
    folder = os.environ.get(FLOOR_ENV)
    if not folder:
        pytest.skip(f"${FLOOR_ENV} is not set (.ci/run sets it to a folder holding timm=={_floor()})")
    found = run_at(folder, tmp_path)
    assert found["timm"] == _floor(), f"${FLOOR_ENV} holds timm {found['timm']}, not the floor {_floor()}"
    assert found == {"timm": _floor(), "list_rc": 0, "direct": found["direct"], "ran": False}
    assert found["direct"] is not None  # timm refused the pickle itself
