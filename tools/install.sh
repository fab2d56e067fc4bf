#!/usr/bin/env bash
# Install companion and everything its tests need into ./.venv, from this repository's files only.
#   bash tools/install.sh            # product + simulator + ONNX + eval + test tools, system packages if root
# Environment: PYTHON (default python3), COMPANION_NO_APT=1 to skip the Debian packages.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}

# Debian packages used by the tests: systemd-analyze (unit check), Chromium + driver (live-view test).
if [ "${COMPANION_NO_APT:-0}" != "1" ] && [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
  need=()
  command -v systemd-analyze >/dev/null || need+=(systemd)
  [ -x /usr/bin/chromium ] || need+=(chromium)
  [ -x /usr/bin/chromedriver ] || need+=(chromium-driver)
  if [ ${#need[@]} -gt 0 ]; then
    echo "install.sh: apt-get install ${need[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}" >/dev/null
  fi
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
PIP="quiet .venv/bin/python -m pip"
# pip warns once per package about this machine's extra local indexes: keep the log readable.
quiet() { "$@" 2>&1 | { grep -v "is ignored: it is neither a file nor a directory" || true; }; return "${PIPESTATUS[0]}"; }
# torch==2.13.0 (CPU) is pinned in pyproject.toml: an unpinned torch would pull a CUDA build.
# Every extra of pyproject.toml: the README's commands use them all (eval: companion eval's progress bar);
# tests/test_install.py keeps this list equal to pyproject's.
$PIP install -q -e ".[dev,sim,onnx,eval]"

# CSRT / KCF (peers of `companion eval`) live only in opencv-contrib, which installs the same cv2
# package as opencv-python-headless: make contrib, at the same version, the one cv2 of this venv.
ver=$(.venv/bin/python -c "import importlib.metadata as m; print(m.version('opencv-python-headless'))" 2>/dev/null || true)
if [ -n "$ver" ]; then
  $PIP uninstall -q -y opencv-python-headless opencv-contrib-python-headless
  $PIP install -q --no-deps "opencv-contrib-python-headless==$ver"
fi
.venv/bin/python -c "import cv2; cv2.TrackerCSRT_create; print('install.sh: cv2', cv2.__version__, '(contrib) ok')"
