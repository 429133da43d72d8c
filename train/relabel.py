"""Hindsight goal relabelling on the device (Li et al., ICRA 2023, Sec. IV-C).

For a fraction of a batch (0.8), the goals of a transition are replaced and its reward is
recomputed with the env's own rule (:func:`bimanual_newton.reward.compute_reward`):

- ``future`` (HER): every goal = the object's achieved position after a later step t' >= t of
  the same episode (``ReplayBuffer.future_rows``);
- ``object`` (object-centric): only objects that moved get that hindsight goal; any other object
  gets a fresh goal from the goal sampler (:func:`bimanual_newton.reward.sample_goals`, a uniformly
  chosen table, in the air with ``fresh_air_prob``), so the critic is not taught that leaving a
  block where it lies achieves it. "Moved": between t and t' (``moved_rule="window"``, the
  default, which learns far faster, see ``RelabelConfig.moved_rule``), or in step t itself, s to
  s', or at its goal after it (``"step"``, Alg. 1 as written; a nudge or a settle after t then
  no longer gives an untouched block a hindsight goal it already meets);
- ``none``: the batch is left as stored.

A goal-free part of the stored reward (the env's safety cost, ``Batch.cost``) is taken off every
recomputed reward too. A relabelled transition is never terminal: the env terminates only after its own goals were
held; under a new goal the sparse reward is 0 at the goal and bootstrapping stays unbiased.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

from bimanual_newton.config import TaskConfig
from bimanual_newton.reward import compute_reward, sample_goals
from scenes import spaces
from scenes.config import SceneConfig

from .replay import Batch, ReplayBuffer

RELABEL_MODES = ("object", "future", "none")
MOVED_RULES = ("step", "window")


@dataclass(frozen=True)
class RelabelConfig:
    mode: str = "object"
    """object (the paper's), future (HER) or none."""
    fraction: float = 0.8
    """Share of each batch that gets hindsight goals."""
    moved_distance: float = 0.002
    """An object moved when it travelled farther than this [m] (in step t, or from t to t')."""
    moved_rule: str = "window"
    """Which objects keep hindsight goals (``object`` mode): window (moved between t and t') or step
    (Alg. 1 as written: moved in step t, or at its goal after it). Window is the default because it
    learns: on the 1-block toy task evaluation success after 2400 iterations was 0.91-0.93 with it
    vs 0.13-0.16 with the step rule (same settings, side by side): before a grasp the block does not
    move, so the step rule gives every approach step a fresh goal and no hindsight signal."""
    fresh_air_prob: float = 0.0
    """Chance that a fresh goal is lifted U(0, goal_region[2]) into the air (the env's air goals; the
    reference draws most fresh goals in the air). 0: on the table, as the toy's goals."""

    def __post_init__(self):
        if self.mode not in RELABEL_MODES:
            raise ValueError(f"RelabelConfig.mode must be one of {RELABEL_MODES}, got {self.mode!r}")
        if not 0.0 <= self.fraction <= 1.0:
            raise ValueError(f"RelabelConfig.fraction must be in [0, 1], got {self.fraction}")
        if self.moved_distance < 0.0:
            raise ValueError(f"RelabelConfig.moved_distance must be >= 0, got {self.moved_distance}")
        if self.moved_rule not in MOVED_RULES:
            raise ValueError(f"RelabelConfig.moved_rule must be one of {MOVED_RULES}, got {self.moved_rule!r}")
        if not 0.0 <= self.fresh_air_prob <= 1.0:
            raise ValueError(f"RelabelConfig.fresh_air_prob must be in [0, 1], got {self.fresh_air_prob}")


def object_positions(tokens: torch.Tensor) -> torch.Tensor:
    """(..., K, 3) object positions (achieved goals) inside tokens (..., K, 24)."""
    return tokens[..., spaces.TOKEN_OBJECT][..., spaces.OBJ_POS]


def with_goals(tokens: torch.Tensor, goals: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Tokens with their goal part replaced by ``goals`` (..., K, 3); inactive slots stay zero."""
    out = tokens.clone()
    out[..., spaces.TOKEN_GOAL] = goals * mask.unsqueeze(-1)
    return out


def keeps_hindsight_goal(batch: Batch, achieved: torch.Tensor, config: RelabelConfig, task: TaskConfig) -> torch.Tensor:
    """(B, K) bool: objects that get their achieved position ``achieved`` (B, K, 3) at t' as goal.

    ``step``: the object moved more than ``moved_distance`` in step t (s to s'), or is within
    ``success_distance`` of its stored goal after it. ``window``: it moved more than
    ``moved_distance`` from s (step t) to ``achieved`` (after step t')."""
    start = object_positions(batch.tokens)
    if config.moved_rule == "window":
        return torch.linalg.vector_norm(achieved - start, dim=-1) > config.moved_distance
    after = object_positions(batch.next_tokens)
    moved = torch.linalg.vector_norm(after - start, dim=-1) > config.moved_distance
    at_goal = torch.linalg.vector_norm(after - batch.tokens[..., spaces.TOKEN_GOAL], dim=-1) <= task.success_distance
    return moved | at_goal


def hindsight_goals(batch: Batch, replay: ReplayBuffer, config: RelabelConfig, task: TaskConfig,
                    scene: SceneConfig, generator: torch.Generator | None = None) -> torch.Tensor:
    """(B, K, 3) relabelled goals for every transition of ``batch`` (``config.mode`` future or object)."""
    future = replay.future_rows(batch.row, batch.world, generator)
    achieved = object_positions(replay.next_tokens[future, batch.world])
    if config.mode == "future":
        return achieved
    keep = keeps_hindsight_goal(batch, achieved, config, task)
    table = torch.randint(0, 2, keep.shape, device=keep.device, generator=generator)
    air = None
    if config.fresh_air_prob > 0.0:
        air = torch.rand(keep.shape, device=keep.device, generator=generator) < config.fresh_air_prob
    fresh = sample_goals(table, batch.gap, task, scene, air=air, generator=generator)
    return torch.where(keep.unsqueeze(-1), achieved, fresh)


def relabel(batch: Batch, replay: ReplayBuffer, config: RelabelConfig, task: TaskConfig, scene: SceneConfig,
            generator: torch.Generator | None = None) -> Batch:
    """The batch with ``config.fraction`` of it relabelled, rewards recomputed (new Batch)."""
    if config.mode == "none" or config.fraction == 0.0:
        return batch
    goals = hindsight_goals(batch, replay, config, task, scene, generator)
    chosen = torch.rand(batch.reward.shape, device=batch.reward.device, generator=generator) < config.fraction
    goals = torch.where(chosen[:, None, None], goals, batch.tokens[..., spaces.TOKEN_GOAL])
    reward, _ = compute_reward(object_positions(batch.next_tokens), goals, batch.mask, task)
    if batch.cost is not None:
        reward = reward - batch.cost  # the goal-free safety cost stays whatever the goal
    return replace(
        batch,
        tokens=with_goals(batch.tokens, goals, batch.mask),
        next_tokens=with_goals(batch.next_tokens, goals, batch.mask),
        reward=torch.where(chosen, reward, batch.reward),
        terminated=torch.where(chosen, torch.zeros_like(batch.terminated), batch.terminated),
        relabelled=chosen,
    )


def n_step(batch: Batch, replay: ReplayBuffer, n: int, gamma: float, task: TaskConfig) -> Batch:
    """The batch's one-step transitions extended to n-step ones, after relabelling (new Batch).

    For a transition at step t it adds ``γ^j r_{t+j}`` for j = 1 .. n-1 while t + j is a stored step
    of the same episode and no earlier step terminated; each r_{t+j} is recomputed by the env's rule
    on the batch's (possibly relabelled) goals, so hindsight goals get their own n-step returns.
    s' becomes the observation after the last step taken (k <= n steps), ``discount`` = γ^k; an
    episode's end by truncation still bootstraps. A relabelled transition never terminates (as
    in :func:`relabel`); an original one terminates when the env terminated at a step taken.
    """
    if n <= 1:
        return replace(batch, discount=torch.full_like(batch.reward, gamma))
    mask = batch.mask
    goals = batch.tokens[..., spaces.TOKEN_GOAL]
    relabelled = batch.relabelled if batch.relabelled is not None else torch.zeros_like(batch.reward, dtype=torch.bool)
    left = replay.steps_left(batch.row, batch.world)
    ret, next_tokens, terminated = batch.reward, batch.next_tokens, batch.terminated
    discount = torch.full_like(ret, gamma)
    going = terminated == 0.0
    for j in range(1, n):
        row = (batch.row + j) % replay.rows
        ok = going & (left >= j)
        nt = with_goals(replay.next_tokens[row, batch.world], goals, mask)
        r, _ = compute_reward(object_positions(nt), goals, mask, task)
        r = r - replay.cost[row, batch.world]
        term = replay.terminated[row, batch.world] & ~relabelled
        ret = torch.where(ok, ret + discount * r, ret)
        next_tokens = torch.where(ok[:, None, None], nt, next_tokens)
        terminated = torch.where(ok, term.float(), terminated)
        discount = torch.where(ok, discount * gamma, discount)
        going = ok & ~term
    return replace(batch, reward=ret, next_tokens=next_tokens, terminated=terminated, discount=discount)
