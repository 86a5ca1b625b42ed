#!/usr/bin/env bash
# Set up a virtual environment with flashdrive_train and its test dependencies.
# Installs the CPU build of torch first when none is present (a bare `torch` requirement would pull a
# multi-GB CUDA build); on a GPU cluster, install your CUDA torch first or set TORCH_SPEC.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
PY="$VENV/bin/python"
"$PY" -m pip install -q --upgrade pip
if ! "$PY" -c "import torch" 2>/dev/null; then
  "$PY" -m pip install -q "${TORCH_SPEC:-torch==2.13.0}"
fi
"$PY" -m pip install -q -e ".[dev]"
echo "installed flashdrive_train into $VENV"
