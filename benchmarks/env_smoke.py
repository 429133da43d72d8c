"""GPU smoke run of the full env step (until tools/bench_env.py lands): graph capture, rate, NaN scan.

    python benchmarks/env_smoke.py 4096
"""
import statistics
import sys
import time

import torch
import warp as wp

from bimanual_newton import CurriculumConfig, EnvConfig, make_env

n = int(sys.argv[1]) if len(sys.argv) > 1 else 4096
env = make_env(n, device="cuda", config=EnvConfig(curriculum=CurriculumConfig(mode="fixed", objects_initial=8, objects_final=8)))
t0 = time.perf_counter(); obs = env.reset(); torch.cuda.synchronize(); print(f"reset {time.perf_counter() - t0:.3f} s", flush=True)
gen = torch.Generator(device="cuda").manual_seed(0)
actions = torch.rand((n, 8), device="cuda", generator=gen) * 2 - 1
for _ in range(3):
    env.step(actions)
torch.cuda.synchronize()
times = []
for _ in range(5):
    t0 = time.perf_counter()
    for _ in range(20):
        obs, r, te, tr, info = env.step(actions)
    torch.cuda.synchronize()
    times.append(time.perf_counter() - t0)
med = statistics.median(times)
print(f"env {n} worlds: {n * 20 / med:,.0f} control steps/s, {n * 20 * env.sim.config.substeps / med:,.0f} world-substeps/s "
      f"(spread {(max(times) - min(times)) / med:.1%}); finite obs {bool(torch.isfinite(obs.policy).all())}; "
      f"resets in last step {int((te | tr).sum())}; overflow worlds {len(env.sim.overflowed_worlds())}")
