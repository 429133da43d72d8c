"""Gradient-based reaching: optimise a 16-step action sequence so both TCPs reach given points.

The rollout is ``bimanual_newton.diff`` (the env's actions, IK and scene on Newton's
differentiable Featherstone solver); the gradient of the final TCP-to-goal loss w.r.t. the whole
action sequence comes from ``wp.Tape`` through ``RolloutLoss`` (torch autograd), and Adam takes
the steps. Success: the loss printed per iteration falls by more than 10x (both TCPs end within
about a centimetre of their goals) in under a minute on one CPU core.

    python -m tools.example_gradient_reach                                  # CPU, 30 iterations
    python -m tools.example_gradient_reach --iterations 60 --usd reach.usda  # also write the final rollout
    python -m tools.example_gradient_reach --offset 0.10 0.05 -0.08          # goals relative to the start TCPs [m]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from bimanual_newton.diff import DiffConfig, DiffRollout, RolloutLoss

DEFAULT_OFFSET = (0.05, 0.03, -0.03)
"""Goal of arm 0's TCP relative to its start [m]; arm 1's is the mirror image (x, y negated)."""


def reach_goals(rollout: DiffRollout, offset=DEFAULT_OFFSET) -> np.ndarray:
    """(N, 2, 3) goals: each start TCP moved by ``offset`` (arm 1 mirrored: the half turn about z)."""
    dx, dy, dz = offset
    return rollout.start_tcp + np.array([[dx, dy, dz], [-dx, -dy, dz]])


def optimise(rollout: DiffRollout, iterations: int, lr: float = 0.1, log=print) -> list[float]:
    """Adam on the action sequence (kept in [-1, 1]); returns the summed loss of every iteration."""
    actions = torch.zeros(rollout.config.steps, rollout.num_worlds, 8, requires_grad=True)
    mass = rollout.body_mass_torch()
    opt = torch.optim.Adam([actions], lr=lr)
    losses = []
    for it in range(iterations):
        opt.zero_grad()
        loss = RolloutLoss.apply(rollout, actions, mass).sum()
        loss.backward()
        opt.step()
        with torch.no_grad():
            actions.clamp_(-1.0, 1.0)  # the env clips there: beyond it the gradient is zero
        losses.append(float(loss.detach()))
        distance = np.linalg.norm(rollout.final_tcp() - rollout.tcp_goal.numpy(), axis=-1).max()
        log(f"iteration {it:3d}  loss {losses[-1]:.5f}  worst TCP distance {100 * distance:.2f} cm")
    return losses


def export_usd(rollout: DiffRollout, path: str):
    """Write the last rollout's states (one frame per control step) as a USD stage."""
    from bimanual_newton.usd import UsdRecorder  # imports pxr only when saving

    recorder = UsdRecorder(rollout.model, fps=1.0 / rollout.config.control_dt)
    for state in rollout.traj.states[:: rollout.config.substeps]:
        recorder.record(state)
    recorder.save(path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--lr", type=float, default=0.1, help="Adam step size (action units)")
    parser.add_argument("--offset", type=float, nargs=3, default=DEFAULT_OFFSET, metavar=("DX", "DY", "DZ"),
                        help="arm 0's goal relative to its start TCP [m]; arm 1's mirrored")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--usd", default=None, metavar="PATH", help="write the final rollout to this USD file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    start = time.perf_counter()
    rollout = DiffRollout(1, args.device, DiffConfig())
    rollout.set_tcp_goals(reach_goals(rollout, args.offset))
    losses = optimise(rollout, args.iterations, args.lr)
    print(f"loss {losses[0]:.5f} -> {losses[-1]:.5f} ({losses[0] / max(losses[-1], 1e-12):.1f}x lower) "
          f"in {time.perf_counter() - start:.1f} s")
    if args.usd:
        rollout.forward()  # the rollout of the final actions
        export_usd(rollout, args.usd)
        print(f"wrote {args.usd}")


if __name__ == "__main__":
    main()
