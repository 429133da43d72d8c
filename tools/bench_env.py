"""Env throughput: control steps/s of the full env step against the bare physics of the same scene.

For each N: builds a ``BimanualEnv`` whose curriculum is fixed at ``--objects`` blocks (8 by default,
the scene's 8 slots all in play), times ``env.reset()``, then warms up and times ``--repeats`` runs of
``--steps`` env steps (random actions in [-1, 1], drawn on the device before timing; on CUDA the env
captures its whole step in one CUDA graph on its first step), each run followed by ``--steps`` steps
of the bare physics of the same scene and state (``Simulation.step``: the substep loop alone, in its
own CUDA graph), both timed by ``bimanual_newton.timing.time_steps``. Reports the medians: control steps/s
of both, the ratio env / physics, the time of one ``env.reset()``, and the env's own part: the
step without its substeps (``EnvOwnStepper``, its own graph), timed last, as a share of the env step
(target: under 10 %). The wall ratio also counts harder physics: the env's random targets keep the
arms moving, while the bare physics replays hold the last targets and need fewer solver iterations.
``--profile`` (CUDA) adds per-kernel GPU time of one env step and of the physics alone, as plain
launches. Results are appended as JSON lines to ``--out`` when given.

Success: a table row per N, no NaN, no capacity overflow, the env's own part under 10 % on CUDA.

    python -m tools.bench_env --device cuda --num-envs 1024,4096,8192
    python -m tools.bench_env --device cuda --num-envs 4096 --profile --out bench_env.jsonl
    python -m tools.bench_env --device cpu --num-envs 2 --steps 2 --repeats 2
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import asdict
from types import SimpleNamespace

import numpy as np
import torch
import warp as wp

from bimanual_newton import ActionConfig, BimanualEnv, CurriculumConfig, EnvConfig, make_env, resolve_device
from bimanual_newton.cli import (
    ArgumentParser, add_scene_args, add_sim_args, add_timing_args, append_result, check_device,
    check_timing_args, configure_warp, health_fields, health_line, one_line_errors, scene_config, sim_config,
    tool_config, world_counts,
)
from bimanual_newton.config import SafetyConfig
from bimanual_newton.config_flags import add_config_flags
from bimanual_newton.timing import kernel_profile, time_steps

ALIASES = {"--substep-ik": "action.substep_ik", "--safety": "safety.enabled"}
"""Switches of ``--action.substep-ik on`` (an IK solve every substep) and ``--safety.enabled on``
(finger contact forces measured every step)."""
ACTION_POOL = 16
"""Distinct random action batches cycled through while timing."""


class EnvStepper:
    """``env.step`` with pre-drawn random actions, shaped for ``timing.time_steps`` (``.step()``, ``.device``)."""

    def __init__(self, env: BimanualEnv, seed: int):
        self.env = env
        self.device = env.sim.device
        gen = torch.Generator(device=env.torch_device).manual_seed(seed)
        shape = (ACTION_POOL, env.num_envs, env.num_actions)
        self.actions = torch.rand(shape, generator=gen, device=env.torch_device) * 2.0 - 1.0
        self.count = 0

    def step(self):
        self.env.step(self.actions[self.count % ACTION_POOL])
        self.count += 1


class EnvOwnStepper:
    """The env's step without the physics substeps (actions, IK, task, observations, resets,
    curriculum), one CUDA graph per call on CUDA: what the env adds to the physics."""

    def __init__(self, env: BimanualEnv):
        self.env, self.device, self.graph = env, env.sim.device, None

    def step(self):
        env = self.env
        with env._scoped_stream():
            if not env.use_graph:
                env._step_body(physics=False)
                return
            if self.graph is None:
                with wp.ScopedCapture(device=self.device, stream=env._stream) as capture:
                    env._step_body(physics=False)
                self.graph = capture.graph
            wp.capture_launch(self.graph, stream=env._stream)


def time_resets(env: BimanualEnv, repeats: int) -> list[float]:
    """Wall seconds of one ``env.reset()`` (all worlds), ``repeats`` times, after one untimed reset."""
    env.reset()
    wp.synchronize_device(env.sim.device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        env.reset()
        wp.synchronize_device(env.sim.device)
        times.append(time.perf_counter() - t0)
    return times


def print_profile(label: str, rows: list[tuple[str, float, int]], top: int = 15) -> float:
    total = sum(ms for _, ms, _ in rows)
    print(f"[bench_env]   {label}: {total:.3f} ms of kernels per control step; top {top}:")
    for name, ms, n in rows[:top]:
        print(f"[bench_env]     {ms:8.3f} ms  x{n:<4d} {name}")
    return total


def bench(num_worlds: int, args) -> dict:
    cfg = EnvConfig(curriculum=CurriculumConfig(mode="fixed", objects_initial=args.objects, objects_final=args.objects),
                    sim=sim_config(args), scene=scene_config(args),
                    action=tool_config(args, "action", ActionConfig, ALIASES),
                    safety=tool_config(args, "safety", SafetyConfig, ALIASES), seed=args.seed)
    t0 = time.perf_counter()
    env = make_env(num_worlds, device=args.device, config=cfg)
    build_s = time.perf_counter() - t0
    dev = env.sim.device
    reset_times = time_resets(env, args.repeats)
    objects = env.info["num_objects"].cpu()
    if not bool((objects == args.objects).all()):
        raise RuntimeError(f"expected {args.objects} active blocks in every world, got {objects.unique().tolist()}")

    stepper = EnvStepper(env, args.seed)
    sim = env.sim
    t0 = time.perf_counter()
    time_steps(stepper, 1, 0, args.warmup)  # warm-up; the env captures its graph on the first step
    sim.use_graph = sim.config.use_cuda_graph and wp.get_device(dev).is_cuda
    time_steps(sim, 1, 0, args.warmup)  # the physics' own graph
    env_times, physics_times = [], []
    for _ in range(args.repeats):  # interleaved, so both see similar states
        env_times += time_steps(stepper, args.steps, 1, 0)
        physics_times += time_steps(sim, args.steps, 1, 0)
    sim.use_graph = False  # the env drives the physics again
    # Last: without physics the worlds stand still (and time out), which would change the runs above.
    own_times = time_steps(EnvOwnStepper(env), args.steps, args.repeats, args.warmup)
    total_s = time.perf_counter() - t0

    env_s = statistics.median(env_times) / args.steps
    physics_s = statistics.median(physics_times) / args.steps
    own_s = statistics.median(own_times) / args.steps
    q = sim.state_0.joint_q.numpy()
    obs = env.obs_buf.policy.numpy()
    result = {
        "device": wp.get_device(dev).name,
        "num_worlds": num_worlds,
        "objects": args.objects,
        "substep_ik": cfg.action.substep_ik,
        "safety": cfg.safety.enabled,
        "env_control_steps_per_s": num_worlds / env_s,
        "physics_control_steps_per_s": num_worlds / physics_s,
        "env_step_ms": 1e3 * env_s,
        "physics_step_ms": 1e3 * physics_s,
        "ratio": env_s / physics_s,
        "overhead_pct": 100.0 * (env_s / physics_s - 1.0),
        "env_own_step_ms": 1e3 * own_s,
        "env_own_pct_of_env_step": 100.0 * own_s / env_s,
        "reset_ms": 1e3 * statistics.median(reset_times),
        "env_spread": (max(env_times) - min(env_times)) / statistics.median(env_times),
        "physics_spread": (max(physics_times) - min(physics_times)) / statistics.median(physics_times),
        "steps": args.steps,
        "repeats": args.repeats,
        "build_s": build_s,
        "warmup_and_timing_s": total_s,
        "nan": bool(np.isnan(q).any() or np.isnan(obs).any()),
        **health_fields(sim.read_health(), sim.config, num_worlds),
        "env_cuda_graph": env.use_graph,
        "physics_cuda_graph": sim._graph is not None,
        "sim": asdict(sim.config),
    }
    if args.profile and wp.get_device(dev).is_cuda:
        # Plain launches of the env's step body (what its graph replays) and of the physics alone.
        stepper, env.use_graph = EnvStepper(env, args.seed), False
        env_rows = kernel_profile(SimpleNamespace(device=dev, simulate=stepper.step), 2, top=10**9)
        env.use_graph = True
        physics_rows = kernel_profile(sim, 2, top=10**9)
        env_ms = print_profile("env step", env_rows)
        physics_ms = print_profile("physics", physics_rows, top=5)
        print(f"[bench_env]   kernels outside the physics: {env_ms - physics_ms:.3f} ms per control step")
        result["profile_env_ms_per_control_step"] = env_rows[:25]
        result["profile_env_kernel_ms"] = env_ms
        result["profile_physics_kernel_ms"] = physics_ms
    if wp.get_device(dev).is_cuda and hasattr(wp, "get_mempool_used_mem_current"):
        result["gpu_mem_gb"] = wp.get_mempool_used_mem_current(dev) / 1e9
    return result


def main(argv=None):
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_timing_args(p)
    add_sim_args(p)
    p.add_argument("--seed", type=int, default=EnvConfig.seed, help="EnvConfig.seed")
    add_scene_args(p)
    add_config_flags(p, {"action": ActionConfig, "safety": SafetyConfig}, ALIASES, switches=tuple(ALIASES))
    p.add_argument("--profile", action="store_true", help="also print per-kernel GPU time (CUDA only)")
    p.add_argument("--out", default=None, help="append JSON lines here")
    args = p.parse_args(argv)
    configure_warp(args)
    with one_line_errors(p.prog):
        args.device = resolve_device(check_device(args.device))
    check_timing_args(args, min_objects=1)
    sizes = world_counts(args.num_envs)
    rows = []
    for n in sizes:
        print(f"[bench_env] {n} worlds, {args.objects} blocks ...", flush=True)
        r = bench(n, args)
        rows.append(r)
        print(f"[bench_env]   env {r['env_control_steps_per_s']:,.0f} control steps/s, physics "
              f"{r['physics_control_steps_per_s']:,.0f}; env/physics {r['ratio']:.3f} (wall "
              f"overhead {r['overhead_pct']:.1f} %), reset {r['reset_ms']:.1f} ms (spread {r['env_spread']:.1%} / "
              f"{r['physics_spread']:.1%}, nan={r['nan']})", flush=True)
        print(f"[bench_env]   the env's own part (step without the substeps): {r['env_own_step_ms']:.3f} ms = "
              f"{r['env_own_pct_of_env_step']:.1f} % of the env step", flush=True)
        print(f"[bench_env]   {health_line(r)}", flush=True)
        append_result(args.out, r)
    print("\n| device | worlds | blocks | env steps/s | physics steps/s | env/physics | env's own part | reset | nan "
          "| overflow |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['device']} | {r['num_worlds']} | {r['objects']} | {r['env_control_steps_per_s']:,.0f} | "
              f"{r['physics_control_steps_per_s']:,.0f} | {r['ratio']:.3f} | {r['env_own_pct_of_env_step']:.1f} % | "
              f"{r['reset_ms']:.1f} ms | {r['nan']} | {r['overflow_worlds']} |")


if __name__ == "__main__":
    main()
