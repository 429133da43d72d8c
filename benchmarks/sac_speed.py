"""SAC update throughput: updates/s at a given batch, per update variant.

The replay is filled from the toy env (pure torch, the sim's exact observation layout, 8 slots of
which ``--active`` blocks are active), so the numbers are the learner's alone; the update runs the
active slots only (as the runner does) unless ``--all-slots``; TFLOP/s counts one update's FLOPs
(torch's FlopCounterMode on an eager update of the same shapes); the sim's cost while
training is on the trainer's progress line. Each variant: warm-up updates (compiles, captures),
then timed updates between two CUDA syncs, and the batch part alone (sample, relabel, n-step);
on CUDA one batch and one update then run under ``torch.cuda.set_sync_debug_mode("error")``, so a
host sync in either shows up as ``host_syncs``. One JSON line per variant.

    python -m benchmarks.sac_speed --device cuda --active 1 2 8 --variants fp32-all eager cuda_graph cuda_graph+bf16+fused
    python -m benchmarks.sac_speed --device cpu --num-envs 64 --batch-size 256 --updates 5 --warmup 2 --variants eager cuda_graph
    python -m benchmarks.sac_speed --device cuda --active 1 --mix 0.1 --variants cuda_graph cuda_graph+no_groups
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import time

import torch

from bimanual_newton.toy import make_toy_env
from train.config import load_config, parse_args
from train.runner import build_runner
from train.replay import trim_slots

GRAPH = ["--update-mode", "cuda_graph"]
REFERENCE_CRITIC = ["--network.critic-trunk", "shared", "--network.feedforward", "256"]
"""The reference's network size: one critic trunk for both twins, feed-forward = width."""
VARIANTS = {
    "fp32-all": ["--tf32", "off"],  # eager fp32 (with --all-slots: every slot, no slot trimming)
    "fp32": ["--tf32", "off"],
    "eager": [],
    "bf16": ["--bf16"],
    "fused": ["--fused-adam"],
    "bf16+fused": ["--bf16", "--fused-adam"],
    "compile": ["--compile"],
    "compile+bf16": ["--compile", "--bf16"],
    "compile-ro": ["--compile", "--compile-mode", "reduce-overhead"],
    "cuda_graph": GRAPH,
    "cuda_graph+fp32": GRAPH + ["--tf32", "off"],
    "cuda_graph+matmul": GRAPH + ["--attention", "matmul"],
    "cuda_graph+bf16+fused+matmul": GRAPH + ["--bf16", "--fused-adam", "--attention", "matmul"],
    "cuda_graph+blocked": GRAPH + ["--attention", "blocked"],
    "cuda_graph+bf16+fused+blocked": GRAPH + ["--bf16", "--fused-adam", "--attention", "blocked"],
    "cuda_graph+broadcast": GRAPH + ["--attention", "broadcast"],
    "cuda_graph+compile+broadcast": GRAPH + ["--compile", "--attention", "broadcast"],
    "cuda_graph+bf16+fused+broadcast": GRAPH + ["--bf16", "--fused-adam", "--attention", "broadcast"],
    "cuda_graph+no_groups": GRAPH + ["--sac.slot-groups", "off"],
    "cuda_graph+ref+bf16+fused": GRAPH + REFERENCE_CRITIC + ["--bf16", "--fused-adam"],
    "cuda_graph+ref+bf16+fused+broadcast": GRAPH + REFERENCE_CRITIC + ["--bf16", "--fused-adam", "--attention", "broadcast"],
    "cuda_graph+bf16": GRAPH + ["--bf16"],
    "cuda_graph+fused": GRAPH + ["--fused-adam"],
    "cuda_graph+bf16+fused": GRAPH + ["--bf16", "--fused-adam"],
    "cuda_graph+compile": GRAPH + ["--compile"],
}
"""Variant name -> ``python -m train.sac`` flags."""


def host_syncs(fn) -> str:
    """'none', or the error of the first host sync inside ``fn`` (CUDA only)."""
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        fn()
        return "none"
    except RuntimeError as e:
        return str(e).split("\n")[0][:200]
    finally:
        torch.cuda.set_sync_debug_mode("default")


def runner_batch(runner):
    """The batch the runner's next update draws (row groups included when ``slot_groups`` is on)."""
    plans = runner.slots.plans(runner.agent, runner.replay) if runner.agent.config.slot_groups else None
    return runner.agent.make_batch(runner.replay, runner.generator, plans=plans)


def update_flops(runner) -> int:
    """FLOPs of one eager update (forward and backward) at the runner's batch and slot count."""
    from torch.utils.flop_counter import FlopCounterMode

    agent = runner.agent
    batch = runner_batch(runner)
    if batch.groups is None and runner.slots.count < batch.mask.shape[-1]:
        batch = trim_slots(batch, runner.slots.count)
    with FlopCounterMode(display=False) as counter:
        agent._update(batch, True)
    return counter.get_total_flops()


def filled_runner(flags: list[str], active: int, args):
    """A toy-env runner with ``flags``, its replay filled (``args.mix`` of the steps at one block more)."""
    argv = ["--env", "toy", "--num-envs", str(args.num_envs), "--device", args.device, "--batch-size",
            str(args.batch_size), "--symmetry", args.symmetry, "--relabel", args.relabel, "--log-dir", "/tmp/sac_speed"]
    config = load_config(parse_args(argv + flags))
    config = dataclasses.replace(config, env=dataclasses.replace(config.env, num_objects=active))
    runner = build_runner(config)
    obs = runner.env.reset()
    mixed = int(round(args.mix * args.fill_steps))  # the last steps at one block more (a curriculum at active + mix)
    for _ in range(args.fill_steps - mixed):
        obs = runner.collect(obs)
    if mixed:
        runner.env = make_toy_env(args.num_envs, args.device,
                                  dataclasses.replace(config.env, num_objects=active + 1))
        obs = runner.env.reset()
        for _ in range(mixed):
            obs = runner.collect(obs)
    return runner


def time_variant(name: str, active: int, args) -> dict:
    runner = filled_runner(VARIANTS[name], active, args)
    if args.all_slots or name.endswith("-all"):
        runner.slots.count = runner.env.max_objects
    cuda = runner.device.type == "cuda"
    sync = torch.cuda.synchronize if cuda else (lambda: None)

    def timed(fn, n):
        sync()
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        sync()
        return time.perf_counter() - t0

    warm_s = timed(runner.update, args.warmup)
    dt = timed(runner.update, args.updates)
    make_batch = lambda: runner_batch(runner)  # noqa: E731
    batch_s = timed(make_batch, args.updates)
    flops = update_flops(runner)
    row = {"bench": "sac_speed", "variant": name, "flags": " ".join(VARIANTS[name]), "active": active,
           "mix": args.mix, "stored_extents": runner.replay.extent_counts().tolist(),
           "slots_run": runner.slots.count, "tflop_per_update": round(flops / 1e12, 3),
           "tflop_per_s": round(flops * args.updates / dt / 1e12, 1),
           "device": torch.cuda.get_device_name() if cuda else "cpu", "batch": args.batch_size,
           "symmetry": args.symmetry, "relabel": args.relabel, "tokens": runner.env.max_objects,
           "updates": args.updates, "updates_per_s": round(args.updates / dt, 1),
           "batch_ms": round(1e3 * batch_s / args.updates, 2), "warmup_s": round(warm_s, 1),
           "max_mem_gib": round(torch.cuda.max_memory_allocated() / 2**30, 2) if cuda else 0.0}
    if cuda:
        row["host_syncs_batch"] = host_syncs(make_batch)
        batch = make_batch()
        row["host_syncs_update"] = host_syncs(lambda: runner.agent.update_batch(batch))
    return row


def runner_arguments(p: argparse.ArgumentParser, active: list[int]):
    """The options of :func:`filled_runner` (this benchmark's and ``learner_profile``'s)."""
    p.add_argument("--device", default="cuda")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--batch-size", type=int, default=4096)
    p.add_argument("--symmetry", default="both")
    p.add_argument("--relabel", default="object")
    p.add_argument("--active", type=int, nargs="+", default=active, help="active blocks of the 8 slots, one run each")
    p.add_argument("--fill-steps", type=int, default=50)
    p.add_argument("--mix", type=float, default=0.0,
                   help="share of the fill steps stepped with one block more (0.1: a 90 %% / 10 %% replay)")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    runner_arguments(p, [8])
    p.add_argument("--all-slots", action="store_true", help="run all 8 slots (no trimming to the active ones)")
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--variants", nargs="+", default=["eager", "bf16", "fused", "compile", "cuda_graph",
                                                       "cuda_graph+bf16", "cuda_graph+fused"],
                   choices=sorted(VARIANTS), metavar="VARIANT", help=f"any of {', '.join(VARIANTS)}")
    p.add_argument("--out", help="append JSON lines here")
    args = p.parse_args(argv)
    for active in args.active:
        for name in args.variants:
            torch.manual_seed(0)
            gc.collect()  # the last variant's runner (replay, graph pool) must not stay on the card
            if torch.cuda.is_available():
                torch.cuda.empty_cache()
                torch.cuda.reset_peak_memory_stats()
            try:
                row = time_variant(name, active, args)
            except Exception as e:  # one failing option must not hide the others' numbers
                row = {"bench": "sac_speed", "variant": name, "active": active, "error": f"{type(e).__name__}: {e}"[:300]}
            print(json.dumps(row), flush=True)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
