#!/usr/bin/env bash
# The wheels scripts/gpu_check.sh installs on the GPU machine, whose image has Python 3.12, torch,
# lightning, transformers, safetensors and pyarrow but no network: the pure-Python packages the engine,
# its GPU tests and the benchmark import beyond those, at requirements.lock's versions, into gpu_wheels/
# (gitignored; `run`'s carry takes it along, 64 MiB in all with the working tree). gpu_check.sh installs
# only those the image lacks. Needs PyPI (run it here, not on the GPU machine).
#   bash scripts/gpu_wheels.sh        then: run(command="bash scripts/gpu_check.sh", carry=["gpu_wheels"])
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${DIR:-gpu_wheels}
PY=${PY:-python3}
# hydra-core / omegaconf: the config loaders (the benchmark's rows, the model presets); pytest and its
# dependencies: the GPU tests; rich and its dependencies: the progress bars (transformers' typer
# usually brings them)
WHEELS=(hydra-core omegaconf pytest iniconfig pluggy pygments rich markdown-it-py mdurl)
pin() { grep -i -m1 "^$1==" requirements.lock || { echo "gpu_wheels: $1 is not in requirements.lock" >&2; exit 1; }; }
PINS=()
for w in "${WHEELS[@]}"; do PINS+=("$(pin "$w")"); done
rm -rf "$DIR" && mkdir -p "$DIR"
"$PY" -m pip download -q --only-binary=:all: --python-version 3.12 --platform manylinux2014_x86_64 \
  --implementation py --no-deps -d "$DIR" "${PINS[@]}"
# omegaconf's antlr4 runtime (4.9.*) is published as a source archive only: built here into a pure wheel
"$PY" -m pip wheel -q --no-deps -w "$DIR" "$(pin antlr4-python3-runtime)"
ls -1 "$DIR"
bytes=$(du -cb "$DIR"/*.whl | tail -1 | cut -f1)
echo "gpu_wheels: $(ls "$DIR"/*.whl | wc -l) wheels, $((bytes / 1024)) KiB in $DIR"
if [ "$bytes" -gt $((48 * 1024 * 1024)) ]; then  # the working tree travels in the same 64 MiB
  echo "gpu_wheels: over 48 MiB: too much to carry beside the working tree" >&2
  exit 1
fi
