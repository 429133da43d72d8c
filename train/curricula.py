"""Stepping an env outside training (evaluation, expert demonstrations) without moving the
training curricula or statistics: :class:`OutsideEnv` picks the env (a second one like the
training env, or the training env), :func:`held_curricula` holds its curricula still meanwhile."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from contextlib import contextmanager

import torch

from scenes.layout import PACING

SIDE_ENV_SEED_OFFSET = 7919
"""The side env's seed is the training env's plus this."""


@contextmanager
def held_curricula(env, values: dict[int, float] | None = None) -> Iterator[None]:
    """Inside: ``env.curriculum`` at its current values (``values``: {slot: value} written over
    them, e.g. a fixed evaluation task) and frozen (the pacing's hold flag: no window closes, no
    episode joins a cohort, no rule fires), so every reset draws from the same task; on the way out
    ``curriculum``, ``curriculum_stats``, ``curriculum_pacing`` and ``episode_stats`` are put back as they were."""
    kept = (env.episode_stats, env.curriculum_stats, env.curriculum, env.curriculum_pacing)
    saved = [t.clone() for t in kept]
    with torch.no_grad():
        for slot, value in (values or {}).items():
            env.curriculum[slot] = value
        env.curriculum_pacing[PACING["hold"]] = 1.0
    try:
        yield
    finally:
        with torch.no_grad():
            for t, s in zip(kept, saved):
                t.copy_(s)


class OutsideEnv:
    """Where evaluation and demo collection step (``TrainConfig.side_env``): a second env of the
    training env's class, size and config, built on first use, so the training worlds keep their
    episodes; or, without it, the training env itself, whose worlds then restart afterwards."""

    def __init__(self, training_env, side_env: bool):
        self.training_env = training_env
        self.side_env = side_env
        self._env = None  # the second env, once built

    def get(self):
        """The env to step, its curricula set to the training env's each time."""
        if not self.side_env:
            return self.training_env
        env = self.training_env
        if self._env is None:
            try:  # its own seed: its episodes are not the training worlds' first ones
                config = dataclasses.replace(env.config, seed=env.config.seed + SIDE_ENV_SEED_OFFSET)
                self._env = type(env)(env.num_envs, str(env.torch_device), config)
            except RuntimeError as e:  # e.g. out of device memory: a long run goes on without it
                reason = str(e).splitlines()[0] if str(e) else type(e).__name__
                print(f"warning: no side env for evaluation and demos ({reason}); they step the training env, "
                      "whose worlds restart afterwards", flush=True)
                self.side_env = False
                return env
        with torch.no_grad():
            self._env.curriculum.copy_(env.curriculum)
        return self._env

    @property
    def stepped_training_env(self) -> bool:
        """Whether evaluation and demos step the training env (whose worlds must then restart)."""
        return not self.side_env

