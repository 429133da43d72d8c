#!/usr/bin/env bash
# GPU runs of this session's issues, after `source .device/setup.sh`. Logs and JSON lines under $OUT.
# Usage: bash benchmarks/gpu_session.sh [house|speed|train_bg|watch|expert_curriculum|table2|refactor|experts|experts_quick|sacspeed|toy|core|one|mini|diff|sac|learn|overlap|soak|finetune|redesign|options]
#   refactor: env step at 4096 x 8 blocks, the pre-refactor tree (.before/, a `git archive` of the
#             commit before issue 9, carried in) against .after/ (another archive) or this tree,
#             interleaved twice on one card;
#             both with link collisions off (the old default), then this tree with them on, and the
#             bare physics with and without link collisions.
#   experts:  the scripted expert over 4096 episodes with link collisions on: 1 block local, 1 block
#             handover at 0.30 m, 2 / 4 / 8 blocks mixed (side by side: only success rates count);
#             EXPERT_ARGS pass through (e.g. EXPERT_ARGS="--arm-drive ramp").
set -u
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
mode=${1:-refactor}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
quiet() { grep -v "^Module" | tee -a "$1"; }
envb() { timeout 300 python -m tools.bench_env --device cuda --num-envs 4096 --steps 10 --repeats 3 "$@" 2>&1 | quiet "$OUT/bench_env.log" | grep -E "bench_env|Error|error|Traceback|^\|" ; }
# Issue 11's runs, shared by the modes below. sac_speed TIMEOUT ARGS...: updates/s at batch 4096 (eager, bf16).
sac_speed() { local t=$1; shift; timeout "$t" python -m benchmarks.sac_speed --device cuda "$@" --variants eager bf16 \
  --out "$OUT/sac_speed.jsonl" 2>&1 | grep -v "^Module" | tail -3; }
# toy_at_scale TIMEOUT MINUTES LOG_EVERY LINES: the toy at 4096 worlds (object relabelling), with evaluations.
toy_at_scale() { timeout "$1" python -m train.sac --env toy --device cuda --num-envs 4096 --max-minutes "$2" \
  --eval-every 100 --log-every "$3" --log-dir /tmp/toy_object 2>&1 | grep -v "^Module" | tee "$OUT/toy_object.log" | tail -"$4"
  cp /tmp/toy_object/metrics.jsonl "$OUT/toy_object_metrics.jsonl"; }
# sim_training TIMEOUT MINUTES LINES [ARGS...]: the real env's training run at 4096 worlds into /tmp/$RUN (RUN
# default sac; log $OUT/$RUN.log, metrics $OUT/${RUN}_metrics.jsonl; SAC_ARGS appended).
sim_training() { local t=$1 minutes=$2 lines=$3 run=${RUN:-sac}; shift 3; timeout "$t" python -m train.sac --device cuda \
  --num-envs 4096 --max-minutes "$minutes" --log-dir /tmp/$run --log-every 20 "$@" ${SAC_ARGS:-} 2>&1 | grep -v "^Module" \
  | tee "$OUT/$run.log" | tail -"$lines"
  cp /tmp/$run/metrics.jsonl "$OUT/${run}_metrics.jsonl"; }
if [ "$mode" = "refactor" ]; then
  for round in 1 2; do
    echo "== round $round: before (pre-refactor tree, link collisions off by its default)"
    (cd .before && envb --out "$OUT/before.jsonl")
    echo "== round $round: after (.after/ if carried, else this tree; --link-collisions off)"
    if [ -d .after ]; then (cd .after && envb --link-collisions off --out "$OUT/after.jsonl"); else envb --link-collisions off --out "$OUT/after.jsonl"; fi
  done
  echo "== after, link collisions on (the new default)"
  envb --link-collisions on --out "$OUT/after_collisions.jsonl"
  for lc in off on; do
    echo "== bench_sim 4096 x 8, link collisions $lc"
    timeout 300 python -m tools.bench_sim --device cuda --num-envs 4096 --steps 10 --repeats 3 --link-collisions $lc \
      --out "$OUT/sim.jsonl" 2>&1 | quiet "$OUT/bench_sim.log" | grep -E "bench_sim|Error|Traceback"
  done
fi
if [ "$mode" = "redesign" ]; then
  # Issue 24: env step at 4096 worlds x 8 blocks, the tree before the redesign (.before/: `git archive 29a58d4`,
  # carried in) against this tree, same defaults (link collisions on in both), interleaved twice on one card;
  # then the differentiable rollout's forward vs forward + backward at 1024 worlds (this tree).
  [ -d .before ] || { echo "carry .before/ (git archive 29a58d4 | tar -x -C .before)"; exit 1; }
  for round in 1 2; do
    echo "== round $round: before (29a58d4)"; (cd .before && envb --out "$OUT/before.jsonl")
    echo "== round $round: after (this tree)"; envb --out "$OUT/after.jsonl"
  done
  timeout 200 python -m benchmarks.diff_speed --device cuda --num-worlds 1024 --repeats 3 \
    --out "$OUT/diff_speed.jsonl" 2>&1 | grep -v "^Module" | tail -6
fi
if [ "$mode" = "options" ]; then
  # Issue 20 item 2 and issue 23 item 3: what the opt-in env options cost at 4096 worlds x 8 blocks, on one card:
  # default, an IK per substep (ActionConfig.substep_ik), the finger force measurement (SafetyConfig), interleaved.
  for round in 1 2; do
    for flags in "" "--substep-ik" "--safety"; do echo "== round $round: bench_env ${flags:-default}"; envb $flags --out "$OUT/options.jsonl"; done
  done
fi
# expert TIMEOUT NAME ARGS...: the scripted expert over 4096 episodes into $OUT/demo_NAME.log (EXPERT_ARGS appended);
# expert_report NAME...: the summary lines of those logs.
expert() { local t=$1 name=$2; shift 2; timeout "$t" python -m tools.demo --device cuda --num-envs 4096 --quiet "$@" \
  ${EXPERT_ARGS:-} > "$OUT/demo_$name.log" 2>&1; }
expert_report() { for n in "$@"; do echo "== demo $n"; grep -v "^Module" "$OUT/demo_$n.log" | tail -4; done; }
if [ "$mode" = "experts" ]; then
  expert 520 local1 --task local --objects 1 --gap 0.10 &
  expert 520 handover1 --task handover --objects 1 --gap 0.30 &
  expert 520 mixed2 --task mixed --objects 2 &
  expert 520 mixed4 --task mixed --objects 4 &
  wait
  expert 520 mixed8 --task mixed --objects 8
  expert_report local1 handover1 mixed2 mixed4 mixed8
fi
if [ "$mode" = "experts_quick" ]; then
  # ~4 minutes with the first compile: 1 block local, 1 block handover at 0.30 m and 8 blocks mixed,
  # side by side (link collisions on; EXPERT_ARGS pass through).
  expert 300 local1 --task local --objects 1 --gap 0.10 &
  expert 300 handover1 --task handover --objects 1 --gap 0.30 &
  expert 300 mixed8 --task mixed --objects 8 &
  wait
  expert_report local1 handover1 mixed8
fi
if [ "$mode" = "sacspeed" ]; then
  # Issue 11 item 7: learner updates/s at batch 4096 per speed option (toy-filled replay, 8 tokens).
  for sym in both none; do
    timeout 280 python -m benchmarks.sac_speed --device cuda --symmetry $sym --variants ${SAC_VARIANTS:-eager bf16 fused compile} \
      --out "$OUT/sac_speed.jsonl" 2>&1 | grep -v "^Module" | tail -8
  done
fi
if [ "$mode" = "toy" ]; then
  # Issue 11: the learner at scale on the toy task (1 block, gap 0.30, opposite 0.8), TOY_MINUTES each mode.
  for relabel in ${TOY_RELABEL:-object none}; do
    timeout 300 python -m train.sac --env toy --device cuda --num-envs 4096 --max-minutes "${TOY_MINUTES:-2}" \
      --relabel $relabel --eval-every 100 --log-every 100 --log-dir /tmp/toy_$relabel ${TOY_ARGS:-} 2>&1 \
      | grep -v "^Module" | tee "$OUT/toy_$relabel.log" | tail -15
    cp /tmp/toy_$relabel/metrics.jsonl "$OUT/toy_${relabel}_metrics.jsonl"
  done
fi
if [ "$mode" = "core" ]; then
  # One call for the learner's must-shows when device time is short: the real env's training run
  # first (its first steps compile the solver; a later `sac` call resumes it), then update speed
  # (eager / bf16) and the toy at scale (object relabelling).
  sim_training ${SIM_TIMEOUT:-300} "${SAC_MINUTES:-3}" 20
  sac_speed 120 --updates 100
  toy_at_scale 150 2 100 8
fi
if [ "$mode" = "mini" ]; then
  # ~4 minutes: updates/s at batch 4096 (eager, bf16) and the toy at scale (no Warp compile needed).
  sac_speed 100 --updates 60 --warmup 10
  toy_at_scale 110 ${TOY_MINUTES:-1.4} 50 6
fi
if [ "$mode" = "one" ]; then
  # Everything of issue 11 that fits one call of ~8 minutes (device time left for a single call):
  # updates/s at batch 4096 (eager, bf16), the toy at scale, then the sim's training run (compiles first).
  sac_speed 110 --updates 100
  toy_at_scale 120 1.5 100 6
  sim_training ${SIM_TIMEOUT:-240} "${SAC_MINUTES:-3.3}" 14
fi
if [ "$mode" = "diff" ]; then
  # Issue 12: gradient of a 16-step rollout at 1024 worlds, forward vs forward + backward.
  timeout 400 python -m benchmarks.diff_speed --device cuda --num-worlds 1024 --repeats 3 \
    --out "$OUT/diff_speed.jsonl" 2>&1 | grep -v "^Module" | tail -6
fi
if [ "$mode" = "sac" ]; then
  # Issue 11: training at 4096 envs; the progress line carries env steps/s, updates/s, success, curricula.
  # SAC_MINUTES (default 7) and SAC_ARGS pass through; resumes from /tmp/sac/checkpoint.pt when present.
  resume=""; [ -f /tmp/sac/checkpoint.pt ] && resume="--resume /tmp/sac/checkpoint.pt"
  sim_training 580 "${SAC_MINUTES:-7}" 60 $resume
  ls -la /tmp/sac
fi
if [ "$mode" = "learn" ]; then
  # Issue 21, first GPU call: updates/s per update variant (toy-filled replay, no Warp compile), then
  # the real env's training at 4096 worlds with UPI updates per iteration (batch 4096: replay ratio = UPI).
  timeout 200 python -m benchmarks.sac_speed --device cuda --updates 100 --warmup 10 \
    --variants ${SAC_VARIANTS:-eager bf16+fused cuda_graph cuda_graph+bf16+fused compile} --out "$OUT/sac_speed.jsonl" 2>&1 | grep -v "^Module" | tail -5
  sim_training ${SIM_TIMEOUT:-380} "${SAC_MINUTES:-4}" 40 --updates-per-iteration ${UPI:-32}
fi
if [ "$mode" = "speed" ]; then
  # Issue 27, call 2: updates/s and TFLOP/s at batch 4096 with 1, 2 and 8 active blocks of 8 slots: the
  # learner before issue 27 (fp32-all: eager fp32, every slot) against the active slots only, TF32, graphs, bf16.
  timeout 330 python -m benchmarks.sac_speed --device cuda --updates ${SPEED_UPDATES:-60} --warmup 6 --active 1 2 8 \
    --variants ${SAC_VARIANTS:-fp32-all cuda_graph cuda_graph+matmul cuda_graph+bf16+fused cuda_graph+bf16+fused+matmul} --out "$OUT/sac_speed.jsonl" 2>&1 \
    | grep -v "^Module" | python -c "import json,sys
for line in sys.stdin:
    try: r = json.loads(line)
    except ValueError: print(line.rstrip()); continue
    print(r.get('variant'), 'active', r.get('active'), 'slots', r.get('slots_run'), r.get('updates_per_s'), 'upd/s',
          r.get('tflop_per_s'), 'TFLOP/s', r.get('tflop_per_update'), 'TFLOP/upd', r.get('error', ''))"
fi
if [ "$mode" = "train_bg" ]; then
  # Issue 27: one continuous training run at 4096 worlds in its own session (it outlives this call while the
  # machine is held); later calls `bash benchmarks/gpu_session.sh watch`. TRAIN_MINUTES, SAC_ARGS pass through.
  rm -rf /tmp/sac; mkdir -p /tmp/sac
  setsid nohup python -m train.sac --device cuda --num-envs 4096 --max-minutes "${TRAIN_MINUTES:-11}" --log-dir /tmp/sac \
    --log-every 25 --eval-every ${EVAL_EVERY:-150} --eval-objects 1 --eval-gap 0.30 --eval-opposite 0.8 \
    ${SAC_ARGS:-} > /tmp/sac.log 2>&1 < /dev/null &
  sleep ${WATCH_S:-60}; grep -v "^Module" /tmp/sac.log | tail -20
fi
if [ "$mode" = "climb_finish" ]; then
  # Issue 35: after train_bg's run ended: Table II of best.pt at 1-2 blocks (gap 0.30, 1024 episodes per stratum),
  # the curves, and the run's portable checkpoint (parts <= 15 MiB) under $OUT for a later session's --resume.
  timeout ${EVAL_S:-300} python -m train.evaluate /tmp/sac/best.pt --device cuda --num-envs 4096 --episodes 1024 \
    --gap 0.30 --objects 1,2 --max-minutes ${EVAL_MINUTES:-4} --out /tmp/eval 2>&1 | grep -v "^Module" | tail -25
  [ -f /tmp/eval/table2.md ] && cp /tmp/eval/table2.md "$OUT/table2.md"
  python -m train.portable /tmp/sac/checkpoint.pt "$OUT/portable" 2>&1 | tail -2
  cp /tmp/sac.log "$OUT/sac.log"; cp /tmp/sac/metrics.jsonl "$OUT/sac_metrics.jsonl"
  python -m tools.plot_training /tmp/sac --out "$OUT/sac_curves.png" 2>&1 | tail -1
fi
if [ "$mode" = "watch" ]; then
  # Issue 27: wait WATCH_S seconds (the machine stays held), then the training log and metrics under $OUT.
  sleep ${WATCH_S:-540}; grep -v "^Module" /tmp/sac.log | tail -${WATCH_LINES:-30}
  cp /tmp/sac.log "$OUT/sac.log"; [ -f /tmp/sac/metrics.jsonl ] && cp /tmp/sac/metrics.jsonl "$OUT/sac_metrics.jsonl"
  # The curves now, while the machine is held (the last run's log did not survive the machine).
  [ -f /tmp/sac/metrics.jsonl ] && python -m tools.plot_training /tmp/sac --out "$OUT/sac_curves.png" 2>&1 | tail -1
  # Issue 35: the latest checkpoint as a portable one (parts <= 15 MiB), in case the machine goes before the end.
  [ -f /tmp/sac/checkpoint.pt ] && [ -n "${PORTABLE:-}" ] && python -m train.portable /tmp/sac/checkpoint.pt "$OUT/portable" 2>&1 | tail -1
  nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv
fi
if [ "$mode" = "expert_curriculum" ]; then
  # Issue 29: the scripted expert as the policy of a training-style run at 4096 worlds drives the curricula from
  # 1 block at gap 0.10 towards 8 blocks at 0.30 (a line per 30 s; JSON lines and the PNG under $OUT).
  timeout 580 python -m benchmarks.expert_curriculum --device cuda --num-envs 4096 --max-minutes "${EC_MINUTES:-8.5}" \
    --out "$OUT/expert_curriculum.jsonl" --png "$OUT/expert_curriculum.png" 2>&1 | grep -v "^Module" | tail -25
fi
if [ "$mode" = "table2" ]; then
  # Issue 29: Table II of the scripted expert at gap 0.30, TABLE_OBJECTS blocks per call (e.g. 1,2,3 then 4,5 then 6
  # then 7 then 8: each call must fit 10 minutes; 4 blocks took ~70 s at 4096 worlds, 8 take longest).
  timeout 560 python -m train.evaluate --expert --device cuda --num-envs 4096 --episodes 1024 --gap 0.30 \
    --objects "${TABLE_OBJECTS:-1,2,3}" --out "$OUT/table2_${TABLE_OBJECTS:-1,2,3}" 2>&1 | grep -v "^Module" | tail -30
fi
if [ "$mode" = "overlap" ]; then
  # Issue 21 item 3: the env's share of an iteration while training at 4096 worlds (default update budget; the
  # progress lines carry env / learner ms), then the same run with --overlap-collection (the env steps on a side
  # stream beside the updates; the lines carry the overlapped iteration ms). Keep it if env steps/s rise.
  for name in sequential overlap; do
    flag=""; [ "$name" = overlap ] && flag="--overlap-collection"
    RUN=overlap_$name sim_training ${OVERLAP_TIMEOUT:-270} "${OVERLAP_MINUTES:-1.5}" 6 $flag
  done
fi
if [ "$mode" = "soak" ]; then
  # Issue 23 item 8: random actions, then the scripted expert, at 4096 worlds x 8 blocks, up to 100M env steps
  # or SOAK_MINUTES (default 8.5, build included; SIGTERM from the timeout still writes the report);
  # SOAK_ARGS pass through (e.g. SOAK_ARGS="--phases expert"). JSON line in $OUT/soak.jsonl.
  timeout -s TERM 585 python -m benchmarks.soak --device cuda --num-envs 4096 --objects 8 --env-steps 100_000_000 \
    --max-minutes "${SOAK_MINUTES:-8.5}" --allow-faults --out "$OUT/soak.jsonl" ${SOAK_ARGS:-} 2>&1 | grep -v "^Module" \
    | tee "$OUT/soak.log" | grep -E "^\[soak\]|error|Error|Traceback"
  tail -1 "$OUT/soak.jsonl" 2>/dev/null | python -c "import json,sys; r=json.loads(sys.stdin.read()); print({k: r[k] for k in ('env_steps','env_steps_per_s','stopped_by','episodes_ended','faulted_worlds','overflow_worlds','unconverged_worlds','peak_rows_per_world','memory_start','memory_end')})"
fi
if [ "$mode" = "finetune" ]; then
  # Issue 23 item 3: safety-constrained fine-tuning from the trained checkpoint of `learn`/`sac` (/tmp/sac), FT_MINUTES
  # (default 4) at 4096 worlds into /tmp/sac/finetune (resumes there); the progress lines carry the share of
  # world-steps with a finger pressing past the limit (safety/over_force_share in the metrics). Then success
  # before and after, 1 block at 0.30 m, with train.evaluate (the fine-tuned checkpoint evaluates in its safe env).
  [ -f /tmp/sac/checkpoint.pt ] || { echo "no /tmp/sac/checkpoint.pt: run the learn or sac mode first"; exit 1; }
  start="--init-from /tmp/sac/checkpoint.pt --safety"; [ -f /tmp/sac/finetune/checkpoint.pt ] && start="--resume /tmp/sac/finetune/checkpoint.pt"
  timeout 420 python -m train.sac --device cuda --num-envs 4096 --max-minutes "${FT_MINUTES:-4}" --log-every 20 \
    --eval-every 0 $start ${FT_ARGS:-} 2>&1 | grep -v "^Module" | tee "$OUT/finetune.log" | tail -30
  cp /tmp/sac/finetune/metrics.jsonl "$OUT/finetune_metrics.jsonl"
  for c in /tmp/sac/checkpoint.pt /tmp/sac/finetune/checkpoint.pt; do
    timeout 150 python -m train.evaluate "$c" --device cuda --num-envs 1024 --episodes 1024 --objects 1 --gap 0.30 \
      --max-minutes 2 --safety --out "$OUT/eval_$(basename "$(dirname "$c")")" 2>&1 | grep -v "^Module" | tail -5
  done
fi
if [ "$mode" = "house" ]; then
  # Issue 38: the rebuilt runner (built once by build_runner, a frozen RunConfig) on CUDA: a short sim
  # run with overlapped collection, periodic evaluation and demos, a resume of it, and the CUDA tests.
  # On a fresh machine the kernel compile, the first reset and the demos take most of the first run's time.
  timeout 380 python -m train.sac --device cuda --num-envs 1024 --max-iterations 60 --log-every 20 --eval-every 30 \
    --overlap-collection --log-dir /tmp/house 2>&1 | grep -v "^Module" | tee "$OUT/house.log" | tail -8
  timeout 150 python -m train.sac --device cuda --resume /tmp/house/checkpoint.pt --max-iterations 80 --log-every 20 \
    --log-dir /tmp/house 2>&1 | grep -v "^Module" | tee -a "$OUT/house.log" | tail -6
  cp /tmp/house/metrics.jsonl "$OUT/house_metrics.jsonl"
  if python3 -c "import pytest" 2>/dev/null; then timeout 50 python3 -m pytest -q -p no:cacheprovider tests/test_gpu.py 2>&1 | tail -4; fi
fi
