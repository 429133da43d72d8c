#!/usr/bin/env bash
# Full env step vs bare physics (issue 3) and where the physics time goes at 4096 worlds (issue 2
# target: 2M world-substeps/s). After `source .device/setup.sh`. Logs and JSON lines under $OUT.
# Usage: bash benchmarks/gpu_profile.sh [min|profile|more|envmore|owed|owed2|experts|all]
#   min: env step at 4096 only; profile (default): baseline physics, env step and kernel profiles
#   at 4096, smaller buffers, pyramidal with its overflow bits; more: expert over 4096 episodes, env
#   at 1024/8192, CCD box collider, blocks 0; envmore: physics and env at 4096, then more; owed: the
#   env's own part, iteration caps 20 and 10 against the default 6 under motion, CCD vs primitive
#   in one call; owed2: env at 1024/8192, env and physics pyramidal, 0 blocks; experts: the expert
#   over 4096 episodes for 3-7 blocks, one process per block count side by side (the GPU is shared,
#   so only success rates count from this mode, not rollout times), then 8 blocks alone.
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
mode=${1:-profile}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
quiet() { grep -v "^Module" | tee -a "$1"; }
envb() { echo "== bench_env $*"; timeout 300 python -m tools.bench_env --device cuda --out "$OUT/bench_env.jsonl" "$@" 2>&1 | quiet "$OUT/bench_env.log" | grep -E "bench_env|Error|error|Traceback|^\|" ; }
simb() { echo "== bench_sim $*"; timeout 300 python -m tools.bench_sim --device cuda --num-envs 4096 --steps 10 --repeats 3 --out "$OUT/profile.jsonl" "$@" 2>&1 | quiet "$OUT/profile.log" | grep -E "bench_sim|Error|error|Traceback" ; }
demo() { echo "== demo $*"; timeout 300 python -m tools.demo --device cuda --num-envs 4096 --quiet "$@" 2>&1 | quiet "$OUT/demo.log" | tail -4; }
if [ "$mode" = "min" ]; then envb --num-envs 4096 --steps 5 --repeats 3; exit 0; fi
if [ "$mode" = "profile" ] || [ "$mode" = "all" ]; then
  simb --repeats 5
  envb --num-envs 4096 --steps 10 --repeats 3 --profile
  simb --profile
  simb --constraints-per-world 320 --contacts-per-world 96
  simb --cone pyramidal --iterations 10
fi
if [ "$mode" = "owed" ]; then  # env's own part, iteration caps, CCD vs primitive (measured 2026-12-14)
  envb --num-envs 4096 --steps 10 --repeats 3
  for it in 20 10; do envb --num-envs 4096 --steps 10 --repeats 3 --iterations $it; done
  envb --num-envs 4096 --steps 10 --repeats 3 --iterations 10 --ls-iterations 10
  envb --num-envs 4096 --steps 10 --repeats 3 --cone pyramidal --iterations 10
  simb --box-collider ccd; simb --box-collider primitive; simb --cone pyramidal --iterations 10
fi
if [ "$mode" = "owed2" ]; then  # not yet measured (the expert by block count is mode experts)
  envb --num-envs 1024,8192 --steps 10 --repeats 3
  envb --num-envs 4096 --steps 10 --repeats 3 --cone pyramidal --iterations 10
  simb --objects 0; simb --cone pyramidal --iterations 10
fi
if [ "$mode" = "experts" ]; then
  for n in 7 6 5 4 3; do
    timeout 520 python -m tools.demo --device cuda --num-envs 4096 --quiet --task mixed --objects $n \
      > "$OUT/demo_$n.log" 2>&1 &
  done
  wait
  for n in 3 4 5 6 7; do echo "== demo $n blocks"; grep -v "^Module" "$OUT/demo_$n.log" | tail -4; done
  demo --task mixed --objects 8
fi
if [ "$mode" = "envmore" ]; then simb; envb --num-envs 4096 --steps 10 --repeats 3 --profile; fi
if [ "$mode" = "more" ] || [ "$mode" = "envmore" ] || [ "$mode" = "all" ]; then
  demo --task local --objects 1; demo --task handover --objects 1 --gap 0.30
  envb --num-envs 1024,8192 --steps 10 --repeats 3
  for n in 2 4 8; do demo --task mixed --objects $n; done
  simb --box-collider ccd; simb --objects 0
fi
exit 0
