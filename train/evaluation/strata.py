"""Fixed-curriculum rounds until every (blocks, handovers) stratum has its episodes: one policy's counts.

For each block count n and each handover count h = 0..n the env's curriculum is set to n blocks
and opposite-goal probability h / n (p = 0: every goal local, p = 1: every goal on the other
table), then rounds of one episode per world (:func:`train.evaluation.first_episodes`) run until
the stratum (n, h) holds ``episodes`` episodes or the time limit passes. Every episode is counted
in the stratum its own goals decide (the env's ``num_handovers``), whichever target it was run
for, so a target already filled by its neighbours' rounds runs no round of its own. Given its
count h, which blocks need the handover is drawn the same way at every p, so episodes of one
stratum from different targets are alike.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from kernels.curriculum import CURRICULUM_GAP, CURRICULUM_OBJECTS, CURRICULUM_OPPOSITE
from bimanual_newton.contract import VecEnv
from scenes.layout import END_REASONS

from .rounds import Policy, Round, first_episodes


MAX_EMPTY_ROUNDS = 3
"""A target whose rounds add no episode to its stratum this many times in a row is given up."""


@dataclass
class Counts:
    """Episode counts of one policy, each (K+1, K+1) [objects, handovers] float64 (numpy)."""

    episodes: np.ndarray
    successes: np.ndarray
    length_sum: np.ndarray
    """Sum of the lengths (control steps) of the successful episodes."""
    ends: dict[str, np.ndarray] = field(default_factory=dict)
    """End reason -> (K+1, K+1) episodes that ended so."""
    rounds: int = 0
    steps: int = 0
    episode_steps: int = 0
    """Control steps of all counted episodes."""
    over_force_steps: int = 0
    """Of them, steps with a finger pressing past the safety force limit (envs measuring finger forces)."""

    @classmethod
    def zeros(cls, max_objects: int) -> Counts:
        z = lambda: np.zeros((max_objects + 1, max_objects + 1))  # noqa: E731
        return cls(z(), z(), z(), {reason: z() for reason in END_REASONS[1:]})

    def add(self, episodes: Round):
        """Count a round's finished episodes, each in its own (objects, handovers) stratum."""
        done = episodes.finished.cpu().numpy()
        n, h = episodes.objects.cpu().numpy()[done], episodes.handovers.cpu().numpy()[done]
        ok = episodes.success.cpu().numpy()[done]
        length = episodes.length.cpu().numpy()[done]
        end = episodes.end_reason.cpu().numpy()[done]
        np.add.at(self.episodes, (n, h), 1.0)
        np.add.at(self.successes, (n, h), ok.astype(float))
        np.add.at(self.length_sum, (n, h), np.where(ok, length, 0).astype(float))
        for code, reason in enumerate(END_REASONS):
            if reason in self.ends:
                np.add.at(self.ends[reason], (n, h), (end == code).astype(float))
        self.rounds += 1
        self.steps += episodes.steps
        self.episode_steps += int(length.sum())
        if episodes.over_force_steps is not None:
            self.over_force_steps += int(episodes.over_force_steps.cpu().numpy()[done].sum())

    def as_dict(self) -> dict:
        return {"episodes": self.episodes.tolist(), "successes": self.successes.tolist(),
                "length_sum": self.length_sum.tolist(), "ends": {k: v.tolist() for k, v in self.ends.items()},
                "rounds": self.rounds, "steps": self.steps, "episode_steps": self.episode_steps,
                "over_force_steps": self.over_force_steps}


def set_task(env: VecEnv, objects: int, opposite: float, gap: float):
    """Write the fixed curriculum's values (the next reset draws from them)."""
    values = torch.zeros(3)
    values[int(CURRICULUM_GAP)], values[int(CURRICULUM_OPPOSITE)], values[int(CURRICULUM_OBJECTS)] = gap, opposite, objects
    env.curriculum.copy_(values)


def targets(objects: list[int]) -> list[tuple[int, int]]:
    """The (blocks, handovers) strata to fill: every h = 0..n for each n."""
    return [(n, h) for n in objects for h in range(n + 1)]


def evaluate_strata(env: VecEnv, policy: Policy, objects: list[int], episodes: int, gap: float, max_minutes: float = 0.0,
                    check_every: int = 16, record_bodies: np.ndarray | None = None,
                    on_round: Callable[[int, int, Round], None] | None = None, log: Callable[[str], None] = print) -> Counts:
    """Rounds of ``policy`` on ``env`` until each stratum of :func:`targets` has ``episodes``
    episodes (or ``max_minutes`` passed: strata then keep what they have). The first round of each
    target records ``record_bodies`` (see :func:`first_episodes`); ``on_round(n, h, round)`` sees
    every round."""
    counts = Counts.zeros(env.max_objects)
    start = time.perf_counter()
    for n, h in targets(objects):
        first, empty = True, 0
        while counts.episodes[n, h] < episodes:
            if empty >= MAX_EMPTY_ROUNDS:
                log(f"stratum {n} blocks {h} handovers: no episode in {empty} rounds, given up")
                break
            if max_minutes > 0 and time.perf_counter() - start > 60 * max_minutes:
                log(f"time limit: stratum {n} blocks {h} handovers has {int(counts.episodes[n, h])} episodes")
                break
            set_task(env, n, h / n, gap)
            result = first_episodes(env, policy, check_every, record_bodies if first else None)
            before = counts.episodes[n, h]
            counts.add(result)
            empty = empty + 1 if counts.episodes[n, h] == before else 0
            if on_round is not None:
                on_round(n, h, result)
            first = False
        log(f"{n} blocks, {h} handovers: {int(counts.successes[n, h])}/{int(counts.episodes[n, h])} successes"
            f" ({counts.rounds} rounds, {time.perf_counter() - start:.0f} s)")
    return counts
