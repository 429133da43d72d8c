"""Export a rollout of the bimanual scene as a time-sampled USD stage, for viewing in any USD viewer.

Builds ``--num-envs`` worlds, lays ``--objects`` blocks flat on the two tables (alternating
between arm 0's and arm 1's table, see ``scenes.scene.resting_block_poses``), holds the arms in
their ready pose for ``--seconds`` of simulation and writes the chosen worlds to ``--out``:
one ``UsdGeom.Xform`` per body under ``/World/world_<w>`` with a time-sampled translate and
orient (one sample per control step, time code = control step, ``timeCodesPerSecond`` =
control rate), and each visible shape of the body as a geometry prim under it (boxes as
scaled ``Cube``, capsules as ``Capsule``). Z up, metres (``metersPerUnit`` 1). Worlds are
not offset: every position in the file is the simulator's true world position, so exported
worlds lie on top of each other.

Physics and scene settings are the defaults unless ``--sim.<field>`` / ``--scene.<field>`` flags
(every ``SimConfig`` and ``SceneConfig`` field, ``--help`` lists them) say otherwise.

The writer is ``bimanual_newton.usd`` (:class:`~bimanual_newton.usd.UsdRecorder`), which other
tools use too.

Success: a line per simulated second, no NaN or capacity-overflow message, the blocks' final
heights at ``table_top + 0.02`` m (resting flat), and a last line naming the file and its prim
count; the file opens in ``usdview`` and passes ``pxr.UsdValidation`` without errors
(``tests/test_usd.py`` checks that).

    python -m tools.export_usd --device cpu --num-envs 2 --seconds 1 --out scene.usda
    python -m tools.export_usd --num-envs 4 --worlds 0,3 --objects 4 --seconds 5 --out rollout.usd
"""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import numpy as np

from bimanual_newton.cli import (
    ArgumentParser, add_common_args, add_scene_args, add_sim_args, check_device, configure_warp, one_line_errors,
    scene_config, sim_config, usage_error,
)
from bimanual_newton.sim import Simulation, resolve_device
from bimanual_newton.usd import UsdRecorder
from scenes.layout import resting_height
from scenes.scene import build_scene, resting_block_poses


def _parse_worlds(text: str | None, num_worlds: int) -> list[int]:
    if text is None or text.strip().lower() == "all":
        return list(range(num_worlds))
    try:
        worlds = sorted({int(t) for t in text.split(",") if t.strip()})
    except ValueError:
        worlds = []
    bad = [w for w in worlds if not 0 <= w < num_worlds]
    if not worlds or bad:
        raise usage_error(f"--worlds must list indices in [0, {num_worlds}), got {text!r}")
    return worlds


def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(description=__doc__.split("\n\n")[0])
    add_common_args(parser)
    parser.add_argument("--num-envs", type=int, default=2, help="worlds to simulate")
    parser.add_argument("--worlds", default=None, help="comma list of world indices to export (default: all)")
    parser.add_argument("--seconds", type=float, default=1.0, help="simulated time [s]")
    parser.add_argument("--objects", type=int, default=2, help="blocks in play per world, on the table tops")
    parser.add_argument("--out", required=True, help="output path, .usda (text) or .usd/.usdc (binary)")
    add_sim_args(parser)
    add_scene_args(parser)
    args = parser.parse_args(argv)
    configure_warp(args)
    if args.num_envs < 1:
        raise usage_error(f"--num-envs must be >= 1, got {args.num_envs}")
    if not args.seconds > 0.0:
        raise usage_error(f"--seconds must be > 0, got {args.seconds}")
    if Path(args.out).suffix not in (".usda", ".usd", ".usdc"):
        raise usage_error(f"--out must end in .usda, .usd or .usdc, got {args.out}")
    worlds = _parse_worlds(args.worlds, args.num_envs)
    scene_cfg, sim_cfg = scene_config(args), sim_config(args)  # defaults unless --scene.* / --sim.* flags
    if not 0 <= args.objects <= scene_cfg.max_objects:
        raise usage_error(f"--objects must be in [0, {scene_cfg.max_objects}], got {args.objects}")
    if importlib.util.find_spec("pxr") is None:  # fail before simulating, not after
        raise usage_error("writing USD needs usd-core (the pxr module): pip install usd-core")
    with one_line_errors(parser.prog):
        device = resolve_device(check_device(args.device))

    t0 = time.perf_counter()
    scene = build_scene(args.num_envs, scene_cfg, device=device)
    sim = Simulation(scene, sim_cfg)
    sim.place_blocks(resting_block_poses(sim.scene.config, args.objects))
    recorder = UsdRecorder(sim.model, worlds, fps=1.0 / sim_cfg.control_dt)
    recorder.record(sim.state_0)
    steps = max(1, round(args.seconds / sim_cfg.control_dt))
    steps_per_second = max(1, round(1.0 / sim_cfg.control_dt))
    print(f"{args.num_envs} worlds on {device}, {args.objects} blocks each, {steps} control steps "
          f"(setup {time.perf_counter() - t0:.1f} s)")
    object_body = scene.indices.object_body.numpy()[:, : args.objects]
    t0 = time.perf_counter()
    for step in range(1, steps + 1):
        sim.step()
        recorder.record(sim.state_0)
        if step % steps_per_second == 0 or step == steps:
            body_q = recorder.frames[-1]
            z = sim.state_0.body_q.numpy()[object_body, 2] if args.objects else np.zeros(1)
            print(f"t = {step * sim_cfg.control_dt:5.2f} s  block z [{z.min():.4f}, {z.max():.4f}] m  "
                  f"finite {np.isfinite(body_q).all()}  ({time.perf_counter() - t0:.1f} s wall)")
    sim.check_capacity()
    count = recorder.save(args.out)
    print(f"wrote {args.out}: {len(recorder.frames)} frames of {len(recorder.body_ids)} bodies "
          f"(worlds {worlds}), {count} prims; resting block z = {scene.config.table_top + resting_height(scene.config.object_size):.4f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
