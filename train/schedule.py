"""How many learner updates an iteration runs: the budget from the replay ratio, and the ramp
that keeps early transitions from being drawn far more often than later ones."""

from __future__ import annotations


def updates_for_ratio(replay_ratio: float, transitions: int, batch_size: int) -> int:
    """Updates per iteration that draw each of ``transitions`` new transitions ``replay_ratio``
    times on average: R = batch x updates / transitions, so round(R x transitions / batch), >= 1.

    E.g. R = 32, 1024 worlds, batch 4096: 32 x 1024 / 4096 = 8 updates per iteration."""
    return max(1, round(replay_ratio * transitions / batch_size))


def update_budget(train, num_envs: int, batch_size: int) -> tuple[int, float]:
    """(updates per iteration, the replay ratio they give) for one rank's ``num_envs`` worlds (each
    rank samples its own batches from its own replay): ``updates_per_iteration`` when set, else
    from ``replay_ratio``; the ratio is recomputed from the whole number of updates."""
    transitions = num_envs * train.steps_per_iteration
    updates = train.updates_per_iteration or updates_for_ratio(train.replay_ratio, transitions, batch_size)
    return updates, batch_size * updates / transitions


class UpdateSchedule:
    """A run's updates per iteration, resolved once (:func:`update_budget`), and the ramp that scales
    them by the replay's fill until it holds ``TrainConfig.update_ramp`` of its rows (the fraction
    carried over, so the count is exact on average)."""

    def __init__(self, train, num_envs: int, batch_size: int):
        self.updates_per_iteration, self.replay_ratio = update_budget(train, num_envs, batch_size)
        """Updates per iteration and the replay ratio (draws per stored transition) they give."""
        self.ramp = train.update_ramp
        self.credit = 0.0
        """Updates owed but not yet run."""

    def due(self, replay) -> int:
        """This iteration's updates, at ``replay``'s fill now."""
        scale = 1.0 if self.ramp <= 0.0 else min(1.0, replay.filled / (self.ramp * replay.rows))
        self.credit += self.updates_per_iteration * scale
        due = int(self.credit + 1e-9)
        self.credit -= due
        return due
