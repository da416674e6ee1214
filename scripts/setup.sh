#!/usr/bin/env bash
# Create the virtual environment and install fovden with everything it needs.
# Idempotent: re-running only installs what is missing.
set -euo pipefail
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}
# `setup.sh --test` (what `make test` runs) also installs what only the tests need: the viewer's
# web server (the 'view' extra) and Debian's chromium + chromium-driver for tests/test_view_browser.py.
MODE=${1:-}
EXTRAS=all
if [ "$MODE" = --test ]; then EXTRAS=all,view; fi

# Mitsuba's LLVM backend needs Debian's libllvm19 (the system's older LLVM crashes it).
if [ ! -e /usr/lib/x86_64-linux-gnu/libLLVM-19.so ] && [ ! -e /usr/lib/x86_64-linux-gnu/libLLVM-19.so.1 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing libllvm19 for Mitsuba's LLVM backend"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libllvm19) \
      || echo "[setup] warning: libllvm19 could not be installed; Mitsuba falls back to scalar_rgb (slow)"
  else
    echo "[setup] note: libllvm19 missing and not root; Mitsuba falls back to scalar_rgb (slow)"
  fi
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null 2>&1 || true
# torch 2.13.0 is the CPU build this machine installs from local disk; users with CUDA keep theirs.
if ! "$VENV/bin/python" -c "import torch" >/dev/null 2>&1; then
  "$VENV/bin/python" -m pip install -q "torch==2.13.0"
fi
"$VENV/bin/python" -m pip install -q -e ".[$EXTRAS]"
if [ "$MODE" = --test ] && ! { command -v chromium && command -v chromedriver; } >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "[setup] installing chromium + chromium-driver for the browser tests"
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium chromium-driver >/dev/null) \
      || echo "[setup] warning: chromium could not be installed; tests/test_view_browser.py will skip"
  else
    echo "[setup] note: chromium / chromedriver missing and not root; tests/test_view_browser.py will skip"
  fi
fi
# Build the fused CPU kernels once (30-60 s; cached under ~/.cache/torch_extensions). A failure
# is not fatal: inference then runs on the PyTorch path and says so.
"$VENV/bin/python" -c "from fovden import kernels; print('[setup] fused CPU kernels:', kernels.status())" || true
touch "$VENV/.installed"
if [ "$MODE" = --test ]; then touch "$VENV/.installed-test"; fi
echo "[setup] ready: $VENV"
