"""Portable checkpoints: a train.sac checkpoint cut into parts small enough to carry between
machines (a GPU machine returns at most 16 MiB per file), with a manifest that resumes from them.

    python -m train.portable runs/sac/checkpoint.pt out/ckpt          # out/ckpt/portable.json + parts
    python -m train.sac --resume out/ckpt/portable.json ...          # (or the folder) joins and checks them

The networks, target critic, alpha, counters, curricula with their statistics and pacing, RNG
states and configs always travel; Adam's moments only with ``--optimiser`` (they are most of the
bytes: without them a resumed run's optimisers start fresh, at the saved step size). Every part
and the whole are checked by SHA-256 when read; parts are written to temporary names and renamed.
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys

import torch

from .checkpoint import MANIFEST, CheckpointError, read_checkpoint
from .sac import OPTIMIZER_NAMES

PART_BYTES = 15 * 2**20
"""Bytes per part at most (under the 16 MiB a machine returns per file)."""


def without_moments(agent_state: dict) -> dict:
    """The agent's state with every optimiser's per-parameter state (Adam's moments and step) left
    out; its hyperparameters stay, so loading it gives fresh optimisers at the saved settings."""
    out = dict(agent_state)
    for name in OPTIMIZER_NAMES:
        out[name] = {"state": {}, "param_groups": agent_state[name]["param_groups"]}
    return out


def write_portable(checkpoint: str, out_dir: str, optimiser: bool = False, part_bytes: int = PART_BYTES) -> str:
    """Write ``checkpoint`` as parts of at most ``part_bytes`` and a manifest under ``out_dir``;
    returns the manifest's path."""
    if part_bytes < 1:
        raise ValueError(f"part_bytes must be >= 1, got {part_bytes}")
    state = read_checkpoint(checkpoint)
    if not optimiser:
        state["agent"] = without_moments(state["agent"])
    buffer = io.BytesIO()
    torch.save(state, buffer)
    data = buffer.getvalue()
    os.makedirs(out_dir, exist_ok=True)
    parts = []
    for i, start in enumerate(range(0, len(data), part_bytes)):
        chunk = data[start:start + part_bytes]
        name = f"portable.pt.{i:03d}"
        _write_atomic(os.path.join(out_dir, name), chunk)
        parts.append({"name": name, "bytes": len(chunk), "sha256": hashlib.sha256(chunk).hexdigest()})
    manifest = {"parts": parts, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest(),
                "optimiser": optimiser, "source": os.path.basename(checkpoint),
                "iteration": state["counters"]["iteration"], "curriculum": state["curriculum"].tolist()}
    path = os.path.join(out_dir, MANIFEST)
    _write_atomic(path, json.dumps(manifest, indent=1).encode())
    return path


def _write_atomic(path: str, data: bytes):
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m train.portable", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="a train.sac checkpoint (checkpoint.pt or best.pt)")
    p.add_argument("out_dir", help="folder for portable.json and its parts")
    p.add_argument("--optimiser", action="store_true", help="carry Adam's moments too (about 2x the bytes)")
    p.add_argument("--part-mib", type=float, default=PART_BYTES / 2**20, help="MiB per part at most (default 15)")
    args = p.parse_args(argv)
    if not 0.001 <= args.part_mib <= 1024:
        p.error(f"--part-mib must be in [0.001, 1024], got {args.part_mib}")
    try:
        path = write_portable(args.checkpoint, args.out_dir, args.optimiser, int(args.part_mib * 2**20))
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    with open(path) as f:
        manifest = json.load(f)
    print(f"{path}: {len(manifest['parts'])} parts, {manifest['bytes'] / 2**20:.1f} MiB "
          f"(optimiser moments {'in' if args.optimiser else 'left out'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
