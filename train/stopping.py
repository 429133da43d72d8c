"""When a run stops: its iteration and time limits, SIGINT or SIGTERM, and a streak of non-finite
updates; under several ranks every rank at the same iteration."""

from __future__ import annotations

import torch

from .distributed import Distributed


class NonFiniteLosses(RuntimeError):
    """Raised by :meth:`train.runner.Runner.run` after ``TrainConfig.max_nonfinite_streak`` non-finite updates in a row."""


class StopRule:
    """Reads the run's limits from ``train`` (a :class:`train.config.TrainConfig`)."""

    def __init__(self, train, distributed: Distributed, device: torch.device):
        self.train, self.distributed, self.device = train, distributed, device
        self.signalled = False
        """SIGINT or SIGTERM arrived: finish the iteration, then checkpoint and exit."""
        self.skipped_seen = 0
        """Updates the guard had skipped at the last logging point."""

    def on_signal(self, signum, frame):
        self.signalled = True

    def should_stop(self, iteration: int, seconds: float) -> bool:
        """Alone: every iteration. Under several ranks all must stop at the same iteration: the
        iteration limit is exact, rank 0's signal and time limit are agreed at logging points."""
        d = self.distributed
        if not d.active:
            return self.signalled or self.limit_reached(iteration, seconds)
        if self.iterations_done(iteration):
            return True
        at_log_point = iteration > 0 and iteration % self.train.log_every == 0
        return at_log_point and d.agree(self.signalled or self.limit_reached(iteration, seconds), self.device)

    def iterations_done(self, iteration: int) -> bool:
        return self.train.max_iterations > 0 and iteration >= self.train.max_iterations

    def limit_reached(self, iteration: int, seconds: float) -> bool:
        return self.iterations_done(iteration) or (self.train.max_minutes > 0 and seconds >= 60 * self.train.max_minutes)

    def check_nonfinite(self, guard, iteration: int):
        """At a logging point: say how many updates were skipped for non-finite values since the last
        one, and raise :class:`NonFiniteLosses` once a streak reached ``max_nonfinite_streak``."""
        limit = self.train.max_nonfinite_streak
        peak, skipped = int(guard.peak), int(guard.skipped)
        guard.peak.copy_(guard.streak)
        new = skipped - self.skipped_seen
        self.skipped_seen = skipped
        if new > 0 and self.distributed.is_main:
            print(f"warning: {new} updates skipped since the last log for a non-finite loss or result "
                  f"({skipped} in all, longest run {peak} in a row)", flush=True)
        if 0 < limit <= peak:
            raise NonFiniteLosses(
                f"stopped at iteration {iteration}: {peak} updates in a row had a non-finite loss or result "
                f"(TrainConfig.max_nonfinite_streak {limit}); every one was skipped, so the checkpoint holds the "
                f"last finite learner")
