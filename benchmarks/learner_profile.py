"""Where an eager learner update's GPU time goes: ``torch.profiler`` over a few updates, kernel time
per update by kind (tensor-core GEMMs, GEMMs without tensor cores, copies, layer norms, the rest).

The runner is :func:`benchmarks.sac_speed.filled_runner`'s (toy replay, 8 slots of which
``--active`` blocks are active, ``--mix`` of it at one block more); the update runs eager (CUDA
graphs hide their kernels from the profiler) after warm-up updates. One JSON line per setting.

    python -m benchmarks.learner_profile --active 1 2 8 --flags --attention broadcast
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict

import torch

from benchmarks.sac_speed import filled_runner, runner_arguments

NO_TENSOR_CORES = ("ffma", "gemmsn", "gemv", "magma")
"""GEMM name fragments of kernels that run on the FP32 pipes (cuBLAS's GEMV-like batched kernels, 32x32 "ffma" tiles)."""
TENSOR_CORES = ("tf32", "bf16", "f16", "tensorop", "s1688", "s16816", "wgmma", "nvjet", "cutlass")
KINDS = (("copies", ("copy", "catarray", "cat_", "index", "gather", "scatter")),
         ("layer_norm", ("layer_norm", "layernorm", "gammabeta")))
"""Kernel kind -> lower-case name fragments, after the GEMMs (first match wins)."""


def kind_of(name: str) -> str:
    lowered = name.lower()
    if "gemm" in lowered or "gemv" in lowered:
        if any(f in lowered for f in NO_TENSOR_CORES):
            return "gemm_no_tensor_cores"
        if any(f in lowered for f in TENSOR_CORES):
            return "gemm_tensor_cores"
        return "gemm_no_tensor_cores"  # plain SGEMM
    for kind, fragments in KINDS:
        if any(f in lowered for f in fragments):
            return kind
    return "other"


def profile(flags: list[str], active: int, args) -> dict:
    runner = filled_runner(["--update-mode", "eager"] + flags, active, args)
    for _ in range(args.warmup):
        runner.update()
    torch.cuda.synchronize()
    from torch.profiler import ProfilerActivity, profile as torch_profile

    with torch_profile(activities=[ProfilerActivity.CUDA]) as prof:
        for _ in range(args.updates):
            runner.update()
        torch.cuda.synchronize()
    per_kind, launches, top = defaultdict(float), 0, defaultdict(float)
    for event in prof.events():
        if event.device_type != torch.autograd.DeviceType.CUDA:
            continue
        us = event.device_time if hasattr(event, "device_time") else event.cuda_time
        per_kind[kind_of(event.name)] += us
        top[event.name[:90]] += us
        launches += 1
    n = args.updates
    return {"bench": "learner_profile", "flags": " ".join(flags), "active": active, "mix": args.mix,
            "device": torch.cuda.get_device_name(), "batch": args.batch_size,
            "kernel_ms_per_update": round(sum(per_kind.values()) / n / 1e3, 2),
            "kernels_per_update": launches // n,
            **{f"{k}_ms": round(v / n / 1e3, 2) for k, v in sorted(per_kind.items())},
            "top": {k: round(v / n / 1e3, 2) for k, v in sorted(top.items(), key=lambda kv: -kv[1])[:8]}}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    runner_arguments(p, [1, 2, 8])
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--updates", type=int, default=5)
    p.add_argument("--flags", nargs=argparse.REMAINDER, default=[], help="train.sac flags (the rest of the line)")
    args = p.parse_args(argv)
    for active in args.active:
        print(json.dumps(profile(args.flags, active, args)), flush=True)


if __name__ == "__main__":
    main()
