#!/usr/bin/env bash
# One entry point that sets everything up, then runs a job.
#
#   bash scripts/run.sh demo [args]   # the built-in synthetic-scene demo (python -m monomvsnet.demo)
#   bash scripts/run.sh test [args]   # lint + the CPU test suite (what CI runs)
#
# Set-up, done once and skipped when already satisfied:
#   * Python environment: the active virtualenv/conda env if there is one, else ./.venv, created
#     with --system-site-packages so that a torch you already have is reused, never replaced.
#   * torch, only if none is importable: a CPU build that lies on this machine's disk
#     (pip's find-links) when there is one; else the CPU wheel index on a machine without an
#     NVIDIA GPU; else the default (CUDA) build.
#   * The Debian library libusb-1.0-0 that Open3D needs, when missing and apt-get can install it.
#   * This package with its dev extra (pip install -e ".[dev]").
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

job="${1:-}"
[[ $# -gt 0 ]] && shift
case "$job" in
  demo|test) ;;
  *) echo "usage: bash scripts/run.sh {demo|test} [args...]" >&2; exit 2 ;;
esac

log() { echo "[setup] $*" >&2; }

if [[ -n "${VIRTUAL_ENV:-}" || -n "${CONDA_PREFIX:-}" ]]; then
  PY=python
else
  if [[ ! -x .venv/bin/python ]]; then
    log "creating .venv (with access to system site-packages)"
    "${PYTHON:-python3}" -m venv --system-site-packages .venv
  fi
  PY=.venv/bin/python
fi
PIP=("$PY" -m pip --disable-pip-version-check -q)

if ! "$PY" -c "import torch" 2>/dev/null; then
  tmp=$(mktemp -d)
  if "${PIP[@]}" download --no-deps --no-index -d "$tmp" torch==2.13.0 >/dev/null 2>&1 \
      && ls "$tmp" | grep -q '+cpu'; then
    log "installing the CPU build of torch 2.13.0 found on this machine"
    "${PIP[@]}" install torch==2.13.0
  elif ! command -v nvidia-smi >/dev/null 2>&1; then
    log "no NVIDIA GPU: installing torch from the CPU wheel index"
    "${PIP[@]}" install torch --index-url https://download.pytorch.org/whl/cpu
  else
    log "installing torch (default build)"
    "${PIP[@]}" install torch
  fi
  rm -rf "$tmp"
fi

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so'; then
  if command -v apt-get >/dev/null 2>&1 && [[ $(id -u) -eq 0 ]]; then
    log "installing libusb-1.0-0 (needed by Open3D)"
    apt-get install -y -qq libusb-1.0-0 >/dev/null 2>&1 \
      || { apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq libusb-1.0-0 >/dev/null; }
  else
    log "warning: libusb-1.0 is missing and cannot be installed here; Open3D may fail to import" \
        "(Debian/Ubuntu: sudo apt-get install libusb-1.0-0)"
  fi
fi

stamp=".venv-installed-$(sha1sum pyproject.toml | cut -c1-12)"
if [[ "$PY" == ".venv/bin/python" && -f ".venv/$stamp" ]] && "$PY" -c "import monomvsnet" 2>/dev/null; then
  :
else
  log "installing monomvsnet and its dependencies"
  "${PIP[@]}" install -e ".[dev]"
  [[ "$PY" == ".venv/bin/python" ]] && touch ".venv/$stamp"
fi

case "$job" in
  demo) exec "$PY" -m monomvsnet.demo "$@" ;;
  test)
    "$PY" -m ruff check .
    exec "$PY" -m pytest -q "$@"
    ;;
esac
