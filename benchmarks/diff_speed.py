"""Gradient of a differentiable rollout (``bimanual_newton.diff``): forward + backward vs forward alone.

Times ``DiffRollout.forward(record=False)`` (the rollout's launches, no tape) and
``forward() + backward()`` (recorded on a ``wp.Tape``, then the adjoint pass) of a 16-step,
20-substep rollout of random actions, as medians over ``--repeats`` after one warm-up (which
also compiles). Prints one JSON line per measurement, and appends them to ``--out``. Memory: the
rollout keeps every substep's state and (private matrices) the solver's matrices, ~97 KB per
world per physics step with gradients, so ~31 GB at 1024 worlds x 320 steps (``--shared-matrices``:
~4 KB, approximate adjoints):

    python -m benchmarks.diff_speed --device cuda --num-worlds 1024 --out diff_speed.jsonl
    python -m benchmarks.diff_speed --device cpu --num-worlds 2 --steps 2 --repeats 2   # smoke run
    python -m benchmarks.diff_speed --device cuda --num-worlds 1024 --shared-matrices   # approximate adjoints, less memory
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import warp as wp

from bimanual_newton.diff import DiffConfig, DiffRollout


def _timed(fn, device, repeats: int) -> list[float]:
    fn()  # warm-up: kernel compilation, first allocations
    wp.synchronize_device(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append(time.perf_counter() - start)
    return times


def _used_memory(device) -> int | None:
    get = getattr(wp, "get_mempool_used_mem_high", None)
    if get is None or not wp.get_device(device).is_cuda:
        return None
    return int(get(device))


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default="cuda")
    parser.add_argument("--num-worlds", type=int, default=1024)
    parser.add_argument("--steps", type=int, default=16)
    parser.add_argument("--substeps", type=int, default=DiffConfig.substeps)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--shared-matrices", action="store_true", help="DiffConfig.private_matrices off")
    parser.add_argument("--out", default=None, help="append the JSON lines to this file")
    args = parser.parse_args(argv)
    config = DiffConfig(steps=args.steps, substeps=args.substeps, private_matrices=not args.shared_matrices)
    build_start = time.perf_counter()
    rollout = DiffRollout(args.num_worlds, args.device, config)
    build_s = time.perf_counter() - build_start
    rng = np.random.default_rng(0)
    rollout.set_tcp_goals(rollout.start_tcp + rng.uniform(-0.05, 0.05, rollout.start_tcp.shape))
    rollout.actions.assign(rng.uniform(-0.5, 0.5, rollout.actions.shape).astype(np.float32))
    device = rollout.device

    def forward_backward():
        rollout.forward()
        rollout.backward()

    forward = _timed(lambda: rollout.forward(record=False), device, args.repeats)
    both = _timed(forward_backward, device, args.repeats)
    common = dict(device=str(wp.get_device(device)), device_name=wp.get_device(device).name,
                  num_worlds=args.num_worlds, steps=args.steps, substeps=args.substeps,
                  physics_steps=args.steps * args.substeps, private_matrices=config.private_matrices,
                  repeats=args.repeats, build_s=round(build_s, 3))
    rows = [
        dict(what="forward", median_s=statistics.median(forward), times_s=forward, **common),
        dict(what="forward_backward", median_s=statistics.median(both), times_s=both,
             ratio_to_forward=statistics.median(both) / statistics.median(forward),
             mempool_high_bytes=_used_memory(device), **common),
    ]
    finite = bool(np.isfinite(rollout.actions.grad.numpy()).all())
    rows[1]["gradient_finite"] = finite
    for row in rows:
        line = json.dumps(row)
        print(line)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")


if __name__ == "__main__":
    main()
