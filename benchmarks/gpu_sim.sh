#!/usr/bin/env bash
# Physics benchmarks for the GPU machine (issue 2). Run after `source .device/setup.sh`.
# Writes JSON lines and logs under $OUT. Usage: bash benchmarks/gpu_sim.sh [quick]
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
run() { echo "== $*"; python -m tools.bench_sim --device cuda --out "$OUT/bench_sim.jsonl" "$@" 2>&1 | grep -v "^Module" | tee -a "$OUT/bench_sim.log" | grep -E "bench_sim|Error|error|Traceback" ; }
run --num-envs 1024,4096,8192 --steps 10 --repeats 5
run --num-envs 4096 --steps 10 --repeats 5 --cone pyramidal --iterations 10
run --num-envs 4096 --steps 10 --repeats 5 --iterations 10 --ls-iterations 10
run --num-envs 4096 --steps 10 --repeats 5 --link-collisions on
