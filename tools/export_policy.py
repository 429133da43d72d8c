"""Export a trained SAC checkpoint's actor as one self-contained file for a robot cell.

The file holds the token builder (``bimanual_newton.deploy.build_tokens``: raw TCP, finger and
block pieces in the scene frame -> the env's tokens), the actor with its token features, the
shared actor's mirror pass and the tanh of the mean, and a ``deploy.json`` spec (slots, action
scale, TCP workspace from the checkpoint's configs). Load it with
``bimanual_newton.deploy.PolicyRunner(FILE)`` (no ``train/`` needed); inputs and outputs are listed
in that module's docstring.

Success looks like: ``wrote FILE (torchscript, 8 slots): exported actor vs checkpoint actor max
|diff| 1.2e-07 on 64 random states``; a bad value prints one line naming it and exits 2.

    python -m tools.export_policy runs/sac/best.pt --format torchscript --out policy.pt
    python -m tools.export_policy runs/sac/best.pt --format onnx --out policy.onnx
"""

from __future__ import annotations

import argparse
import json
import os
import warnings

import numpy as np
import torch
from torch import nn

from bimanual_newton.cli import ArgumentParser
from bimanual_newton.config import ActionConfig, config_from_dict
from bimanual_newton.deploy import INPUT_NAMES, OUTPUT_NAMES, SPEC_NAME, build_tokens, deploy_spec, load_exported
from bimanual_newton.config import SimConfig
from scenes.config import SceneConfig

FORMATS = ("torchscript", "onnx")
OPSET_RANGE = (14, 20)
CHECK_STATES = 64


class ExportedActor(nn.Module):
    """Raw pieces -> (action (N, 8), tokens (N, K, 24)): the checkpoint's deterministic policy."""

    def __init__(self, policy: nn.Module, hide_partner_arm: bool):
        super().__init__()
        self.policy, self.hide_partner_arm = policy, hide_partner_arm

    def forward(self, tcp_pos, tcp_vel, finger_width, block_pos, block_quat, goals, active):
        tokens = build_tokens(tcp_pos, tcp_vel, finger_width, block_pos, block_quat, goals, active,
                              self.hide_partner_arm)
        return self.policy(tokens, active, deterministic=True)[0], tokens


def parse_args(argv=None) -> argparse.Namespace:
    p = ArgumentParser(prog="python -m tools.export_policy", description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoint", help="a train.sac checkpoint (checkpoint.pt, best.pt)")
    p.add_argument("--format", choices=FORMATS, required=True)
    p.add_argument("--out", required=True, help="file to write")
    p.add_argument("--opset", type=int, default=17, help=f"ONNX opset, {OPSET_RANGE[0]} .. {OPSET_RANGE[1]}")
    args = p.parse_args(argv)
    if not OPSET_RANGE[0] <= args.opset <= OPSET_RANGE[1]:
        p.error(f"--opset {args.opset}: must be in [{OPSET_RANGE[0]}, {OPSET_RANGE[1]}]")
    if not os.path.isfile(args.checkpoint):
        p.error(f"CHECKPOINT {args.checkpoint}: no such file")
    out_dir = os.path.dirname(os.path.abspath(args.out))
    if not os.path.isdir(out_dir):
        p.error(f"--out {args.out}: directory {out_dir} does not exist")
    args.error = p.error
    return args


def load_actor(checkpoint: str) -> tuple[ExportedActor, dict]:
    """The checkpoint's actor wrapped with the token builder, and the deploy spec of its configs.

    ValueError (one line) for a file that is no SAC checkpoint. A toy-env checkpoint (``--env toy``)
    keeps the scene and ``ActionConfig`` sections but no ``SimConfig``: the default control period is used."""
    from train.checkpoint import load_checkpoint_file, upgrade_configs
    from train.policy import policy_from_state

    state = load_checkpoint_file(checkpoint, "cpu")  # CheckpointError (a ValueError): one line
    if "configs" not in state or "agent" not in state:
        raise ValueError(f"CHECKPOINT {checkpoint}: not a train.sac checkpoint (no configs / agent)")
    if state.get("algorithm", "sac") != "sac":
        raise ValueError(f"CHECKPOINT {checkpoint}: algorithm {state['algorithm']!r}, only SAC actors export")
    configs = upgrade_configs(state["configs"])
    env = configs["env"]
    scene = config_from_dict(SceneConfig, env.get("scene", {}), "SceneConfig")
    action = config_from_dict(ActionConfig, env.get("action", {}), "ActionConfig")
    sim = config_from_dict(SimConfig, env.get("sim", {}), "SimConfig")
    hide_arm = bool(env.get("task", {}).get("hide_partner_arm", False))
    policy = policy_from_state(state, "cpu").policy
    spec = deploy_spec(scene, action, sim.control_dt, scene.panda.arm_drive, hide_arm,
                       checkpoint=os.path.abspath(checkpoint), symmetry=configs["network"]["symmetry"],
                       env=configs["train"].get("env", "sim"),
                       hide_partner=bool(configs["network"].get("hide_partner")))
    return ExportedActor(policy, hide_arm).eval(), spec


def example_inputs(num_slots: int, n: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
    """Random raw pieces (N worlds) in a plausible range, at least one active block per world."""
    def r(*shape, scale=1.0):
        return scale * (2.0 * torch.rand(*shape, generator=generator) - 1.0)

    quat = torch.nn.functional.normalize(torch.randn(n, num_slots, 4, generator=generator), dim=-1)
    active = (torch.rand(n, num_slots, generator=generator) < 0.6).float()
    active[:, 0] = 1.0
    return (r(n, 2, 3, scale=0.5), r(n, 2, 3, scale=0.5), 0.04 + r(n, 2, scale=0.04), r(n, num_slots, 3, scale=0.5),
            quat, r(n, num_slots, 3, scale=0.5), active)


def export(actor: ExportedActor, spec: dict, fmt: str, out: str, opset: int = 17):
    """Write ``actor`` as TorchScript (traced) or ONNX (batch dimension dynamic) with ``spec`` inside, atomically."""
    example = example_inputs(spec["num_slots"], 2, torch.Generator().manual_seed(0))
    tmp = f"{out}.tmp"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer and exporter chatter about constants
        if fmt == "torchscript":
            traced = torch.jit.trace(actor, example, check_trace=False)
            torch.jit.save(traced, tmp, _extra_files={SPEC_NAME: json.dumps(spec)})
        else:
            import onnx

            batch = {name: {0: "batch"} for name in (*INPUT_NAMES, *OUTPUT_NAMES)}
            torch.onnx.export(actor, example, tmp, input_names=list(INPUT_NAMES), output_names=list(OUTPUT_NAMES),
                              dynamic_axes=batch, opset_version=opset, dynamo=False)
            model = onnx.load(tmp)
            model.metadata_props.add(key=SPEC_NAME, value=json.dumps(spec))
            onnx.checker.check_model(model, full_check=True)
            onnx.save(model, tmp)
    os.replace(tmp, out)


@torch.no_grad()
def max_difference(actor: ExportedActor, path: str, num_states: int = CHECK_STATES, seed: int = 1) -> float:
    """Largest |action difference| between ``actor`` and the exported file on random states."""
    run, spec = load_exported(path)
    example = example_inputs(spec["num_slots"], num_states, torch.Generator().manual_seed(seed))
    action, _ = run({name: x.numpy() for name, x in zip(INPUT_NAMES, example)})
    return float(np.abs(action - actor(*example)[0].numpy()).max())


def main(argv=None):
    args = parse_args(argv)
    try:
        actor, spec = load_actor(args.checkpoint)
    except ValueError as e:
        args.error(str(e))
    export(actor, spec, args.format, args.out, args.opset)
    diff = max_difference(actor, args.out)
    print(f"wrote {args.out} ({args.format}, {spec['num_slots']} slots): exported actor vs checkpoint actor "
          f"max |diff| {diff:.2g} on {CHECK_STATES} random states")


if __name__ == "__main__":
    main()
