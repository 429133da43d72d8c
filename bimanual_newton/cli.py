"""Command-line options every tool shares: device, Warp's verbosity, sizes, timing, physics.

Tools build their parsers from these so the flags mean one thing everywhere, and
``SimConfig`` fields reach the command line without a second list of defaults.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import warp as wp

from scenes.panda import PandaConfig
from scenes.scene import SceneConfig

from .sim import SimConfig, SolverHealth


def add_common_args(p: argparse.ArgumentParser):
    """``--device`` and ``--verbose`` (Warp's module-load lines)."""
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
    p.add_argument("--verbose", action="store_true", help="show Warp's start-up and module-load lines")


def configure_warp(args: argparse.Namespace):
    """Silence Warp's per-module load lines (dozens on a first run) unless ``--verbose``."""
    wp.config.log_level = wp.LOG_INFO if getattr(args, "verbose", False) else wp.LOG_WARNING
    wp.config.quiet = not getattr(args, "verbose", False)


def append_result(path: str | None, result: dict):
    """Append ``result`` as one JSON line to ``path`` (``--out``), if given."""
    if path:
        with open(path, "a") as f:
            f.write(json.dumps(result) + "\n")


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


def health_line(r: dict) -> str:
    return (f"overflow worlds={r['overflow_worlds']} (bits {r['overflow_bits']:#x}), iteration-limit worlds="
            f"{r['unconverged_worlds']}, peak rows {r['peak_rows_per_world']}/{r['rows_capacity']} per world, "
            f"peak contacts {r['peak_contacts_per_world_mean']:.1f}/{r['contacts_capacity']} per world")


def add_timing_args(p: argparse.ArgumentParser):
    """The options every benchmark shares: device, verbosity, sizes, blocks, timing."""
    add_common_args(p)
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


def add_scene_args(p: argparse.ArgumentParser):
    """Scene switches (``SceneConfig``) the tools share."""
    p.add_argument("--link-collisions", choices=("on", "off"), default="on",
                   help="arm links 1-7 collide (PandaConfig.link_collisions); off: visual only, cheaper physics")
    p.add_argument("--arm-drive", choices=("step", "ramp"), default=PandaConfig().arm_drive,
                   help="how the arm joints follow the IK (PandaConfig.arm_drive)")


def scene_config(args: argparse.Namespace) -> SceneConfig:
    """The ``SceneConfig`` of the parsed :func:`add_scene_args` options."""
    return SceneConfig(panda=PandaConfig(link_collisions=args.link_collisions == "on", arm_drive=args.arm_drive))
