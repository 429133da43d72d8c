"""Expert demonstrations for SAC (``--demos N``): a second replay that the scripted expert fills in
the training env itself, on the device, at the current curricula (Nair et al. 2018: HER with
demonstrations; Ball et al. 2023, RLPD: a fixed share of every batch from them, no pre-training).

:func:`collect_demos` runs the expert from a reset of every world and stores each step exactly as
the runner stores its own (:meth:`train.replay.ReplayBuffer.add_step`: final observations at
episode ends, terminated and truncated apart, episode bookkeeping for relabelling). Demo episodes
never move the curricula: the env's curricula and statistics are put back afterwards, as the
periodic evaluation does. The batch mixing is the learner's (``SACConfig.demo_fraction``,
:meth:`train.sac.SAC.make_batch`).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from .curricula import held_curricula
from .replay import ReplayBuffer, ReplayConfig


def demo_replay(transitions: int, env, device) -> ReplayBuffer:
    """A replay ring that holds ``transitions`` demo transitions of ``env``'s worlds (whole steps)."""
    steps = demo_steps(transitions, env.num_envs)
    return ReplayBuffer(ReplayConfig(capacity=steps * env.num_envs, max_rows=max(steps, 2)), env.num_envs,
                        env.max_objects, device)


def demo_steps(transitions: int, num_envs: int) -> int:
    """Env steps of every world that store at least ``transitions`` transitions."""
    return max(1, math.ceil(transitions / num_envs))


def expert_for(env) -> Callable:
    """The env's scripted expert as ``policy(obs)`` with ``reset(mask=None)``: the sim's
    :class:`bimanual_newton.expert.ScriptedExpert`, or the toy's hand-written solver."""
    from bimanual_newton.toy import ToyEnv, scripted_actions

    if isinstance(env, ToyEnv):
        def toy(obs):
            return scripted_actions(obs, env.config)

        toy.reset = lambda mask=None: None  # stateless: it reads the observation only
        return toy
    from bimanual_newton.expert.scripted import ScriptedExpert

    expert = ScriptedExpert(env)

    def sim(obs):
        return expert.act(obs)

    sim.reset = expert.reset
    return sim


@torch.no_grad()
def collect_demos(env, replay: ReplayBuffer, expert: Callable, transitions: int,
                  cut: ReplayBuffer | None = None) -> int:
    """Reset every world and store ``transitions`` (rounded up to whole steps of all worlds) of the
    expert into ``replay``; returns the env steps taken. The curricula hold still while it runs and
    come back with their statistics afterwards (:func:`train.curricula.held_curricula`), so demo
    episodes count for nothing; ``cut`` (the online replay) has its running episodes ended first, as
    the reset cuts them. The caller resets the env before training on."""
    if cut is not None:
        cut.end_episodes()
    replay.end_episodes()
    steps = demo_steps(transitions, env.num_envs)
    with held_curricula(env):
        obs = env.reset()
        expert.reset()
        for _ in range(steps):
            tokens, mask = obs.tokens.clone(), obs.object_mask.clone()
            action = expert(obs)
            result = env.step(action)
            obs = replay.add_step(tokens, mask, action, result)
            expert.reset(result[2] | result[3])  # the expert's state of worlds that just restarted
    replay.end_episodes()
    return steps
