#!/usr/bin/env bash
# Where the physics time goes at 4096 worlds (issue 2 target: 2M world-substeps/s), and a full env
# step smoke run. After `source .device/setup.sh`. Logs under $OUT.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
python benchmarks/env_smoke.py 4096 2>&1 | grep -v "^Module" | tee -a "$OUT/env_smoke.log"
run() { echo "== $*"; python -m tools.bench_sim --device cuda --num-envs 4096 --steps 10 --repeats 3 --out "$OUT/profile.jsonl" "$@" 2>&1 | grep -v "^Module" | tee -a "$OUT/profile.log" | grep -E "bench_sim|Error|error|Traceback" ; }
run --profile
run --objects 0
run --cone pyramidal --iterations 10 --constraints-per-world 1400
