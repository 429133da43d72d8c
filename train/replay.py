"""Replay ring on the device, laid out (rows, worlds), that knows each transition's episode.

Row ``r`` holds the transitions of one collection step, one column per world, so a world's
episode is a run of consecutive rows (wrapping). For every transition the ring keeps its step
``t`` within the episode and the episode's slot ``e = episode count mod rows``; per (world, slot)
it keeps the last stored step of that episode. A "future" step of a transition at row ``r`` is
then row ``r + (t' - t)`` with ``t <= t' <= last``, always inside the same episode: the next
episode of that world starts after ``last``, and a slot is reused only ``rows`` episodes later,
when every row of the old episode has been overwritten. No host sync: every index is a tensor.

Terminated and truncated are kept apart (SAC bootstraps through truncation). A transition whose
end reason is "non-finite state", or any of whose stored values (s, s', action, reward, gap) is
not finite, is written but flagged invalid: it is never sampled, neither as a transition nor as a
future step (its episode's last step stays the one before it, and the next step starts a new one).
Sampling is exact: uniform over the valid transitions of the filled rows (a prefix sum of the
valid flags, no redraws and no host sync).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from scenes import spaces
from scenes.layout import END_REASONS

END_NONFINITE = END_REASONS.index("non-finite state")


@dataclass(frozen=True)
class ReplayConfig:
    capacity: int = 4_000_000
    """Transitions kept (rounded down to whole collection steps of all worlds)."""
    max_rows: int = 10_000
    """At most this many collection steps are kept (bounds memory when there are few worlds)."""

    def __post_init__(self):
        if self.capacity < 1:
            raise ValueError(f"ReplayConfig.capacity must be >= 1, got {self.capacity}")
        if self.max_rows < 2:
            raise ValueError(f"ReplayConfig.max_rows must be >= 2, got {self.max_rows}")


@dataclass
class Batch:
    """Sampled transitions; B = batch size, K = object slots."""

    tokens: torch.Tensor  # (B, K, 24) observation s with goal g
    next_tokens: torch.Tensor  # (B, K, 24) s' (the final observation of a finished world)
    mask: torch.Tensor  # (B, K) active slots (the same in s and s')
    action: torch.Tensor  # (B, 8)
    reward: torch.Tensor  # (B,)
    terminated: torch.Tensor  # (B,) float 1.0: s' is terminal (no bootstrap)
    truncated: torch.Tensor  # (B,) float 1.0: the episode was cut off after s' (bootstrap)
    gap: torch.Tensor  # (B,) table gap of the episode [m]
    row: torch.Tensor  # (B,) long, where it came from
    world: torch.Tensor  # (B,) long
    discount: torch.Tensor | None = None  # (B,) gamma^k of an n-step target over k steps (None: gamma)
    relabelled: torch.Tensor | None = None  # (B,) bool, goals replaced by relabelling (None: none)
    cost: torch.Tensor | None = None  # (B,) goal-free part taken off the reward (the env's safety cost; None: 0)
    groups: tuple[tuple[int, int, int], ...] | None = None
    """(start, end, slots): row ranges the networks run at their own slot count (None: every row at K)."""


class ReplayBuffer:
    def __init__(self, config: ReplayConfig, num_envs: int, max_objects: int, device):
        self.config, self.num_envs, self.device = config, num_envs, torch.device(device)
        self.rows = rows = max(2, min(config.capacity // num_envs, config.max_rows))
        n, k, dev = num_envs, max_objects, self.device
        z = lambda *shape, dtype=torch.float32: torch.zeros(*shape, dtype=dtype, device=dev)  # noqa: E731
        self.tokens = z(rows, n, k, spaces.TOKEN_DIM)
        self.next_tokens = z(rows, n, k, spaces.TOKEN_DIM)
        self.mask = z(rows, n, k)
        self.action = z(rows, n, spaces.ACTION_DIM)
        self.reward = z(rows, n)
        self.terminated = z(rows, n, dtype=torch.bool)
        self.truncated = z(rows, n, dtype=torch.bool)
        self.valid = z(rows, n, dtype=torch.bool)
        self.gap = z(rows, n)
        self.cost = z(rows, n)
        self.step = z(rows, n, dtype=torch.long)  # t within the episode
        self.slot = z(rows, n, dtype=torch.long)  # episode count mod rows
        self.last_step = torch.full((n, rows), -1, dtype=torch.long, device=dev)  # per (world, slot)
        self._t = z(n, dtype=torch.long)  # step of the running episode, per world
        self._episodes = z(n, dtype=torch.long)  # episodes begun, per world
        self._worlds = torch.arange(n, device=dev)
        self.head = 0  # next row to write (host int: advanced once per add, no sync)
        self.added = 0  # rows written so far
        self.slot_extent = z((), dtype=torch.long)
        """1 + the last active slot of any transition ever stored (0-d, on the device): every stored
        row's active slots lie in the first ``slot_extent`` (the learner runs only those)."""
        self.extent = z(rows, n, dtype=torch.uint8)
        """Per transition: 1 + its last active slot, at least 1 (the slots its own row needs)."""

    @property
    def filled(self) -> int:
        return min(self.added, self.rows)

    def __len__(self) -> int:
        return self.filled * self.num_envs

    def add(self, tokens, mask, action, reward, next_tokens, terminated, truncated, end_reason, gap, cost=None):
        """Store one collection step of every world (copies; the env's views may be overwritten).

        Args: tokens/next_tokens (N, K, 24), mask (N, K), action (N, 8), reward (N,),
        terminated/truncated (N,) bool, end_reason (N,) int (``scenes.layout.END_REASONS``), gap (N,) [m],
        cost (N,) the goal-free part already taken off ``reward`` (``info["safety_cost"]``; None: 0),
        which relabelling takes off every recomputed reward too.
        """
        r = self.head
        valid = (end_reason != END_NONFINITE) & finite_rows(tokens, next_tokens, action, reward, gap)
        self.tokens[r] = tokens
        self.next_tokens[r] = next_tokens
        self.mask[r] = mask
        self.action[r] = action
        self.reward[r] = reward
        self.terminated[r] = terminated
        self.truncated[r] = truncated
        self.valid[r] = valid
        self.gap[r] = gap
        extent = row_extent(mask)
        torch.maximum(self.slot_extent, extent.amax(), out=self.slot_extent)
        self.extent[r] = extent.clamp(min=1).to(torch.uint8)
        if cost is None:
            self.cost[r].zero_()
        else:
            self.cost[r] = cost
        slot = self._episodes % self.rows
        self.step[r] = self._t
        self.slot[r] = slot
        # Last valid step of the running episode; a new episode's slot starts afresh at t = 0.
        previous = torch.where(self._t == 0, torch.full_like(self._t, -1), self.last_step[self._worlds, slot])
        self.last_step[self._worlds, slot] = torch.where(valid, self._t, previous)
        done = terminated | truncated | ~valid
        self._t = torch.where(done, torch.zeros_like(self._t), self._t + 1)
        self._episodes = self._episodes + done.long()
        self.head = (r + 1) % self.rows
        self.added += 1

    def add_step(self, tokens, mask, action, result):
        """Store one env step of every world: ``tokens``/``mask`` acted on (copies), ``action``, and
        ``result`` as ``env.step`` returned it; s' of a finished world is its final observation (the
        step's auto-reset already wrote the next episode's). Returns the next observation."""
        obs, reward, terminated, truncated, info = result
        done = (terminated | truncated).view(-1, 1, 1)
        next_tokens = torch.where(done, info["final_observation"].tokens, obs.tokens)
        self.add(tokens, mask, action, reward, next_tokens, terminated, truncated, info["end_reason"], info["table_gap"],
                 cost=info.get("safety_cost"))
        return obs

    def end_episodes(self):
        """Cut every world's running episode after its last stored step (before an ``env.reset()``
        outside the stored stream, e.g. evaluation): the next stored step starts a new episode."""
        begun = self._t > 0
        self._t = torch.zeros_like(self._t)
        self._episodes = self._episodes + begun.long()

    def extent_counts(self) -> torch.Tensor:
        """(K + 1,) long on the device: valid stored transitions per :attr:`extent` (entry 0 is 0)."""
        extent = self.extent[: self.filled].reshape(-1).long()
        counts = torch.zeros(self.mask.shape[-1] + 1, dtype=torch.long, device=self.device)
        return counts.scatter_add_(0, extent, self.valid[: self.filled].reshape(-1).long())

    def sample_indices(self, batch_size: int, generator: torch.Generator | None = None, extent: int | None = None):
        """(row, world) of ``batch_size`` transitions drawn uniformly from the valid ones of the filled
        rows (with ``extent``: from those whose :attr:`extent` is that).

        The k-th valid entry (k uniform in [0, valid count)) is found by a binary search in the prefix
        sum of the valid flags: exact, on the device. If no transition is valid at all (every world
        went non-finite) entry 0 is returned, and the learner's non-finite guard skips that update."""
        if self.added == 0:
            raise RuntimeError("ReplayBuffer.sample on an empty buffer")
        valid = self.valid[: self.filled]
        if extent is not None:
            valid = valid & (self.extent[: self.filled] == extent)
        counts = torch.cumsum(valid.reshape(-1), 0)  # (filled x N,) valid entries so far
        u = torch.rand(batch_size, device=self.device, generator=generator, dtype=torch.float64)
        k = torch.minimum((u * counts[-1]).long(), counts[-1] - 1)  # in [0, valid count)
        flat = torch.searchsorted(counts, k, right=True).clamp(max=counts.numel() - 1)
        return flat // self.num_envs, flat % self.num_envs

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> Batch:
        row, world = self.sample_indices(batch_size, generator)
        return self.gather(row, world)

    def sample_groups(self, groups: tuple[tuple[int, int], ...], generator: torch.Generator | None = None) -> Batch:
        """One batch of ``rows`` transitions of each (extent, rows) group, drawn uniformly among the
        valid transitions of that extent, the groups one after another."""
        drawn = [self.sample_indices(rows, generator, extent) for extent, rows in groups if rows > 0]
        drawn = drawn or [self.sample_indices(0, generator)]
        return self.gather(torch.cat([row for row, _ in drawn]), torch.cat([world for _, world in drawn]))

    def gather(self, row: torch.Tensor, world: torch.Tensor) -> Batch:
        return Batch(tokens=self.tokens[row, world], next_tokens=self.next_tokens[row, world],
                     mask=self.mask[row, world], action=self.action[row, world], reward=self.reward[row, world],
                     terminated=self.terminated[row, world].float(), truncated=self.truncated[row, world].float(),
                     gap=self.gap[row, world], cost=self.cost[row, world], row=row, world=world)

    def future_rows(self, row: torch.Tensor, world: torch.Tensor, generator: torch.Generator | None = None):
        """A row of a uniformly drawn step t' in [t, last] of the same episode, for each (row, world)."""
        t = self.step[row, world]
        last = self.last_step[world, self.slot[row, world]].clamp(min=t)
        u = torch.rand(row.shape, device=self.device, generator=generator)
        offset = (u * (last - t + 1).float()).long().clamp(max=last - t)
        return (row + offset) % self.rows

    def steps_left(self, row: torch.Tensor, world: torch.Tensor) -> torch.Tensor:
        """(B,) stored steps after each (row, world) in its episode: ``last - t`` (0 at its last step)."""
        t = self.step[row, world]
        return (self.last_step[world, self.slot[row, world]] - t).clamp(min=0)

    def state_dict(self) -> dict:
        return {"rows": self.rows, "num_envs": self.num_envs}


def row_extent(mask: torch.Tensor) -> torch.Tensor:
    """(...,) long: 1 + the index of each row's last active slot of ``mask`` (..., K) (0: none)."""
    position = torch.arange(1, mask.shape[-1] + 1, device=mask.device)
    return torch.where(mask > 0.5, position, 0).amax(-1)


def slot_extent(mask: torch.Tensor) -> torch.Tensor:
    """0-d long: 1 + the index of the last active slot of any row of ``mask`` (..., K) (0: none).

    An upper bound of every row's active slots that never drops one, prefix or not."""
    return row_extent(mask).amax() if mask.numel() else torch.zeros((), dtype=torch.long, device=mask.device)


def trim_slots(batch: Batch, slots: int) -> Batch:
    """``batch`` with its tokens and mask cut to the first ``slots`` slots (views; the other fields
    shared). Exact when no row has an active slot at or past ``slots``: inactive slots change no
    network output."""
    return dataclasses.replace(batch, tokens=batch.tokens[:, :slots], next_tokens=batch.next_tokens[:, :slots],
                               mask=batch.mask[:, :slots])


def finite_rows(tokens, next_tokens, action, reward, gap) -> torch.Tensor:
    """(N,) bool: every stored value of world n's transition is finite."""
    finite = torch.isfinite(tokens).flatten(1).all(1) & torch.isfinite(next_tokens).flatten(1).all(1)
    return finite & torch.isfinite(action).all(1) & torch.isfinite(reward) & torch.isfinite(gap)
