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
import json
import statistics
import time
from dataclasses import asdict, replace

import numpy as np
import warp as wp

from bimanual_newton.sim import SimConfig, SolverHealth, Simulation, resolve_device
from scenes.panda import PandaConfig
from scenes.scene import SceneConfig, build_scene, resting_block_poses


def make_sim(num_worlds: int, objects: int, device: str, sim_cfg: SimConfig, scene_cfg: SceneConfig) -> Simulation:
    """A simulation of ``num_worlds`` worlds with ``objects`` blocks resting on the tables."""
    sim = Simulation(build_scene(num_worlds, scene_cfg, device), sim_cfg)
    sim.place_blocks(resting_block_poses(scene_cfg, objects))
    return sim


def time_steps(sim: Simulation, steps: int, repeats: int, warmup: int) -> list[float]:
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


def kernel_profile(sim: Simulation, steps: int, top: int = 15) -> list[tuple[str, float, int]]:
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


def health_fields(health: SolverHealth, cfg: SimConfig, num_worlds: int) -> dict:
    """Result fields of a :class:`SolverHealth`: overflows, iteration limits, peak buffer use."""
    return {
        "overflow_worlds": len(health.overflow),
        "overflow_bits": int(np.bitwise_or.reduce(list(health.overflow.values()) or [0])),
        "unconverged_worlds": health.unconverged_worlds,
        "peak_rows_per_world": health.peak_rows,
        "rows_capacity": cfg.constraints_per_world,
        "peak_contacts_per_world_mean": health.peak_contacts / num_worlds,
        "contacts_capacity": cfg.contacts_per_world,
    }


def append_result(path: str | None, result: dict):
    """Append ``result`` as one JSON line to ``path`` (``--out``), if given."""
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(result) + "\n")


def health_line(r: dict) -> str:
    return (f"overflow worlds={r['overflow_worlds']} (bits {r['overflow_bits']:#x}), iteration-limit worlds="
            f"{r['unconverged_worlds']}, peak rows {r['peak_rows_per_world']}/{r['rows_capacity']} per world, "
            f"peak contacts {r['peak_contacts_per_world_mean']:.1f}/{r['contacts_capacity']} per world")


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


def add_timing_args(p: argparse.ArgumentParser):
    """The options every benchmark shares: device, sizes, blocks, timing."""
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda if available)")
    p.add_argument("--num-envs", default="1024,4096,8192", help="comma-separated world counts")
    p.add_argument("--objects", type=int, default=8, help="active blocks per world")
    p.add_argument("--steps", type=int, default=20, help="control steps per timed run")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--warmup", type=int, default=3)


SIM_OPTIONS = {  # --option: (SimConfig field, type)
    "--cone": ("cone", str),
    "--box-collider": ("box_collider", str),
    "--iterations": ("solver_iterations", int),
    "--ls-iterations": ("ls_iterations", int),
    "--tolerance": ("tolerance", float),
    "--ls-tolerance": ("ls_tolerance", float),
    "--constraints-per-world": ("constraints_per_world", int),
    "--contacts-per-world": ("contacts_per_world", int),
    "--substeps": ("substeps", int),
    "--dt": ("dt", float),
}


def add_sim_args(p: argparse.ArgumentParser):
    """Physics settings (``SimConfig`` fields) that every benchmark can override."""
    defaults = SimConfig()
    for option, (name, kind) in SIM_OPTIONS.items():
        p.add_argument(option, type=kind, default=getattr(defaults, name), help=f"SimConfig.{name}")


def sim_config(args: argparse.Namespace) -> SimConfig:
    """The ``SimConfig`` of the parsed :func:`add_sim_args` options (validated by SimConfig)."""
    values = {name: getattr(args, option[2:].replace("-", "_")) for option, (name, _) in SIM_OPTIONS.items()}
    try:
        return replace(SimConfig(), **values)
    except ValueError as e:
        raise SystemExit(str(e)) from None


def world_counts(text: str) -> list[int]:
    """``--num-envs`` "1024,4096" -> [1024, 4096]; every entry >= 1."""
    try:
        sizes = [int(s) for s in text.split(",") if s.strip()]
    except ValueError:
        raise SystemExit(f"--num-envs must be comma-separated integers, got {text!r}") from None
    if not sizes or any(s < 1 for s in sizes):
        raise SystemExit(f"--num-envs entries must be >= 1, got {text!r}")
    return sizes


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_timing_args(p)
    add_sim_args(p)
    p.add_argument("--link-collisions", action="store_true", help="collide arm links too (slower)")
    p.add_argument("--profile", action="store_true", help="also print per-kernel GPU time (CUDA only)")
    p.add_argument("--out", default=None, help="append JSON lines here")
    args = p.parse_args(argv)
    args.device = resolve_device(args.device)
    sim_cfg = sim_config(args)
    scene_cfg = SceneConfig(panda=PandaConfig(link_collisions=args.link_collisions))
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
