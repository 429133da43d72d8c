"""rsl-rl's ``VecEnv`` over a :class:`~bimanual_newton.env.BimanualEnv` (rsl-rl-lib 5.5 contract).

``RslRlVecEnv(env)`` lets ``rsl_rl.runners.OnPolicyRunner`` (PPO, distillation) drive our env::

    env = RslRlVecEnv(make_env(4096, device="cuda"))
    runner = OnPolicyRunner(env, train_cfg, log_dir, device="cuda:0")
    runner.learn(1000)

What rsl-rl gets, and how much is copied:

- observations: a ``TensorDict`` with groups ``"policy"`` and ``"critic"`` (both the flat policy
  observation, :func:`bimanual_newton.spaces.policy_dim` floats per world; the same tensor under
  both keys). It is a *snapshot*, one copy per step: the runner keeps the observation it passed to
  ``act()`` and stores it only after the next ``step()``, which overwrites the env's buffer in place.
  A view would store s_{t+1} in place of s_t.
- rewards (N,) float32, ``extras["time_outs"]`` (N,) bool (= truncated) and dones (N,) int32
  (the env's reset mask, terminated | truncated; rsl-rl compares it with ``== 1`` / ``> 0`` and
  stores it as uint8): zero-copy views, valid until the next ``step()``, which is as long as
  rsl-rl reads them.
- ``episode_length_buf``: the env's per-world step counter (int32) itself; assigning to the
  attribute (as ``learn(init_at_random_ep_len=True)`` does) writes into the env's counter and
  leaves the episodes it cuts short out of the curricula's success statistics (``env.episode.episode_counts``).
- ``extras["log"]``: a new dict of 0-d tensors every step (the runner keeps all of them until the
  end of the iteration and logs their mean); computed on the device, no host synchronisation.

Finished worlds restart inside ``step()``; the observation returned for them is the first one of
the new episode (rsl-rl bootstraps time-outs from the value of the observation before the step).
All torch work here runs on torch's current stream, which the env also launches on.
"""

from __future__ import annotations

import torch
import warp as wp
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from .contract import Observation
from .env import BimanualEnv

OBS_GROUPS = ("policy", "critic")
"""Observation groups of every returned TensorDict (both: the flat policy observation)."""


class RslRlVecEnv(VecEnv):
    """``rsl_rl.env.VecEnv`` view of a :class:`BimanualEnv`; resets every world once on creation.

    Args:
        env: The environment to wrap (its ``step``/``reset`` are the only ones driving it).
    """

    def __init__(self, env: BimanualEnv):
        self.env = env
        self.num_envs = env.num_envs
        self.num_actions = env.num_actions
        self.max_episode_length = int(env.max_episode_length)
        """Longest episode (control steps): ``steps_per_object * objects_final``; a world with fewer
        objects ends earlier (``steps_per_object`` per object of that world). With
        ``TaskConfig.time_limit_per_slot``: ``steps_per_object * max_objects`` in every world."""
        self.device = env.torch_device
        self.cfg = env.config
        self._episode_step = wp.to_torch(env.episode.episode_step)
        self._episode_counts = wp.to_torch(env.episode.episode_counts)
        self._dones = wp.to_torch(env.outputs.done)
        self._success = env.info["success"]
        self._curriculum = env.info["curriculum"]
        self._success_rate = torch.zeros((), dtype=torch.float32, device=self.device)
        self._obs: Observation = env.reset()

    # --- rsl_rl.env.VecEnv ------------------------------------------------------------
    @property
    def episode_length_buf(self) -> torch.Tensor:
        """(N,) int32 control steps into the current episode; the env's own counter (a view)."""
        return self._episode_step

    @episode_length_buf.setter
    def episode_length_buf(self, value: torch.Tensor):
        """Set the step counters (``init_at_random_ep_len``); worlds whose counter changes end that
        episode early, so it is left out of the success statistics that drive the curricula."""
        changed = self._episode_step != value.to(self._episode_step)
        self._episode_counts.masked_fill_(changed, 0)
        self._episode_step.copy_(value)

    def get_observations(self) -> TensorDict:
        """A snapshot of the current observations (groups :data:`OBS_GROUPS`)."""
        return self._as_tensordict(self._obs)

    def step(self, actions: torch.Tensor) -> tuple[TensorDict, torch.Tensor, torch.Tensor, dict]:
        """One control step of every world with ``actions`` (N, 8), clipped to [-1, 1] by the env.

        Returns:
            (observations, rewards (N,) float32, dones (N,) int32, extras) with
            ``extras["time_outs"]`` (N,) bool and ``extras["log"]`` (dict of 0-d tensors).
        """
        self._obs, reward, _terminated, truncated, _info = self.env.step(actions)
        extras = {"time_outs": truncated, "log": self._log_metrics()}
        return self._as_tensordict(self._obs), reward, self._dones, extras

    def reset(self) -> tuple[TensorDict, dict]:
        """Start a new episode in every world (rsl-rl 5.5 never calls this; ``step`` auto-resets)."""
        self._obs = self.env.reset()
        return self._as_tensordict(self._obs), {}

    # --- helpers ------------------------------------------------------------------------
    def _as_tensordict(self, obs: Observation) -> TensorDict:
        policy = obs.policy.clone()
        return TensorDict({group: policy for group in OBS_GROUPS}, batch_size=[self.num_envs], device=self.device)

    def _log_metrics(self) -> dict[str, torch.Tensor]:
        """Episode and curriculum metrics of this step, all 0-d float32 tensors on the env's device.

        ``Task/episodes_finished`` and ``Task/episodes_succeeded`` count this step's finished
        episodes (success = the env's ``success`` flag when the episode ended, as the curricula
        count it); the ratio of their means over an iteration is its exact success rate.
        ``Task/success_rate`` is the rate of the latest step in which any episode finished (0
        before the first), so it needs no host-side branch.
        """
        finished = self._dones.sum(dtype=torch.float32)
        succeeded = torch.logical_and(self._success, self._dones).sum(dtype=torch.float32)
        self._success_rate = torch.where(finished > 0, succeeded / finished.clamp(min=1.0), self._success_rate)
        gap, opposite, objects = self._curriculum.clone().unbind()
        return {
            "Task/success_rate": self._success_rate,
            "Task/episodes_finished": finished,
            "Task/episodes_succeeded": succeeded,
            "Curriculum/table_gap": gap,
            "Curriculum/opposite_goal_prob": opposite,
            "Curriculum/object_count": objects,
        }
