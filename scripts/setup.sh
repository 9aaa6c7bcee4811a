#!/usr/bin/env bash
# Set up vision-mscp: the Debian packages for offscreen rendering, a virtual environment at .venv,
# torch, then the project (editable, with the dev tools). Safe to run again: it skips what is there.
#
#   bash scripts/setup.sh                                     # Debian, CPU: torch==2.13.0 (what CI tests)
#   TORCH_INDEX_URL=https://download.pytorch.org/whl/cu124 bash scripts/setup.sh   # torch from that index
#   PYTHON=/path/to/python bash scripts/setup.sh              # .venv from that Python; a torch it has is kept
#
# Without apt-get (or as a user without sudo) the Debian step is skipped with a message. A torch already
# importable in .venv, or in PYTHON (then .venv sees PYTHON's packages: --system-site-packages), is kept.
# TORCH_VERSION pins the torch to install (default 2.13.0; with TORCH_INDEX_URL, the index's newest).
set -euo pipefail

DEB_PACKAGES=(libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6)
TESTED_TORCH=2.13.0

# Install the missing Debian packages with apt-get, or say in one line why that step is skipped.
install_debian_packages() {
  if ! command -v apt-get >/dev/null 2>&1 || ! command -v dpkg >/dev/null 2>&1; then
    echo "setup: no apt-get here: skipping the Debian packages (${DEB_PACKAGES[*]}: offscreen MuJoCo needs EGL or OSMesa)"
    return 0
  fi
  local missing=() p sudo=""
  for p in "${DEB_PACKAGES[@]}"; do
    dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p")
  done
  [ ${#missing[@]} -gt 0 ] || return 0
  if [ "$(id -u)" -ne 0 ]; then
    if ! command -v sudo >/dev/null 2>&1; then
      echo "setup: not root and no sudo: skipping the Debian packages ${missing[*]} (install them as root for offscreen MuJoCo)"
      return 0
    fi
    sudo="sudo"
  fi
  echo "setup: installing Debian packages: ${missing[*]}"
  $sudo apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
}

# The torch version importable by Python $1 (status 1 when none is).
torch_version() {
  "$1" -c "import torch; print(torch.__version__)" 2>/dev/null
}

# The extra flags of `python -m venv` for Python $1: see its packages when it already has a torch.
venv_flags() {
  if torch_version "$1" >/dev/null; then echo "--system-site-packages"; fi
}

# pip's arguments for installing torch: TORCH_INDEX_URL's build, else the tested CPU version.
torch_pip_args() {
  if [ -n "${TORCH_INDEX_URL:-}" ]; then
    echo "torch${TORCH_VERSION:+==$TORCH_VERSION} --index-url $TORCH_INDEX_URL"
  else
    echo "torch==${TORCH_VERSION:-$TESTED_TORCH}"
  fi
}

main() {
  cd "$(dirname "${BASH_SOURCE[0]}")/.."
  install_debian_packages

  local python="${PYTHON:-python3}" flags have
  if [ ! -x .venv/bin/python ]; then
    flags="$(venv_flags "$python")"
    echo "setup: creating .venv with $("$python" --version)${flags:+ ($flags: keeping its torch $(torch_version "$python"))}"
    # shellcheck disable=SC2086  # flags is empty or one word
    "$python" -m venv $flags .venv
  fi
  # torch before the project: an unpinned torch from PyPI pulls a CUDA build of several GB.
  if have="$(torch_version .venv/bin/python)"; then
    echo "setup: keeping torch $have"
  else
    echo "setup: installing $(torch_pip_args)"
    # shellcheck disable=SC2046  # the arguments are words
    .venv/bin/pip install -q --disable-pip-version-check $(torch_pip_args)
  fi
  echo "setup: installing vision-mscp (editable) with its dependencies"
  .venv/bin/pip install -q --disable-pip-version-check -e ".[dev]"
  echo "setup: done ($(.venv/bin/python -c 'import torch, vision_mscp; print("vision-mscp", vision_mscp.__version__, "torch", torch.__version__)'))"
}

if [ "${BASH_SOURCE[0]}" = "$0" ]; then
  main "$@"
fi
