"""Stepping the training env outside training (evaluation, expert demonstrations) without moving
its curricula or its statistics."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch

FROZEN_EPISODES = -1.0e9
"""Episode counts written into the curriculum statistics while held: no rule reaches its minimum
episode count, so no curriculum value moves (and no window is zeroed) however many episodes end."""


@contextmanager
def held_curricula(env, values: dict[int, float] | None = None) -> Iterator[None]:
    """Inside: ``env.curriculum`` at its current values (``values``: {slot: value} written over
    them, e.g. a fixed evaluation task) and frozen, so every reset draws from the same task; on the
    way out ``curriculum``, ``curriculum_stats`` and ``episode_stats`` are put back as they were."""
    kept = (env.episode_stats, env.curriculum_stats, env.curriculum)
    saved = [t.clone() for t in kept]
    with torch.no_grad():
        for slot, value in (values or {}).items():
            env.curriculum[slot] = value
        env.curriculum_stats[..., 1] = FROZEN_EPISODES
    try:
        yield
    finally:
        with torch.no_grad():
            for t, s in zip(kept, saved):
                t.copy_(s)
