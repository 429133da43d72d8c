"""Timing helpers of the benchmarks: repeated runs of anything with ``.step()`` and ``.device``."""

from __future__ import annotations

import time

import warp as wp


def time_steps(sim, steps: int, repeats: int, warmup: int) -> list[float]:
    """Wall seconds of ``steps`` control steps, ``repeats`` times, after ``warmup`` steps."""
    for _ in range(warmup):
        sim.step()
    wp.synchronize_device(sim.device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            sim.step()
        wp.synchronize_device(sim.device)
        times.append(time.perf_counter() - t0)
    return times


def kernel_profile(sim, steps: int, top: int = 15) -> list[tuple[str, float, int]]:
    """Per-kernel GPU time over ``steps`` control steps of plain launches: (name, ms/step, launches/step)."""
    wp.synchronize_device(sim.device)
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    for _ in range(steps):
        sim.simulate()
    wp.synchronize_device(sim.device)
    results = wp.timing_end()
    totals: dict[str, list[float]] = {}
    for r in results:
        entry = totals.setdefault(r.name, [0.0, 0])
        entry[0] += r.elapsed
        entry[1] += 1
    rows = sorted(((name, ms / steps, n // steps) for name, (ms, n) in totals.items()), key=lambda t: -t[1])
    return rows[:top]
