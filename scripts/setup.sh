#!/usr/bin/env bash
# Set up NeuralMeshing in ./.venv: system library for open3d, pinned torch, the package.
# Idempotent: a second run only checks. Override the torch requirement with
# NM_TORCH_SPEC (e.g. a CUDA build on a GPU machine); the default pin is the CPU
# wheel where one is available to pip.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 10))' \
  || { echo "setup: Python >= 3.10 needed (found $("$PY" --version 2>&1))" >&2; exit 1; }

# open3d needs libusb-1.0 at import time on Linux.
if [ "$(uname -s)" = Linux ] && ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing libusb-1.0-0 (needed by open3d)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "setup: open3d needs libusb-1.0. Run: sudo apt-get install -y libusb-1.0-0" >&2
    exit 1
  fi
fi

# The report's test opens data/out/report.html in headless Chromium (scripts/test.sh asks).
if [ "${NM_SETUP_BROWSER:-0}" = 1 ] && ! command -v chromedriver >/dev/null; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing chromium + chromium-driver (the report's browser test)"
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq \
      chromium chromium-driver >/dev/null \
      || echo "setup: chromium not installed; the report's browser test will skip" >&2
  else
    echo "setup: no chromium-driver; the report's browser test will skip" \
         "(sudo apt-get install -y chromium chromium-driver)" >&2
  fi
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
VPY=.venv/bin/python
stamp=.venv/.nm-setup-$(cat pyproject.toml scripts/setup.sh | sha1sum | cut -c1-12)
if [ ! -f "$stamp" ]; then
  "$VPY" -m pip install -q --upgrade pip
  # torch first and pinned: an unpinned torch pulls a multi-GB CUDA build.
  "$VPY" -m pip install -q "${NM_TORCH_SPEC:-torch==2.13.0}"
  "$VPY" -m pip install -q -e ".[dev]"
  rm -f .venv/.nm-setup-*
  touch "$stamp"
fi
"$VPY" -c 'import open3d, pycolmap, cv2, torch' \
  || { echo "setup: imports failed, see above" >&2; exit 1; }
echo "setup: ok ($("$VPY" -c 'import torch; print("torch", torch.__version__)'))"
