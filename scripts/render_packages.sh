#!/bin/sh
# Mesa's software OpenGL, for headless MuJoCo rendering (the robot extra only). Installed where that
# can be done unasked: as root on a Debian-family Linux. Elsewhere one line says what was skipped and
# what rendering then needs; the set-up goes on either way (nothing else needs these packages).
# OS_RELEASE may name another os-release file (the tests fake the system with it and with PATH).
set -u
DEBS="libegl1 libegl-mesa0 libgl1-mesa-dri"
OS_RELEASE="${OS_RELEASE:-/etc/os-release}"
# NEEDS is rsp_zoo.envs._deps.RENDER_HINT, what a failed render says (tests/test_setup.py keeps them equal).
NEEDS="Debian/Ubuntu: apt-get install $DEBS; Fedora: dnf install mesa-libEGL mesa-dri-drivers; Arch: pacman -S mesa; or MUJOCO_GL=osmesa where OSMesa is installed"

case "$(uname -s)" in
  Darwin) exit 0 ;;  # MuJoCo renders through macOS's own OpenGL (MUJOCO_GL=cgl): nothing to install
  Linux) ;;
  *) echo "setup: skipped Mesa's EGL on $(uname -s); robot rendering needs an OpenGL that MuJoCo can use off-screen"; exit 0 ;;
esac

if command -v dpkg >/dev/null 2>&1 && dpkg -s $DEBS >/dev/null 2>&1; then
  exit 0  # already installed
fi
if ! grep -qiE '^ID(_LIKE)?=.*(debian|ubuntu)' "$OS_RELEASE" 2>/dev/null || ! command -v apt-get >/dev/null 2>&1; then
  echo "setup: skipped Mesa's EGL (not a Debian-family system); robot rendering then needs $NEEDS"
  exit 0
fi
if [ "$(id -u)" != 0 ]; then
  echo "setup: skipped Mesa's EGL (installing it needs root); robot rendering then needs: sudo apt-get install $DEBS (or MUJOCO_GL=osmesa with OSMesa)"
  exit 0
fi
if ! { apt-get update && apt-get install -y --no-install-recommends $DEBS; } >/dev/null; then
  echo "setup: apt-get could not install $DEBS; robot rendering needs them (or MUJOCO_GL=osmesa with OSMesa)"
fi
exit 0
