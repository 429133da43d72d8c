"""``python -m train.sac`` (or ``python -m train``): the command line into a run, and what it says.

:func:`train.config.load_launch` reads the flags, the YAML and the checkpoint into a
:class:`train.config.RunConfig` (every field a flag ``--<section>.<field>``; see
:mod:`train.config` for the sections, the short flags and the layering);
:func:`train.runner.build_runner` builds the run from it; :meth:`train.runner.Runner.run` trains.
Quiet like the tools: Warp's module-load lines only with ``--verbose``.

Bad input (a value out of range, a missing file, a device this machine lacks, a corrupt or
mismatching checkpoint) ends the program with one line on stderr naming the flag and exit status 2
(:mod:`bimanual_newton.cli`); a run stopped by non-finite losses exits with status 1.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import sys
import time

import torch

from bimanual_newton.cli import configure_warp, one_line_errors
from bimanual_newton.config import finger_force_limit

from .checkpoint import CheckpointError, config_changes, describe
from .config import CHECKPOINT_NAME, PROG, Launch, describe_preset, load_launch, parse_args
from .distributed import init_distributed, shutdown_distributed
from .replay import Batch
from .runner import Runner, build_runner
from .stopping import NonFiniteLosses


def main(argv=None):
    """``python -m train.sac``; bad input exits with status 2 and one line (see the module docstring)."""
    args = parse_args(argv)
    if getattr(args, "train.env", None) != "toy":  # a toy run never loads the simulator
        configure_warp(args)  # Warp's module-load lines only with --verbose
    with one_line_errors(PROG):
        launch = load_launch(args)
    distributed, device = init_distributed(launch.config.train.device)
    config = launch.config
    if device is not None:
        config = dataclasses.replace(config, train=dataclasses.replace(config.train, device=device))
    try:
        with one_line_errors(PROG, (CheckpointError,)):
            runner = build_runner(config, distributed)
            start(runner, launch)
        if distributed.is_main:
            print(learner_line(runner), flush=True)
        if runner.device.type == "cpu" and distributed.is_main:
            print(cpu_estimate(runner, launch.preset), flush=True)
        path = os.path.join(runner.config.train.log_dir, CHECKPOINT_NAME)
        try:
            runner.run()
        except NonFiniteLosses as e:
            print(f"{PROG}: {e}; checkpoint {path}", file=sys.stderr, flush=True)
            raise SystemExit(1) from None
        if distributed.is_main:  # run() saved it on the way out
            print(f"checkpoint {path} at iteration {runner.iteration}"
                  f"{f' ({distributed.world_size} ranks)' if distributed.active else ''}", flush=True)
    finally:
        shutdown_distributed()
    return runner


def start(runner: Runner, launch: Launch):
    """Load the launch's checkpoint into the new run (``--resume``: everything; ``--init-from``: the
    learner) and say so on the main rank."""
    main_rank = runner.distributed.is_main
    if launch.resume:
        provenance = runner.load(launch.resume, launch.checkpoint)
        if main_rank:
            report_resume(launch.resume, launch.checkpoint, runner.config, provenance)
    elif launch.init_from:
        provenance = runner.init_from(launch.init_from, launch.checkpoint)
        if main_rank:
            safety = finger_force_limit(runner.config.env) is not None
            print(f"fine-tuning from {launch.init_from} ({launch.checkpoint['agent']['updates']:,} updates, written "
                  f"with {describe(provenance)}) into {runner.config.train.log_dir}"
                  f"{'; safety constraints on' if safety else ''}", flush=True)


def learner_line(runner: Runner) -> str:
    """How the updates will run: mode (and why), precision, batch and budget."""
    agent, sac = runner.agent, runner.agent.config
    cuda = runner.device.type == "cuda"
    precision = "bf16 autocast" if sac.bf16 and cuda else ("TF32" if sac.tf32 and cuda else "fp32")
    return (f"learner: {agent.update_mode} updates ({agent.update_mode_reason}), {precision}, batch {sac.batch_size}, "
            f"{runner.schedule.updates_per_iteration} per iteration (replay ratio {runner.schedule.replay_ratio:g}); "
            f"the active token slots only (of {runner.env.max_objects})")


def report_resume(path: str, saved: dict, config, provenance: dict | None):
    """Say where the run resumes, what wrote the checkpoint, and which saved settings the flags changed."""
    _, changed = config_changes(saved.get("configs") or {}, config.sections())
    c = saved["counters"]
    print(f"resumed {path} at iteration {c['iteration']}, {c['env_steps']:,} env steps (written with "
          f"{describe(provenance)})", flush=True)
    if changed:
        print(f"resume: the flags and YAML change {len(changed)} of the checkpoint's settings: {', '.join(changed)}",
              flush=True)


def cpu_estimate(runner: Runner, preset: str | None, probe_batch: int = 64) -> str:
    """What each iteration will cost on the CPU, measured before the run: two env steps (the run
    resets the env afterwards) and one update of a copy of the learner on a random batch of
    ``probe_batch`` rows, scaled to the batch size (an update's cost is about linear in it)."""
    env, agent = runner.env, runner.agent
    if agent.config.compile:
        return "CPU estimate: not measured under --compile"
    rng = torch.get_rng_state()
    action = torch.zeros(env.num_envs, env.num_actions, device=runner.device)
    env.reset()
    env.step(action)  # the first step may load modules
    start = time.perf_counter()
    env.step(action)
    env_s = time.perf_counter() - start
    probe = copy.deepcopy(agent)
    rows = min(probe_batch, agent.config.batch_size)
    batch = random_batch(rows, env.max_objects, runner.device)
    probe.update_batch(batch)  # Adam's state and first-call overheads
    start = time.perf_counter()
    probe.update_batch(batch)
    update_s = (time.perf_counter() - start) * agent.config.batch_size / rows
    torch.set_rng_state(rng)
    train, updates = runner.config.train, runner.schedule.updates_per_iteration
    iteration_s = train.steps_per_iteration * env_s + updates * update_s
    net = agent.network_config
    line = (f"CPU estimate: {iteration_s:.2f} s per iteration once updates start (env step {env_s:.2f} s x "
            f"{train.steps_per_iteration} + {updates} updates x {update_s:.2f} s at batch {agent.config.batch_size}, "
            f"width {net.width}, {net.layers} blocks); a progress line every {train.log_every} iterations, "
            f"~{train.log_every * iteration_s:.0f} s")
    if preset is None and train.log_every * iteration_s > 60:
        line += f"; --preset cpu sets CPU-sized ones ({describe_preset('cpu')})"
    return line


def random_batch(rows: int, max_objects: int, device) -> Batch:
    """A batch of random transitions (for timing only)."""
    from scenes import spaces

    z = lambda *shape: torch.zeros(*shape, device=device)  # noqa: E731
    tokens = torch.randn(2, rows, max_objects, spaces.TOKEN_DIM, device=device)
    return Batch(tokens=tokens[0], next_tokens=tokens[1], mask=torch.ones(rows, max_objects, device=device),
                 action=torch.rand(rows, spaces.ACTION_DIM, device=device) * 2 - 1, reward=z(rows),
                 terminated=z(rows), truncated=z(rows), gap=z(rows),
                 row=torch.zeros(rows, dtype=torch.long, device=device),
                 world=torch.zeros(rows, dtype=torch.long, device=device))


if __name__ == "__main__":
    main()
