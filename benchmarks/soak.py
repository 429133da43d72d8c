"""Soak test: hours-long rollouts of random actions and of the scripted expert at scale, with health counts.

Builds one env (``--num-envs`` worlds, ``--objects`` blocks in every episode, the ``mixed`` task of
``tools.demo`` at ``--gap``) and runs the phases of ``--phases`` one after the other (``random``:
uniform actions in [-1, 1] drawn on the device; ``expert``: ``bimanual_newton.expert.ScriptedExpert``
driven as ``tools.demo`` drives it). ``--env-steps`` (worlds x control steps) is the total over
all phases, split evenly; ``--max-minutes`` bounds the whole run (each phase gets an even share
of the time left when it starts), SIGTERM / Ctrl-C stop it early: either way the report says what
was done (``stopped_by``: steps, time or signal).

Counted on the device with no host sync per step, read every ``--read-every`` control steps:
episodes ended by end reason (``scenes.layout.END_REASONS``, ``info["end_reason"]``), the ones the
env counted in its statistics (``env.outputs.count_finished``: every end but a non-finite one),
faulted worlds (ended with a non-finite state, at least once) and fault events. Solver health
(``Simulation.read_health``, not cleared within a phase): worlds with a capacity overflow, worlds
that hit an iteration limit, peak constraint rows per world and contacts per world. GPU memory
(torch's ``memory_allocated`` / ``max_memory_allocated``, Warp's mempool, the device's used memory)
after the first step and at the end. A progress line every ``--progress-s`` seconds; one JSON line
at the end (``SOAK {...}``), appended to ``--out`` when given. Exit status 1 when a world faulted
or a capacity overflowed (``--allow-faults`` keeps 0), 2 for bad flags (one line).

Success: ``faulted_worlds`` 0, ``overflow_worlds`` 0 in every phase, ``ended`` == ``counted`` +
non-finite ends, peak memory at the end equal to the start (no growth), steady env steps/s.

    python -m benchmarks.soak --device cuda --max-minutes 9 --out soak.jsonl
    python -m benchmarks.soak --device cuda --num-envs 4096 --objects 8 --env-steps 100_000_000 --phases expert
    python -m benchmarks.soak --device cpu --num-envs 2 --objects 2 --env-steps 40 --read-every 5
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from dataclasses import replace

import torch
import warp as wp

from bimanual_newton import make_env, resolve_device
from bimanual_newton.cli import (
    ArgumentParser, add_common_args, add_scene_args, add_sim_args, append_result, check_device, configure_warp,
    health_fields, one_line_errors, scene_config, sim_config, usage_error,
)
from bimanual_newton.config import CurriculumConfig, TaskConfig
from bimanual_newton.expert.scripted import ScriptedExpert
from scenes.config import SceneConfig
from scenes.layout import END_REASONS
from tools.demo import task_config

PHASES = ("random", "expert")
NONFINITE = END_REASONS.index("non-finite state")
REASON_KEYS = tuple(r.replace(" ", "_").replace("-", "_") for r in END_REASONS[1:])
"""JSON keys of the end reasons (code 1..: "running" is no end)."""
PHASE_FIELDS = (
    "phase", "control_steps", "env_steps", "wall_s", "env_steps_per_s", "stopped_by", "episodes_ended",
    "episodes_counted", "env_episode_stats_episodes", "env_episode_stats_successes", "ended_by_reason",
    "counted_by_reason", "faulted_worlds", "fault_events", "nonfinite_obs_worlds_max", "overflow_worlds",
    "overflow_bits", "unconverged_worlds", "peak_rows_per_world", "rows_capacity", "peak_contacts_per_world_mean",
    "contacts_capacity", "reads",
)
SUMMARY_FIELDS = (
    "soak", "device", "num_worlds", "objects", "gap", "seed", "phases_asked", "env_steps_asked", "max_minutes",
    "read_every", "build_s", "wall_s", "control_steps", "env_steps", "env_steps_per_s", "stopped_by",
    "episodes_ended", "episodes_counted", "ended_by_reason", "faulted_worlds", "fault_events", "overflow_worlds",
    "unconverged_worlds", "peak_rows_per_world", "peak_contacts_per_world_mean", "memory_start", "memory_end",
    "phases", "ok",
)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p)
    p.set_defaults(device="cuda")
    p.add_argument("--num-envs", type=int, default=4096, help="worlds")
    p.add_argument("--objects", type=int, default=8, help="blocks in every episode")
    p.add_argument("--gap", type=float, default=CurriculumConfig().gap_initial, help="table gap [m] (default: the curriculum's first)")
    p.add_argument("--env-steps", type=lambda s: int(s.replace("_", "")), default=100_000_000,
                   help="env steps (worlds x control steps) over all phases, split evenly")
    p.add_argument("--max-minutes", type=float, default=9.0, help="wall-clock bound of the whole run")
    p.add_argument("--phases", default=",".join(PHASES), help=f"comma-separated, from {PHASES}")
    p.add_argument("--read-every", type=int, default=200, help="control steps between device reads")
    p.add_argument("--progress-s", type=float, default=30.0, help="seconds between progress lines")
    p.add_argument("--steps-per-object", type=int, default=TaskConfig().steps_per_object,
                   help="episode time limit per block (TaskConfig.steps_per_object)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="append the JSON summary here")
    p.add_argument("--allow-faults", action="store_true", help="exit 0 even with faulted worlds or overflows")
    add_sim_args(p)
    add_scene_args(p)
    args = p.parse_args(argv)
    max_objects = SceneConfig().max_objects
    if args.num_envs < 1:
        raise usage_error(f"--num-envs must be >= 1, got {args.num_envs}", p.prog)
    if not 1 <= args.objects <= max_objects:
        raise usage_error(f"--objects must be in [1, {max_objects}], got {args.objects}", p.prog)
    if not 0.0 <= args.gap < math.inf:
        raise usage_error(f"--gap must be >= 0 m and finite, got {args.gap}", p.prog)
    if args.env_steps < 1:
        raise usage_error(f"--env-steps must be >= 1, got {args.env_steps}", p.prog)
    if not 0.0 < args.max_minutes < math.inf:
        raise usage_error(f"--max-minutes must be > 0 and finite, got {args.max_minutes}", p.prog)
    if args.read_every < 1:
        raise usage_error(f"--read-every must be >= 1, got {args.read_every}", p.prog)
    if not 0.0 < args.progress_s < math.inf:
        raise usage_error(f"--progress-s must be > 0 and finite, got {args.progress_s}", p.prog)
    if args.steps_per_object < 1:
        raise usage_error(f"--steps-per-object must be >= 1, got {args.steps_per_object}", p.prog)
    args.phase_list = [s.strip() for s in args.phases.split(",") if s.strip()]
    if not args.phase_list or any(s not in PHASES for s in args.phase_list):
        raise usage_error(f"--phases must be comma-separated names from {list(PHASES)}, got {args.phases!r}", p.prog)
    args.prog = p.prog
    return args


def memory(device: str) -> dict:
    """GPU memory now (bytes): torch's allocator (current, peak), Warp's mempool, the whole device."""
    if not device.startswith("cuda"):
        return {"torch_allocated": None, "torch_max_allocated": None, "warp_mempool_used": None,
                "warp_mempool_high": None, "device_used": None}
    torch.cuda.synchronize()
    free, total = torch.cuda.mem_get_info()
    current = getattr(wp, "get_mempool_used_mem_current", None)
    high = getattr(wp, "get_mempool_used_mem_high", None)
    return {"torch_allocated": torch.cuda.memory_allocated(), "torch_max_allocated": torch.cuda.max_memory_allocated(),
            "warp_mempool_used": current(device) if current else None,
            "warp_mempool_high": high(device) if high else None, "device_used": total - free}


class Counters:
    """Device-side tallies of one phase; :meth:`add` after every step (no sync), :meth:`read` syncs."""

    def __init__(self, env):
        dev, n = env.torch_device, env.num_envs
        self.ended = torch.zeros(len(END_REASONS), dtype=torch.int64, device=dev)
        self.counted = torch.zeros(len(END_REASONS), dtype=torch.int64, device=dev)
        self.faulted = torch.zeros(n, dtype=torch.bool, device=dev)
        self.nonfinite_obs_max = 0
        self._done = wp.to_torch(env.outputs.done)
        self._count = wp.to_torch(env.outputs.count_finished)
        self._reason = env.info["end_reason"]
        self._policy = env._obs.policy

    def add(self):
        reason = self._reason.long()
        self.ended.index_add_(0, reason, self._done.long())
        self.counted.index_add_(0, reason, self._count.long())
        self.faulted |= (reason == NONFINITE) & (self._done != 0)

    def read(self) -> dict:
        ended, counted = self.ended.cpu().tolist(), self.counted.cpu().tolist()
        bad_obs = int((~torch.isfinite(self._policy).all(-1)).sum())
        self.nonfinite_obs_max = max(self.nonfinite_obs_max, bad_obs)
        return {
            "episodes_ended": sum(ended[1:]),
            "episodes_counted": sum(counted[1:]),
            "ended_by_reason": dict(zip(REASON_KEYS, ended[1:])),
            "counted_by_reason": dict(zip(REASON_KEYS, counted[1:])),
            "faulted_worlds": int(self.faulted.sum()),
            "fault_events": ended[NONFINITE],
            "nonfinite_obs_worlds_max": self.nonfinite_obs_max,
        }


def episode_totals(env) -> tuple[float, float]:
    """(episodes, successes) in ``env.episode_stats`` (all bins)."""
    stats = env.episode_stats.cpu().numpy()
    return float(stats[..., 1].sum()), float(stats[..., 0].sum())


class Stop:
    """SIGTERM / SIGINT ask the running loop to stop after its current step."""

    def __init__(self):
        self.asked = False

    def __call__(self, signum, frame):
        self.asked = True


def run_phase(env, name: str, control_steps: int, deadline: float, args, stop: Stop, log) -> dict:
    n, dev = env.num_envs, env.torch_device
    counters = Counters(env)
    env.sim.read_health(clear=True)  # this phase's health only
    episodes0, successes0 = episode_totals(env)
    gen = torch.Generator(device=dev).manual_seed(args.seed + 1)
    obs = env.reset()
    expert = ScriptedExpert(env) if name == "expert" else None
    if expert is not None:
        expert.reset()
    health = {}
    t0 = last_print = time.perf_counter()
    steps, stopped_by, reads = 0, "steps", 0

    def read():
        nonlocal health, reads
        reads += 1
        health = health_fields(env.sim.read_health(clear=False), env.sim.config, n)
        return counters.read()

    while steps < control_steps:
        if stop.asked:
            stopped_by = "signal"
            break
        if time.perf_counter() >= deadline:
            stopped_by = "time"
            break
        if expert is not None:
            actions = expert.act(obs)
        else:
            actions = torch.rand((n, env.num_actions), generator=gen, device=dev) * 2.0 - 1.0
        obs, _, terminated, truncated, _ = env.step(actions)
        counters.add()
        if expert is not None:
            expert.reset(terminated | truncated)
        steps += 1
        if steps % args.read_every == 0 or steps == control_steps:
            counts = read()
            now = time.perf_counter()
            if now - last_print >= args.progress_s:
                last_print = now
                log(f"[soak] {name}: {steps}/{control_steps} control steps, {steps * n / (now - t0):,.0f} env steps/s, "
                    f"{counts['episodes_ended']} episodes ({counts['ended_by_reason']}), faulted worlds "
                    f"{counts['faulted_worlds']}, overflow worlds {health['overflow_worlds']}, iteration-limit worlds "
                    f"{health['unconverged_worlds']}, peak rows {health['peak_rows_per_world']}/{health['rows_capacity']}, "
                    f"{(now - t0) / 60:.1f} min")
    counts = read()
    wp.synchronize_device(env.sim.device)
    wall = time.perf_counter() - t0
    episodes1, successes1 = episode_totals(env)
    result = {
        "phase": name, "control_steps": steps, "env_steps": steps * n, "wall_s": wall,
        "env_steps_per_s": steps * n / wall if wall > 0 else 0.0, "stopped_by": stopped_by, **counts,
        "env_episode_stats_episodes": episodes1 - episodes0, "env_episode_stats_successes": successes1 - successes0,
        **health, "reads": reads,
    }
    return result


def run(args, log=print) -> tuple[dict, object]:
    """The soak of the parsed ``args``: (summary, env)."""
    t_start = time.perf_counter()
    deadline = t_start + 60.0 * args.max_minutes
    with one_line_errors(args.prog):
        device = resolve_device(check_device(args.device))
        config = task_config("mixed", args.objects, args.gap, args.seed, sim_config(args), scene_config(args))
        config = replace(config, task=replace(config.task, steps_per_object=args.steps_per_object))
        env = make_env(args.num_envs, device, config)
    build_s = time.perf_counter() - t_start
    n = env.num_envs
    if device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()
    stop = Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGTERM, signal.SIGINT)}
    phases, memory_start = [], None
    try:
        steps_per_phase = math.ceil(args.env_steps / len(args.phase_list) / n)
        for i, name in enumerate(args.phase_list):
            now = time.perf_counter()
            phase_deadline = now + (deadline - now) / (len(args.phase_list) - i)
            log(f"[soak] phase {name}: {n} worlds x {args.objects} blocks, up to {steps_per_phase} control steps "
                f"({steps_per_phase * n:,} env steps) or {(phase_deadline - now) / 60:.1f} min")
            if memory_start is None:
                # After the first step: the env's CUDA graph and the solver's buffers are in place.
                env.reset()
                env.step(torch.zeros((n, env.num_actions), device=env.torch_device))
                memory_start = memory(device)
            r = run_phase(env, name, steps_per_phase, phase_deadline, args, stop, log)
            phases.append(r)
            log(f"[soak] phase {name} done ({r['stopped_by']}): {r['control_steps']} control steps = {r['env_steps']:,} "
                f"env steps in {r['wall_s']:.0f} s ({r['env_steps_per_s']:,.0f} env steps/s); episodes "
                f"{r['episodes_ended']} {r['ended_by_reason']}; faulted worlds {r['faulted_worlds']}; overflow worlds "
                f"{r['overflow_worlds']}; iteration-limit worlds {r['unconverged_worlds']}; peak rows "
                f"{r['peak_rows_per_world']}/{r['rows_capacity']}, contacts {r['peak_contacts_per_world_mean']:.1f}/"
                f"{r['contacts_capacity']} per world")
            if r["stopped_by"] == "signal":
                break
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    memory_end = memory(device)
    wall = time.perf_counter() - t_start
    ended = {k: sum(r["ended_by_reason"][k] for r in phases) for k in REASON_KEYS}
    control_steps = sum(r["control_steps"] for r in phases)
    run_s = sum(r["wall_s"] for r in phases)
    stopped = [r["stopped_by"] for r in phases if r["stopped_by"] != "steps"]
    summary = {
        "soak": "benchmarks.soak", "device": wp.get_device(env.sim.device).name, "num_worlds": n,
        "objects": args.objects, "gap": args.gap, "seed": args.seed, "phases_asked": args.phase_list,
        "env_steps_asked": args.env_steps, "max_minutes": args.max_minutes, "read_every": args.read_every,
        "build_s": build_s, "wall_s": wall, "control_steps": control_steps, "env_steps": control_steps * n,
        "env_steps_per_s": control_steps * n / run_s if run_s > 0 else 0.0,
        "stopped_by": stopped[0] if stopped else "steps",
        "episodes_ended": sum(ended.values()), "episodes_counted": sum(r["episodes_counted"] for r in phases),
        "ended_by_reason": ended,
        "faulted_worlds": max((r["faulted_worlds"] for r in phases), default=0),
        "fault_events": sum(r["fault_events"] for r in phases),
        "overflow_worlds": max((r["overflow_worlds"] for r in phases), default=0),
        "unconverged_worlds": max((r["unconverged_worlds"] for r in phases), default=0),
        "peak_rows_per_world": max((r["peak_rows_per_world"] for r in phases), default=0),
        "peak_contacts_per_world_mean": max((r["peak_contacts_per_world_mean"] for r in phases), default=0.0),
        "memory_start": memory_start, "memory_end": memory_end, "phases": phases,
    }
    summary["ok"] = summary["faulted_worlds"] == 0 and summary["overflow_worlds"] == 0
    return summary, env


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    configure_warp(args)
    summary, _ = run(args)
    print("SOAK " + json.dumps(summary), flush=True)
    append_result(args.out, summary)
    if not summary["ok"] and not args.allow_faults:
        print(f"{args.prog}: faulted worlds {summary['faulted_worlds']}, overflow worlds {summary['overflow_worlds']}",
              file=sys.stderr)
        sys.exit(1)
    return summary


if __name__ == "__main__":
    main()
