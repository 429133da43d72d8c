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

from scenes.layout import CURRICULUM_SLOTS, OBJECT_COUNT_EPS, PACING

from .curricula import held_curricula
from .replay import ReplayBuffer, ReplayConfig


COLLECTIONS_KEPT = 2
"""The demo ring holds this many of the longest collections (one time limit at the final count):
collections at smaller counts are shorter, so it keeps more of them (at 1 block of 8, 16)."""


def demo_replay(transitions: int, env, device) -> ReplayBuffer:
    """A replay ring for the demos of ``env``'s worlds: :data:`COLLECTIONS_KEPT` collections of the
    most steps one can take (``transitions`` or the longest time limit, ``env.max_episode_length``).
    Rows are drawn uniformly, so the recent collections weigh as the steps they hold: the ring keeps
    the counts up to the current one, newest first (at 4096 worlds x 8 slots, 1,600 rows: ~11 GB)."""
    steps = COLLECTIONS_KEPT * max(demo_steps(max(transitions, 0), env.num_envs), env.max_episode_length)
    return ReplayBuffer(ReplayConfig(capacity=steps * env.num_envs, max_rows=max(steps, 2)), env.num_envs,
                        env.max_objects, device)


def demo_steps(transitions: int, num_envs: int) -> int:
    """Env steps of every world that store at least ``transitions`` transitions."""
    return max(1, math.ceil(transitions / num_envs))


def time_limit_now(env) -> int:
    """Control steps an episode may last at ``env``'s current object count (its fractional part
    rounds up: the larger episodes must be able to finish)."""
    task = env.config.task
    count = float(env.curriculum[CURRICULUM_SLOTS.index("object_count")])
    slots = env.max_objects if task.time_limit_per_slot else max(1, math.ceil(count - OBJECT_COUNT_EPS))
    return task.steps_per_object * slots


def demo_collection_steps(transitions: int, env) -> int:
    """Env steps one collection runs: enough for ``transitions`` (-1: none asked) and at least one
    time limit at the current count, so the expert's episodes there can finish."""
    return max(demo_steps(max(transitions, 0), env.num_envs), time_limit_now(env))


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
def collect_demos(env, replay: ReplayBuffer, expert: Callable, steps: int,
                  cut: ReplayBuffer | None = None) -> int:
    """Reset every world and store ``steps`` env steps of every world of the expert into ``replay``
    (:func:`demo_collection_steps`); returns ``steps``. The curricula hold still while it runs and
    come back with their statistics afterwards (:func:`train.curricula.held_curricula`), so demo
    episodes count for nothing; ``cut`` (the online replay) has its running episodes ended first, as
    the reset cuts them. The caller resets the env before training on."""
    if cut is not None:
        cut.end_episodes()
    replay.end_episodes()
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


class DemoCollection:
    """What tops the demo replay up (``TrainConfig.demos``): the expert in the outside env
    (:class:`train.curricula.OutsideEnv`) at the current curricula, for ``transitions`` or one
    time limit at the current count, whichever is longer; and the curriculum changes it followed."""

    def __init__(self, outside, transitions: int, pacing: torch.Tensor):
        self.outside, self.transitions, self.pacing = outside, transitions, pacing
        self.expert = None  # built for the outside env on the first collection
        self.changes_seen = 0.0
        """Curriculum changes (``PACING["changes"]``) the demo replay has followed."""

    def collect(self, demos: ReplayBuffer, replay: ReplayBuffer):
        """One collection into ``demos``; ``replay`` (the online one) has its episodes cut when the
        collection steps the training env."""
        env = self.outside.get()
        if self.expert is None:
            self.expert = expert_for(env)
        collect_demos(env, demos, self.expert, demo_collection_steps(self.transitions, env),
                      cut=replay if env is self.outside.training_env else None)
        self.followed()

    def followed(self):
        """The demo replay is at the current curricula (after a collection, or a resume)."""
        self.changes_seen = float(self.pacing[PACING["changes"]])

    def curricula_changed(self) -> bool:
        """Whether a curriculum value changed since the demo replay last followed (one host read)."""
        return float(self.pacing[PACING["changes"]]) != self.changes_seen
