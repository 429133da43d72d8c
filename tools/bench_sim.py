"""Physics throughput of the two-Panda scene: world-substeps/s and control steps/s.

Builds N worlds with ``--objects`` blocks resting on the tables, captures the control step's
substep loop in a CUDA graph (GPU), warms up, then times ``--repeats`` runs of ``--steps``
control steps and reports the median. Success: a table per N, no capacity overflow, no NaN.
Results are appended as JSON lines to ``--out`` when given.

    python -m tools.bench_sim --device cuda --num-envs 1024,4096,8192
    python -m tools.bench_sim --device cpu --num-envs 2 --steps 2 --repeats 2
    python -m tools.bench_sim --device cuda --num-envs 4096 --cone pyramidal --iterations 10
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import asdict

import numpy as np
import warp as wp

from bimanual_newton.cli import (
    ArgumentParser, check_device, check_timing_args, one_line_errors, add_scene_args, add_sim_args, add_timing_args, append_result, configure_warp, health_fields, health_line, scene_config,
    sim_config, world_counts,
)
from bimanual_newton.config import SimConfig
from bimanual_newton.sim import Simulation, resolve_device
from bimanual_newton.timing import kernel_profile, time_steps
from scenes.config import SceneConfig
from scenes.scene import build_scene, resting_block_poses


def make_sim(num_worlds: int, objects: int, device: str, sim_cfg: SimConfig, scene_cfg: SceneConfig) -> Simulation:
    """A simulation of ``num_worlds`` worlds with ``objects`` blocks resting on the tables."""
    sim = Simulation(build_scene(num_worlds, scene_cfg, device), sim_cfg)
    sim.place_blocks(resting_block_poses(scene_cfg, objects))
    return sim


def bench(num_worlds: int, args, sim_cfg: SimConfig, scene_cfg: SceneConfig) -> dict:
    t0 = time.perf_counter()
    sim = make_sim(num_worlds, args.objects, args.device, sim_cfg, scene_cfg)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    times = time_steps(sim, args.steps, args.repeats, args.warmup)
    total_s = time.perf_counter() - t0
    median = statistics.median(times)
    q = sim.state_0.joint_q.numpy()
    health = sim.read_health()
    result = {
        "device": wp.get_device(sim.device).name,
        "num_worlds": num_worlds,
        "objects": args.objects,
        "world_substeps_per_s": num_worlds * sim_cfg.substeps * args.steps / median,
        "control_steps_per_s": num_worlds * args.steps / median,
        "median_s": median,
        "spread": (max(times) - min(times)) / median,
        "build_s": build_s,
        "warmup_and_timing_s": total_s,
        "nan": bool(np.isnan(q).any()),
        **health_fields(health, sim_cfg, num_worlds),
        "cuda_graph": sim.use_graph,
        "sim": asdict(sim_cfg),
        "link_collisions": scene_cfg.panda.link_collisions,
    }
    if args.profile and wp.get_device(sim.device).is_cuda:
        result["profile_ms_per_control_step"] = kernel_profile(sim, 2)
        total = sum(ms for _, ms, _ in result["profile_ms_per_control_step"])
        print(f"[bench_sim]   top kernels (ms per control step of {num_worlds} worlds, top total {total:.2f} ms):")
        for name, ms, n in result["profile_ms_per_control_step"]:
            print(f"[bench_sim]     {ms:8.3f} ms  x{n:<4d} {name}")
    if wp.get_device(sim.device).is_cuda:
        result["gpu_mem_gb"] = wp.get_mempool_used_mem_current(sim.device) / 1e9 if hasattr(wp, "get_mempool_used_mem_current") else None
    return result


def main(argv=None):
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_timing_args(p)
    add_sim_args(p)
    add_scene_args(p)
    p.add_argument("--profile", action="store_true", help="also print per-kernel GPU time (CUDA only)")
    p.add_argument("--out", default=None, help="append JSON lines here")
    args = p.parse_args(argv)
    configure_warp(args)
    with one_line_errors(p.prog):
        args.device = resolve_device(check_device(args.device))
    check_timing_args(args)
    sim_cfg = sim_config(args)
    scene_cfg = scene_config(args)
    sizes = world_counts(args.num_envs)
    rows = []
    for n in sizes:
        print(f"[bench_sim] {n} worlds, {args.objects} blocks, {sim_cfg.cone}/{sim_cfg.solver_iterations} it ...", flush=True)
        r = bench(n, args, sim_cfg, scene_cfg)
        rows.append(r)
        print(f"[bench_sim]   {r['world_substeps_per_s']:,.0f} world-substeps/s, {r['control_steps_per_s']:,.0f} "
              f"control steps/s (spread {r['spread']:.1%}, nan={r['nan']})", flush=True)
        print(f"[bench_sim]   {health_line(r)}", flush=True)
        append_result(args.out, r)
    print("\n| device | worlds | blocks | cone/iters | world-substeps/s | control steps/s | nan | overflow |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['device']} | {r['num_worlds']} | {r['objects']} | {r['sim']['cone']}/{r['sim']['solver_iterations']} | "
              f"{r['world_substeps_per_s']:,.0f} | {r['control_steps_per_s']:,.0f} | {r['nan']} | {r['overflow_worlds']} |")


if __name__ == "__main__":
    main()
