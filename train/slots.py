"""Which token slots the learner runs, and how the next batch splits by slot extent.

The object curriculum starts at 1 block of 8, so running only the slots any stored or acted-on
transition uses saves most of the update's arithmetic while it climbs."""

from __future__ import annotations

import random

import torch

from .replay import slot_extent
from .sac import slot_plan


class LearnerSlots:
    def __init__(self, max_objects: int, seed: int):
        self.count = max_objects
        """Token slots the learner runs: the first ones, holding every active slot of the observation
        acted on and of every stored transition (all of them until :meth:`cover` first runs)."""
        self.seed = seed
        self._extent_counts: tuple[list[int], list[int] | None] | None = None
        """Stored transitions per slot extent, of the replay and the demo replay: read once per
        iteration (:meth:`plans`; :meth:`forget_counts` when the replay grew)."""

    def cover(self, mask: torch.Tensor, replay, demos=None) -> int:
        """Set :attr:`count` to cover ``mask`` (about to be acted on and stored), ``replay`` and
        ``demos``: one host read per env step."""
        extent = torch.maximum(replay.slot_extent, slot_extent(mask))
        if demos is not None:
            extent = torch.maximum(extent, demos.slot_extent)
        self.count = int(extent.clamp(min=1))
        return self.count

    def forget_counts(self):
        self._extent_counts = None

    def plans(self, agent, replay, demos=None) -> tuple:
        """(online, demo) row groups of ``agent``'s next update (:func:`train.sac.slot_plan`) from the
        stored counts per extent and a uniform draw seeded by the update count."""
        if self._extent_counts is None:
            self._extent_counts = (replay.extent_counts().tolist(),
                                   None if demos is None else demos.extent_counts().tolist())
        online_counts, demo_counts = self._extent_counts
        cfg = agent.config
        n_demo = agent.demo_rows() if demos is not None else 0
        draw = random.Random(self.seed * 1_000_003 + agent.updates)
        online = slot_plan(online_counts, cfg.batch_size - n_demo, cfg.slot_group_quanta, draw.random())
        demo = slot_plan(demo_counts, n_demo, cfg.slot_group_quanta, draw.random()) if n_demo else ()
        return online, demo
