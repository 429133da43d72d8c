"""What the SAC trainer reports at each logging point (every ``TrainConfig.log_every`` iterations).

:meth:`Logger.log` turns the window since the last log into named scalars: the last update's
losses, ``success/*`` (training episodes by blocks x handovers, summed over the ranks),
``curriculum/*``, ``perf/*`` (throughput, replay ratio, token slots, the timed iteration's split),
``safety/*`` (tallied every env step by :meth:`Logger.count_step`), ``demos/*`` and ``eval/*``;
rank 0 prints them as one progress line and appends them to ``metrics.jsonl`` and TensorBoard
(:class:`train.metrics.MetricsWriter`), with ``time/train_seconds``.
"""

from __future__ import annotations

import torch

from bimanual_newton.config import finger_force_limit
from bimanual_newton.contract import VecEnv
from scenes.layout import PACING

from .distributed import Distributed
from .metrics import MetricsWriter


class Logger:
    """The training run's scalars, progress line and metrics files (every rank calls; rank 0 writes).

    Reads the training ``env``'s statistics and curricula, the SAC ``agent``'s update mode and demo
    rows, the ``demos`` replay (None: none); ``max_minutes`` gives the progress line's ETA (0: none)."""

    def __init__(self, env: VecEnv, agent, demos, distributed: Distributed, log_dir: str, max_minutes: float,
                 updates_per_iteration: int, replay_ratio: float):
        self.env, self.agent, self.demos, self.distributed = env, agent, demos, distributed
        self.log_dir, self.max_minutes = log_dir, max_minutes
        self.updates_per_iteration, self.replay_ratio = updates_per_iteration, replay_ratio
        self.force_limit = finger_force_limit(env.config)
        """The env's finger force limit [N] when its safety cost is on (None: off)."""
        self._safety_tally = torch.zeros(3, device=agent.device)  # world-steps, of them over the force limit, cost
        self._world_count = torch.tensor(float(env.num_envs), device=agent.device)
        self._writer: MetricsWriter | None = None  # opened by rank 0's first write

    def count_step(self, info: dict):
        """Tally one env step's finger forces and safety cost (when the env's safety cost is on), on the device."""
        if self.force_limit is not None:
            over = (info["pressing_force"] > self.force_limit).sum()
            self._safety_tally += torch.stack((self._world_count, over.float(), info["safety_cost"].sum()))

    def success_table(self) -> torch.Tensor:
        """(K+1, K+1, 2) [objects, handovers] = (successes, episodes) since the last log, all ranks."""
        return self.distributed.sum_(self.env.episode_stats.detach().clone()).cpu()

    def log(self, *, iteration: int, env_steps: int, train_seconds: float, losses: dict, steps_per_s: float,
            updates_per_s: float, slots: int, phase_seconds: tuple[float, float | None] | None,
            evaluation: dict[str, float]) -> dict:
        """The window's scalars (then its statistics cleared); rank 0 prints and writes them.

        ``phase_seconds``: (env, learner) seconds of the timed iteration, (whole iteration, None) when
        they overlapped, None: not timed; ``evaluation``: the ``eval/*`` scalars of an evaluation
        since the last log (empty: none)."""
        stats = self.success_table()
        self.env.clear_episode_stats()
        scalars = {k: float(v) for k, v in losses.items()}
        done = stats[..., 1].sum()
        scalars["success/all"] = float(stats[..., 0].sum() / done) if done > 0 else float("nan")
        for n, h in (stats[..., 1] > 0).nonzero().tolist():
            scalars[f"success/n{n}_h{h}"] = float(stats[n, h, 0] / stats[n, h, 1])
        for key, value in self.env.curriculum_values.items():  # one device read per log
            scalars[f"curriculum/{key}"] = value
        pacing = self.env.curriculum_pacing.tolist()
        scalars["curriculum/decisions"] = pacing[PACING["decisions"]]
        scalars["curriculum/changes"] = pacing[PACING["changes"]]
        scalars.update({"perf/env_steps_per_s": steps_per_s, "perf/updates_per_s": updates_per_s,
                        "perf/replay_ratio": self.replay_ratio, "perf/slots": float(slots)})
        scalars.update(phase_scalars(phase_seconds))
        scalars.update(self._safety_scalars())
        scalars.update(self._demo_scalars())
        scalars.update(evaluation)
        if self.distributed.is_main:
            self.write(env_steps, {**scalars, "time/train_seconds": train_seconds})
            print(self.progress_line(iteration, env_steps, train_seconds, int(done), slots, scalars), flush=True)
        return scalars

    def _safety_scalars(self) -> dict[str, float]:
        """``safety/*`` of the env steps since the last log (the tally restarts; all ranks)."""
        if self.force_limit is None:
            return {}
        steps, over, cost = self.distributed.sum_(self._safety_tally.clone()).tolist()
        self._safety_tally.zero_()
        return {"safety/over_force_share": over / max(steps, 1.0), "safety/cost_per_step": cost / max(steps, 1.0)}

    def _demo_scalars(self) -> dict[str, float]:
        """``demos/*``, and the replay ratio of the online rows alone."""
        if self.demos is None:
            return {}
        fraction = self.agent.demo_rows() / self.agent.config.batch_size
        return {"demos/fraction": fraction, "demos/stored": float(len(self.demos)),
                "perf/online_replay_ratio": self.replay_ratio * (1.0 - fraction)}

    def progress_line(self, iteration: int, env_steps: int, train_seconds: float, episodes: int, slots: int,
                      scalars: dict[str, float]) -> str:
        """One line of a logging point's scalars (the optional parts only when they were logged)."""
        s = scalars
        line = (f"it {iteration} | steps {env_steps:,} | {s['perf/env_steps_per_s']:,.0f} steps/s"
                f" | {s['perf/updates_per_s']:.1f} upd/s (ratio {self.replay_ratio:.1f}:"
                f" {self.updates_per_iteration}/it, {self.agent.update_mode}, {slots}/{self.env.max_objects} slots)"
                f" | success {format(s['success/all'], '.3f') if episodes else '-'} ({episodes} ep)")
        if "eval/success" in s:
            line += f" | eval {s['eval/success']:.3f}"
        line += (f" | gap {s['curriculum/table_gap']:.2f} opp {s['curriculum/opposite_goal_prob']:.2f}"
                 f" obj {s['curriculum/object_count']:.2f} ({s['curriculum/changes']:.0f}/"
                 f"{s['curriculum/decisions']:.0f} decisions moved)")
        line += f" | q {s['q/mean']:.2f} alpha {s['alpha']:.4f}" if "q/mean" in s else " | no update yet"
        if "perf/overlapped_ms_per_iteration" in s:
            line += f" | env beside learner {s['perf/overlapped_ms_per_iteration']:.1f} ms"
        elif "perf/env_ms_per_iteration" in s:
            line += (f" | env {s['perf/env_ms_per_iteration']:.1f} ms"
                     f" learner {s['perf/learner_ms_per_iteration']:.1f} ms")
        if "safety/over_force_share" in s:
            line += f" | force>{self.force_limit:g}N {s['safety/over_force_share']:.3f}"
        if "demos/fraction" in s:
            line += (f" | demos {s['demos/fraction']:.2f} of each batch (online ratio "
                     f"{s['perf/online_replay_ratio']:.1f}), {int(s['demos/stored']):,} stored")
        if self.max_minutes > 0:
            left = max(60 * self.max_minutes - train_seconds, 0)
            line += f" | ETA {int(left // 60)}:{int(left % 60):02d}"
        return line

    def write(self, env_steps: int, scalars: dict[str, float]):
        """One line of ``metrics.jsonl`` in the log dir (always) and TensorBoard scalars (when
        the tensorboard package is installed), at ``env_steps``."""
        if self._writer is None:
            self._writer = MetricsWriter(self.log_dir)
        self._writer.write(env_steps, scalars)

    def close(self):
        if self._writer:
            self._writer.close()


def phase_scalars(phase_seconds: tuple[float, float | None] | None) -> dict[str, float]:
    """``perf/*_ms_per_iteration`` of a timed iteration: (env, learner) seconds, or (whole, None) overlapped."""
    if phase_seconds is None:
        return {}
    env_s, learn_s = phase_seconds
    if learn_s is None:
        return {"perf/overlapped_ms_per_iteration": 1e3 * env_s}
    return {"perf/env_ms_per_iteration": 1e3 * env_s, "perf/learner_ms_per_iteration": 1e3 * learn_s}
