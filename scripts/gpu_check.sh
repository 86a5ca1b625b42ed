#!/usr/bin/env bash
# The GPU check, for a GPU machine's image as it is (Python 3.12, a CUDA torch, lightning, transformers,
# safetensors, pyarrow; no network): installs the wheels of scripts/gpu_wheels.sh that the image lacks
# into a folder on PYTHONPATH, then runs tests/test_gpu.py and the engine's baseline, system and all
# rows on Alpamayo 1.5-10B-shaped random weights in bf16 (ms per stage beside the paper's Table 1,
# peak memory, CUDA graphs recorded; $OUT/gpu_bench.json, written after every row). Each part runs
# under its own time limit and the next part runs whatever the last one did; one summary line per
# part at the end. Sized for one 10-minute call; the memory check is a second:
#   bash scripts/gpu_wheels.sh    # here, once: gpu_wheels/ (a few MB)
#   bash scripts/gpu_check.sh                 # on the GPU machine, carrying gpu_wheels/
#   PARTS=memory bash scripts/gpu_check.sh    # the training steps' memory against the estimate
# PY: the image's python (default python3; never the checkout's .venv, built for another machine).
set -uo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
OUT=${OUT:-.}
WHEELS=${WHEELS:-gpu_wheels}
SITE=${SITE:-${TMPDIR:-/tmp}/flashdrive_gpu_site}
TEST_S=${TEST_S:-180}
BENCH_S=${BENCH_S:-360}
MEMORY_S=${MEMORY_S:-240}
# what to run after the wheels, device and imports: tests and bench fill one 10-minute call; the
# memory check is a second one (PARTS=memory bash scripts/gpu_check.sh)
PARTS=${PARTS:-tests bench}
mkdir -p "$OUT"
SUMMARY=()

part() {  # part NAME CMD...: run CMD, record one summary line, never stop the script
  local name=$1 start=$SECONDS rc
  shift
  echo "=== gpu_check: $name"
  "$@"
  rc=$?
  local how="ok"
  [ "$rc" -eq 0 ] || how="FAILED (exit $rc$([ "$rc" -eq 124 ] && echo ', time limit'))"
  SUMMARY+=("gpu_check: $name: $how in $((SECONDS - start)) s")
  echo "${SUMMARY[-1]}"  # now too: a call cut short keeps the lines of the parts it finished
  return 0
}

install_wheels() {  # the carried wheels whose distribution the image lacks, into $SITE
  local missing=() w dist
  for w in "$WHEELS"/*.whl; do
    [ -e "$w" ] || { echo "no wheels in $WHEELS: run scripts/gpu_wheels.sh and carry $WHEELS"; return 1; }
    dist=$(basename "$w" | cut -d- -f1)
    "$PY" -c 'import importlib.metadata as m, sys; m.version(sys.argv[1])' "$dist" 2>/dev/null || missing+=("$w")
  done
  echo "installing ${#missing[@]} wheels the image lacks into $SITE: ${missing[*]##*/}"
  [ "${#missing[@]}" -eq 0 ] && return 0
  if "$PY" -m pip --version >/dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --find-links "$WHEELS" --no-deps --target "$SITE" "${missing[@]}"
  else  # pure-Python wheels are zip files laid out as site-packages
    for w in "${missing[@]}"; do "$PY" -m zipfile -e "$w" "$SITE"; done
  fi
}

device() {
  "$PY" - <<'EOF'
import sys, torch
print("python", sys.version.split()[0], "| torch", torch.__version__, "| CUDA", torch.version.cuda)
if not torch.cuda.is_available():
    sys.exit("no CUDA device (torch.cuda.is_available() is False)")
p = torch.cuda.get_device_properties(0)
print(f"device: {p.name}, {p.total_memory / 2**30:.0f} GiB, sm_{p.major}{p.minor}")
EOF
}

imports() {  # the engine's and the benchmark's imports, nothing else (no data, logging or job stack)
  "$PY" -c 'import flashdrive_train.inference.engine, flashdrive_train.inference.scoring' &&
    (cd scripts && "$PY" -c 'import bench_engine')
}

export PYTHONPATH="$PWD:$SITE${PYTHONPATH:+:$PYTHONPATH}"
part "wheels" install_wheels
part "device" device
part "imports" imports
wants() { [[ " $PARTS " == *" $1 "* ]]; }
# only tests/test_gpu.py: --noconftest keeps the suite's conftest (data preparation, the job stack) out
wants tests && part "tests/test_gpu.py" timeout "$TEST_S" "$PY" -m pytest -q -p no:cacheprovider \
  --noconftest -m gpu tests/test_gpu.py
# one clip of 5 windows, 3 of them warm-up (compilation, CUDA-graph capture, the first full prefill);
# reduce-overhead: CUDA graphs without max-autotune's GEMM search, which alone outlasts the call
wants bench && part "bench (baseline, system, all)" timeout "$BENCH_S" "$PY" scripts/bench_engine.py \
  --model alpamayo1_5 --device cuda --dtype bfloat16 --rows baseline system all \
  --compile-mode reduce-overhead --steps 5 --warmup 3 --max-new-tokens 32 --repeats 1 \
  --json "$OUT/gpu_bench.json"
# the training steps' peak memory against describe's estimate (small and Alpamayo 1.5 shapes)
wants memory && part "memory estimate vs max_memory_allocated" timeout "$MEMORY_S" "$PY" \
  scripts/gpu_memory_check.py --json "$OUT/gpu_memory.json"
printf '%s\n' "${SUMMARY[@]}"
