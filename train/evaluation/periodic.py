"""The trainer's periodic evaluation and the best policy kept (``TrainConfig.eval_*``).

Every ``eval_every`` iterations the runner asks :meth:`PeriodicEvaluation.evaluate` for one
deterministic episode per world (:func:`~train.evaluation.rounds.first_episodes`, the code
``python -m train.evaluate`` counts with), at the training curricula or a fixed task, in the
:class:`~train.curricula.OutsideEnv`; :meth:`PeriodicEvaluation.keep_best` says when that is the
policy to save as ``best.pt``, and :meth:`PeriodicEvaluation.take_scalars` hands the ``eval/*``
scalars to the next log line.
"""

from __future__ import annotations

import torch

from ..curricula import OutsideEnv, held_curricula
from ..distributed import Distributed
from .rounds import first_episodes, stratum_table


def overall_success(table: torch.Tensor) -> float:
    """Successes over episodes of a (objects, handovers, [successes, episodes]) table (0 if empty)."""
    return float(table[..., 0].sum() / table[..., 1].sum().clamp(min=1))


def fixed_task(gap: float, opposite: float, objects: int) -> dict[int, float]:
    """{curriculum slot: value} an evaluation fixes (slots in ``VecEnv.curriculum`` order: gap,
    opposite-goal probability, object count); a negative gap or probability and 0 objects leave
    that curriculum's current value (``TrainConfig.eval_gap``, ``eval_opposite``, ``eval_objects``)."""
    fixed = {0: gap if gap >= 0.0 else None,
             1: opposite if opposite >= 0.0 else None,
             2: float(objects) if objects > 0 else None}
    return {i: v for i, v in fixed.items() if v is not None}


class PeriodicEvaluation:
    """Evaluates the agent every ``every`` iterations (0: never) at ``task`` (:func:`fixed_task`)
    and remembers the best evaluation of each curriculum stage."""

    def __init__(self, outside: OutsideEnv, agent, replay, distributed: Distributed, every: int,
                 task: dict[int, float]):
        self.outside, self.agent, self.replay, self.distributed = outside, agent, replay, distributed
        self.every, self.task = every, task
        self.steps = 0
        """Env steps the last :meth:`evaluate` took (it stops once every world has finished)."""
        self.best: dict | None = None
        """{"success", "curriculum", "iteration"} of the evaluation saved as ``best.pt`` (checkpointed)."""
        self._table: torch.Tensor | None = None  # the last table, until :meth:`take_scalars`

    def due(self, iteration: int) -> bool:
        return self.every > 0 and iteration % self.every == 0

    @torch.no_grad()
    def evaluate(self, check_every: int = 16) -> torch.Tensor:
        """One episode per world with the deterministic policy, in the outside env.

        Restarts every world of that env (``env.reset()``); when it is the training env the replay
        ends its running episodes there, so no "future" step crosses the cut (the caller restarts the
        training worlds, :meth:`train.runner.Runner.restart_if_stepped`). Nothing of the evaluation is stored.
        Stops once every world has finished its first episode, read every ``check_every`` steps (one
        host sync each; 0: always ``max_episode_length`` steps): later steps would count nothing. The
        env's ``curriculum``, ``episode_stats`` and ``curriculum_stats`` are restored afterwards (the
        sim's step advances its curricula), so the curricula and the training statistics see
        training episodes only. Returns the (K+1, K+1, 2) table [objects, handovers] =
        (successes, episodes) of every rank, each world's first episode counted once; :attr:`steps`
        is the number of env steps it took.
        """
        env = self.outside.get()
        if env is self.outside.training_env:
            self.replay.end_episodes()

        def policy(obs):
            return self.agent.act(obs.tokens, obs.object_mask, deterministic=True)

        with held_curricula(env, self.task):
            episodes = first_episodes(env, policy, check_every)
        self.steps = episodes.steps
        self._table = self.distributed.sum_(stratum_table(episodes, env.max_objects)).cpu()
        return self._table

    def keep_best(self, table: torch.Tensor, iteration: int) -> bool:
        """Whether ``table`` is the policy to save as ``best.pt`` (remembered as :attr:`best`): it beats
        the best evaluation at the same curriculum values, or the curricula moved on since (they only
        advance, so a later stage is the harder task). Success on a fresh SAC run swings by several
        points between evaluations; this keeps the policy a user wants rather than whichever the time
        limit happened to stop at."""
        success = overall_success(table)
        curriculum = self.outside.training_env.curriculum.tolist()
        if self.best is not None and self.best["curriculum"] == curriculum and success <= self.best["success"]:
            return False
        self.best = {"success": success, "curriculum": curriculum, "iteration": iteration}
        return True

    def take_scalars(self) -> dict[str, float]:
        """``eval/success``, ``eval/steps`` and ``eval/n{n}_h{h}`` of the last evaluation, once (empty
        until the next one), for the next log line."""
        if self._table is None:
            return {}
        table, self._table = self._table, None
        scalars = {"eval/success": overall_success(table), "eval/steps": self.steps}
        for n, h in (table[..., 1] > 0).nonzero().tolist():
            scalars[f"eval/n{n}_h{h}"] = float(table[n, h, 0] / table[n, h, 1])
        return scalars
