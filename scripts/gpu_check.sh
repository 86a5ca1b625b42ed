#!/usr/bin/env bash
# The GPU check, sized to fit 8 minutes on one card: the GPU tests (-m gpu), then the
# engine's rows on Alpamayo 1.5-10B-shaped random weights in bf16 on CUDA, printing ms per stage beside
# the paper's Table 1 (scripts/bench_engine.py's PAPER_MS). Writes $OUT/gpu_bench.json (OUT: default .).
#   bash scripts/gpu_check.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=${OUT:-.}
"$PY" -c 'import sys, torch; sys.exit(0 if torch.cuda.is_available() else "gpu_check: no CUDA device (torch.cuda.is_available() is False)")'
"$PY" -c 'import torch; print("device:", torch.cuda.get_device_name(0), "| torch", torch.__version__)'
timeout 180 "$PY" -m pytest -q -m gpu tests
# one clip of 6 windows, 3 of them warm-up (CUDA-graph capture); every eval row, and all with int8
# weights (torchao 0.18 has no W4A8 kernel: the paper's W4A8 row cannot be timed through it)
timeout 330 "$PY" scripts/bench_engine.py --model alpamayo1_5 --device cuda --dtype bfloat16 \
  --steps 6 --warmup 3 --max-new-tokens 64 --quant int8 --json "$OUT/gpu_bench.json"
