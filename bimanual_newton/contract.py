"""The env contract: what ``reset()`` and ``step()`` return, and what the learner uses of an env.

Torch only (no Warp, Newton or MuJoCo), so the pure-torch toy env (:mod:`bimanual_newton.toy`) and
the learner's code import it without loading the simulator. :class:`bimanual_newton.env.BimanualEnv`
and :class:`bimanual_newton.toy.ToyEnv` both satisfy :class:`VecEnv` (``tests/test_layers.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import torch


@dataclass
class Observation:
    """Torch views of the observation buffers (layout: :mod:`bimanual_newton.spaces`)."""

    policy: torch.Tensor
    robot: torch.Tensor
    objects: torch.Tensor
    desired_goal: torch.Tensor
    achieved_goal: torch.Tensor
    object_mask: torch.Tensor
    tokens: torch.Tensor

    def as_dict(self) -> dict[str, torch.Tensor]:
        return dict(self.__dict__)


@runtime_checkable
class VecEnv(Protocol):
    """Exactly what :class:`train.runner.Runner` and :mod:`train.evaluation` use of an env.

    N worlds step in lockstep and restart inside ``step`` when their episode ends; every tensor
    lives on ``torch_device`` and is overwritten in place by the next call. (Recording an
    evaluation's bodies, ``first_episodes(record_bodies=...)``, also reads the sim env's ``sim``.)
    """

    num_envs: int
    """N, worlds."""
    num_actions: int
    """Action size per world (``spaces.ACTION_DIM``)."""
    max_objects: int
    """K, object slots per world."""
    max_episode_length: int
    """Most control steps an episode can last (the longest time limit)."""
    config: Any
    """The env's configs; the learner reads ``config.task`` (``TaskConfig``) and ``config.scene`` (``SceneConfig``)."""
    info: dict[str, Any]
    """The last ``step``'s info dict (the same dict every step): "success", "num_objects",
    "num_handovers", "episode_length", "end_reason" (``scenes.layout.END_REASONS`` codes), "table_gap"
    (N,) and "final_observation" (the :class:`Observation` each world ended the step with)."""
    advance_curriculum_in_step: bool
    """False: ``step`` only counts episodes and the caller moves the curricula (:meth:`advance_curriculum`)."""

    @property
    def torch_device(self) -> torch.device: ...

    @property
    def curriculum(self) -> torch.Tensor:
        """(3,) float32 table gap [m], opposite-goal probability, object count; written in place
        (the next reset draws from it)."""
        ...

    @property
    def curriculum_stats(self) -> torch.Tensor:
        """(K + 1, K + 1, 2) float32 [successes, episodes] per (objects, handovers) in the
        curricula's window."""
        ...

    @property
    def episode_stats(self) -> torch.Tensor:
        """(K + 1, K + 1, 2) float32 [successes, episodes] since :meth:`clear_episode_stats`."""
        ...

    @property
    def curriculum_values(self) -> dict[str, float]:
        """``curriculum`` by name: "table_gap", "opposite_goal_prob", "object_count" (reads the device)."""
        ...

    def reset(self) -> Observation:
        """Start a new episode in every world."""
        ...

    def step(self, actions: torch.Tensor) -> tuple[Observation, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, Any]]:
        """(N, num_actions) actions in [-1, 1] -> (observation, reward (N,), terminated (N,) bool,
        truncated (N,) bool, info)."""
        ...

    def clear_episode_stats(self) -> None: ...

    @property
    def curriculum_pacing(self) -> torch.Tensor:
        """(``kernels.curriculum.PACING_SIZE``,) float32, the curricula's cohort window."""
        ...

    def restart_cohort(self) -> None:
        """Open a new cohort window now with empty statistics (after cutting the running episodes)."""
        ...

    def advance_curriculum(self, stats: torch.Tensor, pacing: torch.Tensor) -> None:
        """One pacing step of the curriculum rules on ``stats`` (shaped as ``curriculum_stats``) and
        ``pacing`` (as ``curriculum_pacing``)."""
        ...
