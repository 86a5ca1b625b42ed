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
# z-lab's DFlash package: the tests load our drafter exports with its model class. Its release pins
# datasets/tqdm/requests to exact versions that would downgrade ours, and it needs only torch and
# transformers (both installed above), so it goes in without its pins.
"$PY" -m pip install -q --no-deps "dflash==0.1.0"
echo "installed flashdrive_train into $VENV"
