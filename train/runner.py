"""The training loop: collect, store, update, evaluate, log, checkpoint (rsl_rl-style runner).

:meth:`Runner.run` is the loop; beside it live :class:`train.logger.Logger` (the scalars, the
progress line, ``metrics.jsonl`` and TensorBoard), :class:`train.evaluation.periodic.PeriodicEvaluation`
(every ``eval_every`` iterations, and ``best.pt``) in a :class:`train.curricula.OutsideEnv`, and under
several ranks :class:`train.distributed.CurriculumSync`.

Each iteration runs ``steps_per_iteration`` env steps of every world with the stochastic policy
(uniform random actions until the first update) and then ``Runner.updates_per_iteration`` SAC
updates, as many as the replay ratio asks (:func:`updates_for_ratio`); the algorithm makes its
own batches from the replay (:meth:`train.sac.SAC.update`: sample, relabel, n-step). With
``TrainConfig.overlap_collection`` the env steps while the updates run (on CUDA, side by side).
Nothing syncs with the host inside an iteration: losses stay tensors and are read every
``log_every`` iterations, with the success statistics and the curriculum.

Checkpoints (``checkpoint.pt`` in the log dir, written to a temporary file then ``os.replace``d)
hold the networks, optimisers, α, the env's curriculum and its statistics, the RNG states and
the counters; the replay buffer is not saved: a resumed run refills it (``warmup_steps``).
"""

from __future__ import annotations

import dataclasses
import math
import os
import random
import signal
import time
from dataclasses import dataclass

import torch

from bimanual_newton.contract import VecEnv
from scenes.layout import PACING

from .checkpoint import check_resumable, provenance, read_checkpoint
from .curricula import OutsideEnv
from .demos import collect_demos, demo_collection_steps, demo_replay, expert_for
from .distributed import CurriculumSync, Distributed, learner_tensors
from .evaluation.periodic import PeriodicEvaluation, fixed_task
from .logger import Logger
from .replay import ReplayBuffer, slot_extent
from .sac import SAC, slot_plan

CHECKPOINT_NAME = "checkpoint.pt"
BEST_NAME = "best.pt"
"""The checkpoint of the best evaluation so far (see :meth:`PeriodicEvaluation.keep_best`)."""


@dataclass(frozen=True)
class TrainConfig:
    """The run: env, scale, limits, logging."""

    env: str = "sim"
    """sim (the Newton env) or toy (bimanual_newton.toy, pure torch)."""
    num_envs: int = 1024
    """Parallel worlds of the training env."""
    device: str | None = None
    """cpu, cuda, cuda:N; None: CUDA when available."""
    seed: int = 0
    """Seeds the env's episodes, the networks' initialisation and the replay sampling: one seed, one run."""
    max_minutes: float = 0.0
    """Stop after this much training wall-clock (0: no limit)."""
    max_iterations: int = 0
    """Stop at this iteration count, counted over resumes (0: no limit)."""
    log_dir: str = "runs/sac"
    """Where metrics.jsonl, TensorBoard scalars, checkpoint.pt and best.pt are written."""
    steps_per_iteration: int = 1
    """Env steps of every world per iteration."""
    replay_ratio: float = 32.0
    """Times each collected transition is drawn into a batch, on average: R = batch_size x updates
    per iteration / (num_envs x steps_per_iteration). Sets the updates per iteration
    (:func:`updates_for_ratio`) unless ``updates_per_iteration`` is given. The reference draws each
    transition 22-100 times; 32 at 1024 worlds and batch 4096 is 8 updates per iteration."""
    updates_per_iteration: int = 0
    """Gradient updates per iteration; 0: from ``replay_ratio``."""
    warmup_steps: int = 10
    """Env steps stored before the first update (also after a resume: the replay starts empty)."""
    update_ramp: float = 0.25
    """No cold start: until the replay holds this share of its rows, an iteration runs only
    ``fill / update_ramp`` of its updates (the fraction carried over, so the count is exact on
    average), so early transitions are not drawn far more often than later ones (also after a
    resume: the replay starts empty). 0: every update from ``warmup_steps`` on."""
    log_every: int = 50
    """Iterations between host reads: progress line, TensorBoard scalars."""
    checkpoint_minutes: float = 10.0
    """Minutes between periodic checkpoints (0: only the one at the end of the run)."""
    eval_every: int = 0
    """Iterations between evaluations (0: none): one deterministic episode per world, success by
    object count x handover count (``PeriodicEvaluation.evaluate``), logged and on the progress line."""
    eval_objects: int = 0
    """Periodic evaluation at this many blocks (0: the object curriculum's current count), so a
    learning curve at one fixed task exists while the curricula move."""
    eval_gap: float = -1.0
    """Periodic evaluation at this table gap [m] (negative: the gap curriculum's current value)."""
    eval_opposite: float = -1.0
    """Periodic evaluation at this opposite-goal probability (negative: the curriculum's current value)."""
    demos: int = -1
    """Expert demonstrations (:mod:`train.demos`): before training (and after every resume) the
    scripted expert stores at least this many transitions at the current curricula into a demo
    replay, running until its episodes at the current count can finish (one time limit); with
    ``demo_follow`` again at every curriculum change. ``SACConfig.demo_fraction`` of every batch
    comes from it. -1 (default): one time limit of every world per collection (at 4096 worlds and
    1 block 409,600 transitions); 0: none (the paper's from-scratch recipe)."""
    demo_follow: bool = True
    """With demos: top the demo replay up at the new values whenever a curriculum value changes (the
    curricula held still meanwhile); the ring keeps the last collections (:func:`train.demos.demo_replay`)."""
    demo_refresh: int = 0
    """With demos: also collect them every this many iterations (the oldest replaced; 0: never)."""
    side_env: bool = True
    """Evaluate and collect demonstrations in a second env of the training env's class, size and
    config (built on first use, at the training curricula), so the training worlds never restart
    mid-run: a restart of every world hands the success statistics and the curricula a cohort of
    quick episodes first (at 4096 worlds the window after each evaluation logged success 1.000).
    False: in the training env, restarted afterwards (no second env's memory)."""
    torch_threads: int = 1
    """CPU threads for torch ops (1: no spin-waiting on a shared CPU; 0: torch's default)."""
    max_nonfinite_streak: int = 20
    """Stop the run (checkpoint kept, ``NonFiniteLosses``) once this many updates in a row had a
    non-finite loss or result (each one skipped: nothing changes); read at logging points. 0: never."""
    overlap_collection: bool = False
    """Step the env while the iteration's updates run (:meth:`Runner.collect_while_learning`): on
    CUDA the env step is queued on a side stream, so the env's graph and the learner share the GPU.
    The action comes from the policy of the previous iteration, as without it; the updates draw
    from the replay before this iteration's transitions. Needs ``steps_per_iteration`` 1."""

    def __post_init__(self):
        if self.env not in ("sim", "toy"):
            raise ValueError(f"TrainConfig.env must be 'sim' or 'toy', got {self.env!r}")
        for name in ("num_envs", "steps_per_iteration", "log_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.demos < -1:
            raise ValueError(f"TrainConfig.demos must be >= 0, or -1 for one time limit of every world, got {self.demos}")
        for name in ("max_minutes", "max_iterations", "updates_per_iteration", "warmup_steps", "checkpoint_minutes",
                     "torch_threads", "eval_every", "max_nonfinite_streak", "demo_refresh"):
            if not 0 <= getattr(self, name) < math.inf:
                raise ValueError(f"TrainConfig.{name} must be >= 0 and finite, got {getattr(self, name)}")
        if not 0 <= self.eval_objects <= 8:
            raise ValueError(f"TrainConfig.eval_objects must be in [0, 8] (0: the curriculum's), got {self.eval_objects}")
        if not (self.eval_gap < 0.0 or 0.0 <= self.eval_gap <= 1.0):
            raise ValueError(f"TrainConfig.eval_gap must be in [0, 1] m (negative: the curriculum's), got {self.eval_gap}")
        if not (self.eval_opposite < 0.0 or 0.0 <= self.eval_opposite <= 1.0):
            raise ValueError(f"TrainConfig.eval_opposite must be in [0, 1] (negative: the curriculum's), "
                             f"got {self.eval_opposite}")
        if not 0.0 <= self.update_ramp <= 1.0:
            raise ValueError(f"TrainConfig.update_ramp must be in [0, 1] (a share of the replay), got {self.update_ramp}")
        if not 0.0 < self.replay_ratio <= 1e6:
            raise ValueError(f"TrainConfig.replay_ratio must be in (0, 1e6], got {self.replay_ratio}")
        if self.overlap_collection and self.steps_per_iteration != 1:
            raise ValueError(f"TrainConfig.overlap_collection needs steps_per_iteration 1 (the next step's action "
                             f"waits for the updates), got {self.steps_per_iteration}")


def updates_for_ratio(replay_ratio: float, transitions: int, batch_size: int) -> int:
    """Updates per iteration that draw each of ``transitions`` new transitions ``replay_ratio``
    times on average: R = batch x updates / transitions, so round(R x transitions / batch), >= 1.

    E.g. R = 32, 1024 worlds, batch 4096: 32 x 1024 / 4096 = 8 updates per iteration."""
    return max(1, round(replay_ratio * transitions / batch_size))


def update_budget(train: TrainConfig, num_envs: int, batch_size: int) -> tuple[int, float]:
    """(updates per iteration, the replay ratio they give) for one rank's ``num_envs`` worlds (each
    rank samples its own batches from its own replay): ``updates_per_iteration`` when set, else
    from ``replay_ratio``; the ratio is recomputed from the whole number of updates."""
    transitions = num_envs * train.steps_per_iteration
    updates = train.updates_per_iteration or updates_for_ratio(train.replay_ratio, transitions, batch_size)
    return updates, batch_size * updates / transitions


class NonFiniteLosses(RuntimeError):
    """Raised by :meth:`Runner.run` after ``TrainConfig.max_nonfinite_streak`` non-finite updates in a row."""


class Runner:
    """Owns the loop; ``run()`` trains until a limit, SIGINT or SIGTERM, then checkpoints."""

    def __init__(self, env: VecEnv, agent: SAC, replay: ReplayBuffer, train: TrainConfig,
                 configs: dict | None = None, distributed: Distributed | None = None):
        self.env, self.agent, self.replay, self.train = env, agent, replay, train
        self.configs = configs or {}
        self.device = agent.device
        self.distributed = d = distributed or Distributed()
        agent.distributed = d
        self.generator = torch.Generator(device=self.device).manual_seed(train.seed + 1 + d.rank)
        self.curriculum_sync = CurriculumSync(env, d) if d.active else None
        self.curriculum_stats = self.curriculum_sync.stats if d.active else env.curriculum_stats
        """The statistics the curricula advance on: the env's own window, or under several ranks
        their sum (:class:`~train.distributed.CurriculumSync`), while the env only counts episodes."""
        self.curriculum_pacing = self.curriculum_sync.pacing if d.active else env.curriculum_pacing
        """The cohort window those statistics belong to (``kernels.curriculum.PACING_*``), likewise."""
        self.iteration = self.env_steps = 0
        self.train_seconds = 0.0
        self.first_losses: dict[str, float] | None = None
        if train.eval_objects > env.max_objects:
            raise ValueError(f"TrainConfig.eval_objects {train.eval_objects} is more than the env's {env.max_objects} "
                             f"object slots")
        self.updates_per_iteration, self.replay_ratio = update_budget(train, env.num_envs, agent.config.batch_size)
        """Updates per iteration and the replay ratio (draws per stored transition) they give."""
        self._stop = False
        self.phase_seconds: tuple[float, float | None] | None = None
        """(env, learner) seconds of the last timed iteration (the one before each log); (whole
        iteration, None) when it overlapped them."""
        self._collect_stream = (torch.cuda.Stream(device=self.device)
                                if train.overlap_collection and self.device.type == "cuda" else None)
        self.demos = demo_replay(train.demos, env, self.device) if train.demos != 0 else None
        """The demo replay (``TrainConfig.demos``; None: none)."""
        self._changes_seen = 0.0  # curriculum changes (PACING_CHANGES) the demo replay has followed
        self._expert = None
        self.outside = OutsideEnv(env, train.side_env)
        """Where evaluation and demo collection step (``TrainConfig.side_env``)."""
        self.evaluation = PeriodicEvaluation(self.outside, agent, replay, d, train.eval_every,
                                             fixed_task(train.eval_gap, train.eval_opposite, train.eval_objects))
        self.logger = Logger(env, agent, self.demos, d, train.log_dir, train.max_minutes, self.updates_per_iteration,
                             self.replay_ratio)
        self.slots = env.max_objects
        """Token slots the learner runs (:meth:`update_slots`): the first ones, holding every active
        slot of the observation acted on and of every stored transition."""
        self.learned = False
        """Whether this process has run an iteration's updates (a resumed run's replay starts empty)."""
        self._update_credit = 0.0  # updates owed but not yet run (:meth:`updates_due`)
        self._extent_counts: tuple[list[int], list[int] | None] | None = None
        """Stored transitions per slot extent, of the replay and the demo replay: read once per
        iteration (:meth:`slot_plans`)."""
        self._losses: dict[str, torch.Tensor] = {}  # the last update's

    def run(self) -> dict:
        """Train until a limit, SIGINT or SIGTERM, then checkpoint; returns the last logged scalars."""
        cfg, d = self.train, self.distributed
        if d.is_main:
            os.makedirs(cfg.log_dir, exist_ok=True)
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        obs = self._reset_env()  # before the clock: the first reset may compile the env's kernels
        d.broadcast_(learner_tensors(self.agent))  # one starting point on every rank (a resume included)
        start = last_log = last_ckpt = time.perf_counter()
        if self.demos is not None:  # a resumed run refills them too; their time is training time
            obs = self.collect_demos(obs)
        base_seconds, log_steps, log_updates = self.train_seconds, self.env_steps, self.agent.updates
        losses, scalars = {}, {}
        try:
            while not self._should_stop(base_seconds + time.perf_counter() - start):
                # Collect and update. The iteration before each log is timed phase by phase (two extra syncs).
                timed = (self.iteration + 1) % cfg.log_every == 0
                t0 = self._sync_time() if timed else 0.0
                # Overlap from this run's second learning iteration: the first one captures or compiles the
                # update, and after a resume or --init-from the replay must refill first (warmup_steps).
                if cfg.overlap_collection and self.learned:
                    obs, losses = self.collect_while_learning(obs)
                    if timed:
                        self.phase_seconds = (self._sync_time() - t0, None)
                else:
                    for _ in range(cfg.steps_per_iteration):
                        obs = self.collect(obs)
                    t1 = self._sync_time() if timed else 0.0
                    if self.replay.added >= cfg.warmup_steps:
                        losses = self.learn()
                    if timed:
                        self.phase_seconds = (t1 - t0, self._sync_time() - t1)
                self.iteration += 1
                if self.demos is not None and (cfg.demo_refresh > 0 and self.iteration % cfg.demo_refresh == 0
                                               or cfg.demo_follow and self._curricula_changed()):
                    obs = self.collect_demos(obs)
                if self.evaluation.due(self.iteration):
                    eval_start = time.perf_counter()
                    table = self.evaluation.evaluate()
                    if self.evaluation.keep_best(table, self.iteration):
                        self.save(os.path.join(cfg.log_dir, BEST_NAME))
                    obs = self.restart_if_stepped(obs)
                    start += time.perf_counter() - eval_start  # evaluation is not training time
                    last_log += time.perf_counter() - eval_start
                now = time.perf_counter()
                self.train_seconds = base_seconds + now - start
                if self.iteration % cfg.log_every == 0 or (not d.active and self._limit_reached(self.train_seconds)):
                    dt = max(now - last_log, 1e-9)
                    scalars = self.logger.log(
                        iteration=self.iteration, env_steps=self.env_steps, train_seconds=self.train_seconds,
                        losses=losses, steps_per_s=(self.env_steps - log_steps) / dt,
                        updates_per_s=(self.agent.updates - log_updates) / dt, slots=self.slots,
                        phase_seconds=self.phase_seconds, evaluation=self.evaluation.take_scalars())
                    last_log, log_steps, log_updates = now, self.env_steps, self.agent.updates
                    self.check_nonfinite()
                if cfg.checkpoint_minutes > 0 and now - last_ckpt > 60 * cfg.checkpoint_minutes and d.is_main:
                    self.save()
                    last_ckpt = now
        finally:
            self.save()
            for s, handler in previous.items():
                signal.signal(s, handler)
            self.logger.close()
        return scalars

    # --- one iteration: collect, store, update ---------------------------------------
    def collect(self, obs):
        """One env step of every world with the current policy; stores the transitions."""
        tokens, mask, action = self.act(obs)
        return self.store(tokens, mask, action, self.env.step(action))

    def collect_while_learning(self, obs):
        """(next observation, last losses): :meth:`collect` with the iteration's updates
        (:meth:`learn`) run while the env steps, on the replay without this step's transitions.

        CUDA: the env step is queued on a side stream after the action, the updates on the
        caller's stream, and the transitions are stored once both are done (no host sync)."""
        tokens, mask, action = self.act(obs)
        stream = self._collect_stream
        if stream is None:
            result = self.env.step(action)
            losses = self.learn()
        else:
            caller = torch.cuda.current_stream(self.device)
            stream.wait_stream(caller)  # the action is ready
            with torch.cuda.stream(stream):
                result = self.env.step(action)
            losses = self.learn()
            caller.wait_stream(stream)
        return self.store(tokens, mask, action, result), losses

    def act(self, obs):
        """(tokens, mask, action) of one step: copies of the observation (the env overwrites its
        views) and the stochastic policy's action (uniform random until the first update)."""
        tokens, mask = obs.tokens.clone(), obs.object_mask.clone()
        self.update_slots(mask)
        if self.agent.updates == 0:
            action = 2.0 * torch.rand(tokens.shape[0], self.env.num_actions, device=self.device, generator=self.generator) - 1.0
        else:
            action = self.agent.act(tokens, mask, slots=self.slots)
        return tokens, mask, action

    def update_slots(self, mask: torch.Tensor):
        """Set :attr:`slots` to cover ``mask`` (about to be acted on and stored) and the replay: one
        host read per env step. The object curriculum starts at 1 block of 8, so this is most of the
        update's arithmetic saved while it climbs."""
        extent = torch.maximum(self.replay.slot_extent, slot_extent(mask))
        if self.demos is not None:
            extent = torch.maximum(extent, self.demos.slot_extent)
        self.slots = int(extent.clamp(min=1))

    def store(self, tokens, mask, action, result):
        """Store one step's transitions (``result``: what ``env.step`` returned); the next observation."""
        obs = self.replay.add_step(tokens, mask, action, result)
        self.logger.count_step(result[4])
        self.env_steps += tokens.shape[0] * self.distributed.world_size
        if self.curriculum_sync is not None:
            self.curriculum_sync.sync()
        return obs

    def update(self) -> dict[str, torch.Tensor]:
        """One learner update from the replay (the algorithm makes its own batch: :meth:`SAC.update`)."""
        demos = self.demos if self.demos is not None and self.demos.added > 0 else None  # none collected yet
        plans = self.slot_plans(demos) if self.agent.config.slot_groups else None
        return self.agent.update(self.replay, self.generator, slots=self.slots, demos=demos, plans=plans)

    def slot_plans(self, demos) -> tuple:
        """(online, demo) row groups of the next update (:func:`train.sac.slot_plan`) from the stored
        counts per extent (one host read per iteration) and a uniform draw seeded by the update count."""
        if self._extent_counts is None:
            self._extent_counts = (self.replay.extent_counts().tolist(),
                                   None if demos is None else demos.extent_counts().tolist())
        online_counts, demo_counts = self._extent_counts
        cfg = self.agent.config
        n_demo = self.agent.demo_rows() if demos is not None else 0
        draw = random.Random(self.train.seed * 1_000_003 + self.agent.updates)
        online = slot_plan(online_counts, cfg.batch_size - n_demo, cfg.slot_group_quanta, draw.random())
        demo = slot_plan(demo_counts, n_demo, cfg.slot_group_quanta, draw.random()) if n_demo else ()
        return online, demo

    def collect_demos(self, obs):
        """Top the demo replay up with the expert (:func:`train.demos.collect_demos`) in the outside
        env at the current curricula, for ``TrainConfig.demos`` transitions or one time limit at the
        current count, whichever is longer; the next observation (:meth:`restart_if_stepped`)."""
        env = self.outside.get()
        if self._expert is None:
            self._expert = expert_for(env)
        collect_demos(env, self.demos, self._expert, demo_collection_steps(self.train.demos, env),
                      cut=self.replay if env is self.env else None)
        self._changes_seen = float(self.curriculum_pacing[PACING["changes"]])
        return self.restart_if_stepped(obs)

    def _curricula_changed(self) -> bool:
        """Whether a curriculum value changed since the demo replay last followed (one host read)."""
        return float(self.curriculum_pacing[PACING["changes"]]) != self._changes_seen

    def _reset_env(self):
        """A full reset of the training env; the curricula's cohort restarts with its worlds."""
        obs = self.env.reset()
        if self.curriculum_sync is not None:
            self.curriculum_sync.restart()
        return obs

    def restart_if_stepped(self, obs):
        """After evaluation or demo collection: a fresh start of every training world (the cohort with
        them) when they ran in the training env (:attr:`OutsideEnv.stepped_training_env`: its worlds were
        reset), else the training observation as it was."""
        return self._reset_env() if self.outside.stepped_training_env else obs

    def updates_due(self) -> int:
        """This iteration's updates: ``updates_per_iteration`` scaled by the replay's fill until it
        holds ``TrainConfig.update_ramp`` of its rows (see there), the fraction carried over."""
        ramp = self.train.update_ramp
        scale = 1.0 if ramp <= 0.0 else min(1.0, self.replay.filled / (ramp * self.replay.rows))
        self._update_credit += self.updates_per_iteration * scale
        due = int(self._update_credit + 1e-9)
        self._update_credit -= due
        return due

    def learn(self) -> dict[str, torch.Tensor]:
        """The iteration's updates (:meth:`updates_due`); the last one's losses (the previous
        iteration's when none ran)."""
        self.learned = True
        self._extent_counts = None  # the replay grew: read its counts again
        for _ in range(self.updates_due()):
            self._losses = self.update()
            if self.first_losses is None:
                self.first_losses = {k: float(v) for k, v in self._losses.items()}
        return self._losses

    # --- stopping -------------------------------------------------------------------
    def check_nonfinite(self):
        """At a logging point: say how many updates were skipped for non-finite values since the last
        one, and raise :class:`NonFiniteLosses` once a streak reached ``max_nonfinite_streak``."""
        guard, limit = self.agent.guard, self.train.max_nonfinite_streak
        peak, skipped = int(guard.peak), int(guard.skipped)
        guard.peak.copy_(guard.streak)
        new = skipped - getattr(self, "_skipped_seen", 0)
        self._skipped_seen = skipped
        if new > 0 and self.distributed.is_main:
            print(f"warning: {new} updates skipped since the last log for a non-finite loss or result "
                  f"({skipped} in all, longest run {peak} in a row)", flush=True)
        if 0 < limit <= peak:
            raise NonFiniteLosses(
                f"stopped at iteration {self.iteration}: {peak} updates in a row had a non-finite loss or result "
                f"(TrainConfig.max_nonfinite_streak {limit}); every one was skipped, so the checkpoint holds the "
                f"last finite learner")

    def _sync_time(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _on_signal(self, signum, frame):
        self._stop = True  # finish the iteration, then checkpoint and exit

    def _should_stop(self, seconds: float) -> bool:
        """Alone: every iteration. Under several ranks all must stop at the same iteration: the
        iteration limit is exact, rank 0's signal and time limit are agreed at logging points."""
        d, cfg = self.distributed, self.train
        if not d.active:
            return self._stop or self._limit_reached(seconds)
        if self._iterations_done():
            return True
        at_log_point = self.iteration > 0 and self.iteration % cfg.log_every == 0
        return at_log_point and d.agree(self._stop or self._limit_reached(seconds), self.device)

    def _iterations_done(self) -> bool:
        return self.train.max_iterations > 0 and self.iteration >= self.train.max_iterations

    def _limit_reached(self, seconds: float) -> bool:
        return self._iterations_done() or (self.train.max_minutes > 0 and seconds >= 60 * self.train.max_minutes)

    # --- checkpoints ----------------------------------------------------------------
    def state_dict(self) -> dict:
        cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
        return {
            "agent": self.agent.state_dict(),
            "counters": {"iteration": self.iteration, "env_steps": self.env_steps, "train_seconds": self.train_seconds},
            "curriculum": self.env.curriculum.detach().cpu().clone(),
            "curriculum_stats": self.curriculum_stats.detach().cpu().clone(),
            "curriculum_pacing": self.curriculum_pacing.detach().cpu().clone(),
            "rng": {"torch": torch.get_rng_state(), "cuda": cuda, "generator": self.generator.get_state()},
            "configs": {k: dataclasses.asdict(v) for k, v in self.configs.items()},
            "replay": "not saved: refilled after a resume",
            "best": self.evaluation.best,
            "provenance": provenance(),
        }

    def save(self, path: str | None = None) -> str:
        """Write the checkpoint atomically (rank 0 only; the others return the path)."""
        path = path or os.path.join(self.train.log_dir, CHECKPOINT_NAME)
        if not self.distributed.is_main:
            return path
        tmp = f"{path}.tmp"
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)  # atomic: a crash mid-write never leaves a half checkpoint
        return path

    def init_from(self, path: str, state: dict | None = None) -> dict | None:
        """Fine-tuning: the learner of a trained checkpoint (networks, targets, optimisers, alpha, update
        count, so the policy acts from the first step) with fresh counters, replay and log. The saved
        curricula carry over when this run's curriculum settings are the saved ones. Returns the
        checkpoint's provenance. ``state``: the checkpoint as already read and checked (None: read here)."""
        state = self._load_learner(path, state)
        saved_curriculum = ((state.get("configs") or {}).get("env") or {}).get("curriculum")
        env_config = self.configs.get("env")
        if saved_curriculum is not None and env_config is not None and \
                dataclasses.asdict(env_config).get("curriculum") == saved_curriculum:
            with torch.no_grad():
                self.env.curriculum.copy_(state["curriculum"])
        return state.get("provenance")

    def _load_learner(self, path: str, state: dict | None = None) -> dict:
        if state is None:
            state = read_checkpoint(path, self.device)
            check_resumable(path, state, self.configs)
        self.agent.load_state_dict(state["agent"])
        self._skipped_seen = int(self.agent.guard.skipped)
        return state

    def load(self, path: str, state: dict | None = None) -> dict:
        """Restore a checkpoint; :class:`~train.checkpoint.CheckpointError` (one line) when the file is
        unreadable or its networks, env kind or symmetry mode differ from this runner's configs.
        Returns the checkpoint's provenance (package versions, commit). ``state``: the checkpoint as
        already read (:func:`~train.checkpoint.read_checkpoint`) and checked (``check_resumable``)."""
        state = self._load_learner(path, state)
        c = state["counters"]
        self.iteration, self.env_steps, self.train_seconds = c["iteration"], c["env_steps"], c["train_seconds"]
        self.evaluation.best = state.get("best")
        with torch.no_grad():
            self.env.curriculum.copy_(state["curriculum"])
            self.curriculum_stats.copy_(state["curriculum_stats"])
            if "curriculum_pacing" in state:  # older checkpoints: a fresh window
                self.curriculum_pacing.copy_(state["curriculum_pacing"])
        self._changes_seen = float(self.curriculum_pacing[PACING["changes"]])
        torch.set_rng_state(state["rng"]["torch"])
        if state["rng"]["cuda"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state["rng"]["cuda"])
        saved_generator = state["rng"]["generator"]
        if saved_generator.numel() == self.generator.get_state().numel():
            self.generator.set_state(saved_generator)
        elif self.distributed.is_main:  # a CUDA generator's state cannot drive a CPU one, nor the reverse
            print(f"resume: the checkpoint's sampling generator is of another device kind than {self.device.type}; "
                  f"this run's starts from its seed (the networks, curricula and counters are restored)", flush=True)
        return state.get("provenance")
