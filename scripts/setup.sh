#!/usr/bin/env bash
# Set up vision-mscp on a fresh Debian machine: the Debian packages for offscreen rendering,
# a virtual environment at .venv, the CPU build of torch 2.13.0, then the project (editable).
# Safe to run again: it skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."

DEB_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)
missing=()
for p in "${DEB_PACKAGES[@]}"; do
  dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "setup: installing Debian packages: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv with $($PYTHON --version)"
  "$PYTHON" -m venv .venv
fi
# torch first and pinned: 2.13.0 (CPU) installs from local disk; an unpinned torch pulls a CUDA build.
if ! .venv/bin/python -c "import torch" >/dev/null 2>&1; then
  echo "setup: installing torch==2.13.0"
  .venv/bin/pip install -q --disable-pip-version-check torch==2.13.0
fi
echo "setup: installing vision-mscp (editable) with its dependencies"
.venv/bin/pip install -q --disable-pip-version-check -e ".[dev]"
echo "setup: done ($(.venv/bin/python -c 'import torch, vision_mscp; print("vision-mscp", vision_mscp.__version__, "torch", torch.__version__)'))"
