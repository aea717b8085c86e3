"""The set-up on machines users have: system packages only where they can be installed unasked, the
rendering backend per platform, and a demo that goes on without rendering."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from rsp_zoo.envs import _deps
from rsp_zoo.errors import RenderingError

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "render_packages.sh"
DEBIAN = 'PRETTY_NAME="Debian GNU/Linux 12"\nID=debian\n'
FEDORA = 'NAME="Fedora Linux"\nID=fedora\n'


def fake_system(tmp_path: Path, *, system: str, uid: int, os_release: str, dpkg: bool, apt_ok: bool = True):
    """A PATH holding only fakes of uname, id, dpkg and apt-get (each records its call) and the real grep."""
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    log = tmp_path / "calls.log"
    tools = {"uname": f"echo {system}", "id": f"echo {uid}"}
    if dpkg:
        tools["dpkg"] = "exit 1"  # reports the packages missing
        tools["apt-get"] = "exit 0" if apt_ok else "exit 100"
    for name, body in tools.items():
        (bin_dir / name).write_text(f'#!/bin/sh\necho "{name} $*" >> {log}\n{body}\n')
        (bin_dir / name).chmod(0o755)
    os.symlink(shutil.which("grep"), bin_dir / "grep")
    (tmp_path / "os-release").write_text(os_release)
    env = {"PATH": str(bin_dir), "OS_RELEASE": str(tmp_path / "os-release")}
    result = subprocess.run([shutil.which("sh"), str(SCRIPT)], env=env, capture_output=True, text=True, timeout=60)
    calls = log.read_text().splitlines() if log.exists() else []
    return result, [c for c in calls if c.startswith(("apt-get", "dpkg"))]


def test_root_on_debian_installs_mesa(tmp_path):
    result, calls = fake_system(tmp_path, system="Linux", uid=0, os_release=DEBIAN, dpkg=True)
    assert result.returncode == 0 and result.stdout == ""
    assert "apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri" in calls


def test_without_root_the_install_is_skipped_in_one_line(tmp_path):
    result, calls = fake_system(tmp_path, system="Linux", uid=1000, os_release=DEBIAN, dpkg=True)
    assert result.returncode == 0 and not any(c.startswith("apt-get") for c in calls)
    (line,) = result.stdout.splitlines()
    assert "needs root" in line and "sudo apt-get install libegl1 libegl-mesa0 libgl1-mesa-dri" in line


def test_a_system_without_dpkg_names_each_familys_packages(tmp_path):
    result, calls = fake_system(tmp_path, system="Linux", uid=0, os_release=FEDORA, dpkg=False)
    assert result.returncode == 0 and calls == []
    (line,) = result.stdout.splitlines()
    assert "dnf install mesa-libEGL" in line and "pacman -S mesa" in line and "MUJOCO_GL=osmesa" in line
    assert line.endswith(_deps.RENDER_HINT), "the set-up and a failed render name the same packages"


def test_macos_needs_no_system_package(tmp_path):
    result, calls = fake_system(tmp_path, system="Darwin", uid=501, os_release="", dpkg=False)
    assert result.returncode == 0 and result.stdout == "" and calls == []


def test_a_failed_apt_get_does_not_stop_the_python_install(tmp_path):
    result, _ = fake_system(tmp_path, system="Linux", uid=0, os_release=DEBIAN, dpkg=True, apt_ok=False)
    assert result.returncode == 0 and "could not install" in result.stdout


def test_make_setup_calls_the_script_and_no_package_manager_itself():
    result = subprocess.run(
        ["make", "-n", "-B", "setup", "VENV=/nonexistent"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert "scripts/render_packages.sh" in result.stdout and "apt-get" not in result.stdout


@pytest.mark.parametrize(
    ("system", "libraries", "expected"),
    [
        ("Darwin", {}, "cgl"),
        ("Windows", {}, "wgl"),
        ("Linux", {"EGL": "libEGL.so.1", "OSMesa": "libOSMesa.so.8"}, "egl"),
        ("Linux", {"OSMesa": "libOSMesa.so.8"}, "osmesa"),  # only OSMesa there: use it
        ("Linux", {}, "egl"),  # neither: EGL, whose error then says what to install
    ],
)
def test_the_gl_backend_follows_the_platform(system, libraries, expected):
    assert _deps.gl_backend(system, libraries.get) == expected


def test_a_users_mujoco_gl_wins(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert _deps.use_gl_backend() == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setattr(_deps.platform, "system", lambda: "Darwin")
    assert _deps.use_gl_backend() == "cgl" and os.environ["MUJOCO_GL"] == "cgl"


def test_a_backend_mujoco_refuses_is_one_clear_error(monkeypatch):
    real = _deps.importlib.import_module

    def refuse(name, *args, **kwargs):
        if name != "mujoco":
            return real(name, *args, **kwargs)
        raise RuntimeError("invalid value for environment variable MUJOCO_GL: bogus")

    monkeypatch.setattr(_deps.importlib, "import_module", refuse)
    with pytest.raises(RenderingError, match="MuJoCo cannot start .*unset MUJOCO_GL"):
        _deps.require("mujoco")


@pytest.mark.slow
def test_the_demo_falls_back_to_the_synthetic_sequence_when_rendering_fails(tmp_path):
    env = {**os.environ, "MUJOCO_GL": "bogus"}  # mujoco refuses it at import: no rendering at all
    result = subprocess.run(
        [sys.executable, "examples/demo.py", "--out", str(tmp_path), "--max-frames", "2", "--seq-frames", "3"],
        cwd=ROOT, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "no robot sequence (RenderingError: MuJoCo cannot start" in result.stdout
    assert "using a synthetic one" in result.stdout and (tmp_path / "overlay.png").is_file()
