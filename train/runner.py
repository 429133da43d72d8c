"""The training loop: collect, store, update, evaluate, log, checkpoint (rsl_rl-style runner).

:meth:`Runner.run` is the loop; beside it live :class:`train.logger.Logger` (the scalars, the
progress line, ``metrics.jsonl`` and TensorBoard), :class:`train.evaluation.periodic.PeriodicEvaluation`
(every ``eval_every`` iterations, and ``best.pt``) in a :class:`train.curricula.OutsideEnv`, and under
several ranks :class:`train.distributed.CurriculumSync`.

:func:`build_runner` builds every collaborator from a :class:`train.config.RunConfig`; the
:class:`Runner` only holds them. Each iteration runs ``steps_per_iteration`` env steps of every
world with the stochastic policy (uniform random actions until the first update) and then as many
SAC updates as the replay ratio asks (:class:`train.schedule.UpdateSchedule`); the algorithm makes
its own batches from the replay (:meth:`train.sac.SAC.update`: sample, relabel, n-step). With
``TrainConfig.overlap_collection`` the env steps while the updates run (on CUDA, side by side).
Nothing syncs with the host inside an iteration: losses stay tensors and are read every
``log_every`` iterations, with the success statistics and the curriculum.

Checkpoints (``checkpoint.pt`` in the log dir, written to a temporary file then ``os.replace``d)
hold the networks, optimisers, α, the env's curriculum and its statistics, the RNG states and
the counters; the replay buffer is not saved: a resumed run refills it (``warmup_steps``).
"""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from dataclasses import dataclass, field

import torch

from bimanual_newton.cli import default_device
from bimanual_newton.contract import VecEnv

from .checkpoint import check_resumable, provenance, read_checkpoint
from .config import BEST_NAME, CHECKPOINT_NAME, RunConfig
from .curricula import OutsideEnv
from .demos import DemoCollection, demo_replay
from .distributed import CurriculumSync, Distributed, learner_tensors
from .evaluation.periodic import PeriodicEvaluation, fixed_task
from .logger import Logger
from .replay import ReplayBuffer
from .sac import SAC
from .schedule import UpdateSchedule
from .slots import LearnerSlots
from .stopping import StopRule


def build_runner(config: RunConfig, distributed: Distributed | None = None, env: VecEnv | None = None) -> Runner:
    """Every collaborator of a run from its config, in one place; seeds torch first, so one seed is one run.

    Under ``torchrun`` (``distributed``) every rank builds the same networks (same seed) and its own
    env, whose episodes are seeded ``seed + rank``. ``env``: one already built, whose class, size
    and config the run takes (``config.env`` then builds nothing)."""
    train, d = config.train, distributed or Distributed()
    torch.manual_seed(train.seed)
    if train.torch_threads > 0:
        torch.set_num_threads(train.torch_threads)
    if env is None:
        env_config = dataclasses.replace(config.env, seed=config.env.seed + d.rank) if d.active else config.env
        env = make_training_env(train.env, train.num_envs, train.device, env_config)
    if train.eval_objects > env.max_objects:
        raise ValueError(f"TrainConfig.eval_objects {train.eval_objects} is more than the env's {env.max_objects} "
                         f"object slots")
    agent = SAC(config.sac, config.network, env.torch_device, relabel=config.relabel, task=env.config.task,
                scene=env.config.scene, distributed=d)
    device = agent.device  # the env's, as a torch.device
    replay = ReplayBuffer(config.replay, env.num_envs, env.max_objects, device)
    sync = CurriculumSync(env, d) if d.active else None
    pacing = sync.pacing if sync is not None else env.curriculum_pacing
    schedule = UpdateSchedule(train, env.num_envs, config.sac.batch_size)
    demos = demo_replay(train.demos, env, device) if train.demos != 0 else None
    outside = OutsideEnv(env, train.side_env)
    return Runner(
        config=config, env=env, agent=agent, replay=replay, distributed=d, device=device,
        generator=torch.Generator(device=device).manual_seed(train.seed + 1 + d.rank),
        curriculum_sync=sync, curriculum_stats=sync.stats if sync is not None else env.curriculum_stats,
        curriculum_pacing=pacing, schedule=schedule, slots=LearnerSlots(env.max_objects, train.seed),
        stop=StopRule(train, d, device), demos=demos,
        demo_collection=DemoCollection(outside, train.demos, pacing) if demos is not None else None, outside=outside,
        evaluation=PeriodicEvaluation(outside, agent, replay, d, train.eval_every,
                                      fixed_task(train.eval_gap, train.eval_opposite, train.eval_objects)),
        logger=Logger(env, agent, demos, d, train.log_dir, train.max_minutes, schedule.updates_per_iteration,
                      schedule.replay_ratio),
        collect_stream=torch.cuda.Stream(device=device) if train.overlap_collection and device.type == "cuda" else None)


def make_training_env(kind: str, num_envs: int, device: str | None, config) -> VecEnv:
    """The training env: the Newton env (``kind`` sim) or the toy; ``device`` None: CUDA when available."""
    device = default_device(device)
    if kind == "toy":
        from bimanual_newton.toy import ToyEnv

        return ToyEnv(num_envs, device, config)
    from bimanual_newton import make_env

    return make_env(num_envs, device, config)


@dataclass(eq=False)
class Runner:
    """Owns the loop; ``run()`` trains until a limit, SIGINT or SIGTERM, then checkpoints. Built by
    :func:`build_runner`; it only holds its collaborators and the run's progress."""

    config: RunConfig
    env: VecEnv
    agent: SAC
    replay: ReplayBuffer
    distributed: Distributed
    device: torch.device
    generator: torch.Generator
    """Random actions before the first update, and the replay's sampling."""
    curriculum_sync: CurriculumSync | None
    """Under several ranks: sums the ranks' statistics (:class:`~train.distributed.CurriculumSync`)."""
    curriculum_stats: torch.Tensor
    """The statistics the curricula advance on: the env's own window, or under several ranks their sum
    while the env only counts episodes."""
    curriculum_pacing: torch.Tensor
    """The cohort window those statistics belong to (``kernels.curriculum.PACING_*``), likewise."""
    schedule: UpdateSchedule
    slots: LearnerSlots
    stop: StopRule
    demos: ReplayBuffer | None
    """The demo replay (``TrainConfig.demos``; None: none)."""
    demo_collection: DemoCollection | None
    outside: OutsideEnv
    """Where evaluation and demo collection step (``TrainConfig.side_env``)."""
    evaluation: PeriodicEvaluation
    logger: Logger
    collect_stream: torch.cuda.Stream | None = None
    """The side stream the env steps on with ``TrainConfig.overlap_collection`` on CUDA."""
    iteration: int = field(default=0, init=False)
    env_steps: int = field(default=0, init=False)
    train_seconds: float = field(default=0.0, init=False)
    first_losses: dict[str, float] | None = field(default=None, init=False)
    phase_seconds: tuple[float, float | None] | None = field(default=None, init=False)
    """(env, learner) seconds of the last timed iteration (the one before each log); (whole
    iteration, None) when it overlapped them."""
    learned: bool = field(default=False, init=False)
    """Whether this process has run an iteration's updates (a resumed run's replay starts empty)."""
    last_losses: dict[str, torch.Tensor] = field(default_factory=dict, init=False)

    def run(self) -> dict:
        """Train until a limit, SIGINT or SIGTERM, then checkpoint; returns the last logged scalars."""
        cfg, d = self.config.train, self.distributed
        if d.is_main:
            os.makedirs(cfg.log_dir, exist_ok=True)
        previous = {s: signal.signal(s, self.stop.on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        obs = self.reset_env()  # before the clock: the first reset may compile the env's kernels
        d.broadcast_(learner_tensors(self.agent))  # one starting point on every rank (a resume included)
        start = last_log = last_ckpt = time.perf_counter()
        if self.demos is not None:  # a resumed run refills them too; their time is training time
            obs = self.collect_demos(obs)
        base_seconds, log_steps, log_updates = self.train_seconds, self.env_steps, self.agent.updates
        losses, scalars = {}, {}
        try:
            while not self.stop.should_stop(self.iteration, base_seconds + time.perf_counter() - start):
                # Collect and update. The iteration before each log is timed phase by phase (two extra syncs).
                timed = (self.iteration + 1) % cfg.log_every == 0
                t0 = sync_time(self.device) if timed else 0.0
                # Overlap from this run's second learning iteration: the first one captures or compiles the
                # update, and after a resume or --init-from the replay must refill first (warmup_steps).
                if cfg.overlap_collection and self.learned:
                    obs, losses = self.collect_while_learning(obs)
                    if timed:
                        self.phase_seconds = (sync_time(self.device) - t0, None)
                else:
                    for _ in range(cfg.steps_per_iteration):
                        obs = self.collect(obs)
                    t1 = sync_time(self.device) if timed else 0.0
                    if self.replay.added >= cfg.warmup_steps:
                        losses = self.learn()
                    if timed:
                        self.phase_seconds = (t1 - t0, sync_time(self.device) - t1)
                self.iteration += 1
                if self.demos is not None and (cfg.demo_refresh > 0 and self.iteration % cfg.demo_refresh == 0
                                               or cfg.demo_follow and self.demo_collection.curricula_changed()):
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
                if self.iteration % cfg.log_every == 0 or (not d.active and self.stop.limit_reached(self.iteration, self.train_seconds)):
                    dt = max(now - last_log, 1e-9)
                    scalars = self.logger.log(
                        iteration=self.iteration, env_steps=self.env_steps, train_seconds=self.train_seconds,
                        losses=losses, steps_per_s=(self.env_steps - log_steps) / dt,
                        updates_per_s=(self.agent.updates - log_updates) / dt, slots=self.slots.count,
                        phase_seconds=self.phase_seconds, evaluation=self.evaluation.take_scalars())
                    last_log, log_steps, log_updates = now, self.env_steps, self.agent.updates
                    self.stop.check_nonfinite(self.agent.guard, self.iteration)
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
        stream = self.collect_stream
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
        views) and the stochastic policy's action (uniform random until the first update), on the
        slots covering this observation and the replay (:meth:`LearnerSlots.cover`)."""
        tokens, mask = obs.tokens.clone(), obs.object_mask.clone()
        slots = self.slots.cover(mask, self.replay, self.demos)
        if self.agent.updates == 0:
            action = 2.0 * torch.rand(tokens.shape[0], self.env.num_actions, device=self.device, generator=self.generator) - 1.0
        else:
            action = self.agent.act(tokens, mask, slots=slots)
        return tokens, mask, action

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
        plans = self.slots.plans(self.agent, self.replay, demos) if self.agent.config.slot_groups else None
        return self.agent.update(self.replay, self.generator, slots=self.slots.count, demos=demos, plans=plans)

    def learn(self) -> dict[str, torch.Tensor]:
        """The iteration's updates (:meth:`UpdateSchedule.due`); the last one's losses (the previous
        iteration's when none ran)."""
        self.learned = True
        self.slots.forget_counts()  # the replay grew: read its counts again
        for _ in range(self.schedule.due(self.replay)):
            self.last_losses = self.update()
            if self.first_losses is None:
                self.first_losses = {k: float(v) for k, v in self.last_losses.items()}
        return self.last_losses

    def collect_demos(self, obs):
        """Top the demo replay up (:class:`train.demos.DemoCollection`); the next observation
        (:meth:`restart_if_stepped`)."""
        self.demo_collection.collect(self.demos, self.replay)
        return self.restart_if_stepped(obs)

    def reset_env(self):
        """A full reset of the training env; the curricula's cohort restarts with its worlds."""
        obs = self.env.reset()
        if self.curriculum_sync is not None:
            self.curriculum_sync.restart()
        return obs

    def restart_if_stepped(self, obs):
        """After evaluation or demo collection: a fresh start of every training world (the cohort with
        them) when they ran in the training env (:attr:`OutsideEnv.stepped_training_env`: its worlds were
        reset), else the training observation as it was."""
        return self.reset_env() if self.outside.stepped_training_env else obs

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
            "configs": self.config.sections(),
            "replay": "not saved: refilled after a resume",
            "best": self.evaluation.best,
            "provenance": provenance(),
        }

    def save(self, path: str | None = None) -> str:
        """Write the checkpoint atomically (rank 0 only; the others return the path)."""
        path = path or os.path.join(self.config.train.log_dir, CHECKPOINT_NAME)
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
        state = load_learner(self, path, state)
        saved_curriculum = ((state.get("configs") or {}).get("env") or {}).get("curriculum")
        if saved_curriculum is not None and dataclasses.asdict(self.config.env).get("curriculum") == saved_curriculum:
            with torch.no_grad():
                self.env.curriculum.copy_(state["curriculum"])
        return state.get("provenance")

    def load(self, path: str, state: dict | None = None) -> dict:
        """Restore a checkpoint; :class:`~train.checkpoint.CheckpointError` (one line) when the file is
        unreadable or its networks, env kind or symmetry mode differ from this runner's configs.
        Returns the checkpoint's provenance (package versions, commit). ``state``: the checkpoint as
        already read (:func:`~train.checkpoint.read_checkpoint`) and checked (``check_resumable``)."""
        state = load_learner(self, path, state)
        c = state["counters"]
        self.iteration, self.env_steps, self.train_seconds = c["iteration"], c["env_steps"], c["train_seconds"]
        self.evaluation.best = state.get("best")
        with torch.no_grad():
            self.env.curriculum.copy_(state["curriculum"])
            self.curriculum_stats.copy_(state["curriculum_stats"])
            if "curriculum_pacing" in state:  # older checkpoints: a fresh window
                self.curriculum_pacing.copy_(state["curriculum_pacing"])
        if self.demo_collection is not None:
            self.demo_collection.followed()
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


def load_learner(runner: Runner, path: str, state: dict | None = None) -> dict:
    """The checkpoint at ``path`` (``state``: already read and checked; None: read and check it here)
    with its learner loaded into ``runner``'s agent."""
    if state is None:
        state = read_checkpoint(path, runner.device)
        check_resumable(path, state, runner.config.sections())
    runner.agent.load_state_dict(state["agent"])
    runner.stop.skipped_seen = int(runner.agent.guard.skipped)
    return state


def sync_time(device: torch.device) -> float:
    """The clock once ``device`` has finished its queued work."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()
