"""SAC update throughput (issue 11, item 7): updates/s at a given batch, per speed option.

The replay is filled from the toy env (pure torch, the sim's exact observation layout, 8 active
blocks so every token slot is used), so the numbers are the learner's alone; the sim's cost while
training is on the trainer's progress line. Each variant: warm-up updates (compiles), then timed
updates between two CUDA syncs; one JSON line per variant.

    python -m benchmarks.sac_speed --device cuda --variants eager bf16 compile compile+bf16 fused
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from train.cli import build_configs, build_runner, parse_args

VARIANTS = {
    "eager": [],
    "bf16": ["--bf16"],
    "compile": ["--compile"],
    "compile+bf16": ["--compile", "--bf16"],
}


def time_variant(name: str, args, extra: list[str]) -> dict:
    argv = ["--env", "toy", "--num-envs", str(args.num_envs), "--device", args.device, "--batch-size",
            str(args.batch_size), "--symmetry", args.symmetry, "--relabel", args.relabel, "--log-dir", "/tmp/sac_speed"]
    configs = build_configs(parse_args(argv + [a for a in extra if a != "--fused"]))
    if "--fused" in extra:
        import dataclasses

        configs["sac"] = dataclasses.replace(configs["sac"], fused_adam=True)
    configs["env"] = type(configs["env"])(**{**configs["env"].__dict__, "num_objects": 8})
    runner = build_runner(configs)
    obs = runner.env.reset()
    for _ in range(args.fill_steps):
        obs = runner.collect(obs)
    sync = torch.cuda.synchronize if runner.device.type == "cuda" else (lambda: None)
    t0 = time.perf_counter()
    for _ in range(args.warmup):
        runner.update()
    sync()
    warm_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    for _ in range(args.updates):
        runner.update()
    sync()
    dt = time.perf_counter() - t0
    mem = torch.cuda.max_memory_allocated() / 2**30 if runner.device.type == "cuda" else 0.0
    name_ = torch.cuda.get_device_name() if runner.device.type == "cuda" else "cpu"
    return {"bench": "sac_speed", "variant": name, "device": name_, "batch": args.batch_size,
            "symmetry": args.symmetry, "relabel": args.relabel, "tokens": runner.env.max_objects,
            "updates": args.updates, "updates_per_s": round(args.updates / dt, 1), "warmup_s": round(warm_s, 1),
            "max_mem_gib": round(mem, 2)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--num-envs", type=int, default=4096)
    p.add_argument("--batch-size", type=int, default=4096)
    p.add_argument("--symmetry", default="both")
    p.add_argument("--relabel", default="object")
    p.add_argument("--fill-steps", type=int, default=50)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--updates", type=int, default=200)
    p.add_argument("--variants", nargs="+", default=["eager", "bf16", "fused", "compile", "compile+bf16"])
    p.add_argument("--out", help="append JSON lines here")
    args = p.parse_args(argv)
    for name in args.variants:
        extra = ["--fused"] if name == "fused" else VARIANTS[name]
        try:
            row = time_variant(name, args, extra)
        except Exception as e:  # one failing option must not hide the others' numbers
            row = {"bench": "sac_speed", "variant": name, "error": f"{type(e).__name__}: {e}"[:300]}
        print(json.dumps(row), flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
