#!/usr/bin/env bash
# Full env step vs bare physics (issue 3) and where the physics time goes at 4096 worlds (issue 2
# target: 2M world-substeps/s). After `source .device/setup.sh`. Logs and JSON lines under $OUT.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
envb() { echo "== bench_env $*"; python -m tools.bench_env --device cuda --out "$OUT/bench_env.jsonl" "$@" 2>&1 | grep -v "^Module" | tee -a "$OUT/bench_env.log" | grep -E "bench_env|Error|error|Traceback|^\|" ; }
simb() { echo "== bench_sim $*"; python -m tools.bench_sim --device cuda --num-envs 4096 --steps 10 --repeats 3 --out "$OUT/profile.jsonl" "$@" 2>&1 | grep -v "^Module" | tee -a "$OUT/profile.log" | grep -E "bench_sim|Error|error|Traceback" ; }
if [ "${1:-}" = "min" ]; then envb --num-envs 4096 --steps 5 --repeats 3; exit 0; fi
envb --num-envs 4096 --steps 10 --repeats 3 --profile
simb --profile
demo() { echo "== demo $*"; python -m tools.demo --device cuda --num-envs 4096 --quiet "$@" 2>&1 | grep -v "^Module" | tee -a "$OUT/demo.log" | tail -4; }
[ "${1:-}" = "more" ] && {
  simb --objects 0; envb --num-envs 1024,8192 --steps 10 --repeats 3
  demo --task local --objects 1; demo --task handover --objects 1 --gap 0.30
  for n in 2 4 8; do demo --task mixed --objects $n; done
}
exit 0
