"""PPO baseline on rsl-rl (rsl-rl-lib 5.5): ``OnPolicyRunner`` on our env with the same sparse reward.

The "what a user would pick instead" baseline for the symmetry-aware SAC (Schulman et al. 2017,
run through the library the ecosystem already uses). rsl-rl's ``OnPolicyRunner`` collects
``num_steps_per_env`` steps of every world and runs its PPO update; this module drives it one
iteration at a time and adds what train.sac has: the same logged names (``metrics.jsonl``, via
:mod:`train.metrics`), atomic resumable checkpoints, wall-clock and iteration limits, and
:func:`load_ppo_policy` for ``train.evaluate``. Networks: rsl-rl's MLPs on the flat policy
observation (actor: Gaussian, the critic sees the same observation); the observation normaliser
is part of the actor's state. Optional dense shaping: :mod:`train.ppo_env` (``--shaping``).

Checkpoint (``checkpoint.pt`` in the log dir, written to a temporary file then ``os.replace``d):
``{"algorithm": "ppo", "configs": {train, ppo, network, shaping, env}, "rsl_rl": actor, critic and
optimiser state (rsl-rl's PPO.save()), "counters", "curriculum", "curriculum_stats", "rng"}``.

Run::

    python -m train.ppo --num-envs 4096 --max-minutes 30 --log-dir runs/ppo          # GPU
    python -m train.ppo --device cpu --num-envs 4 --max-iterations 2 --log-dir runs/ppo_smoke
    python -m train.ppo --resume runs/ppo/checkpoint.pt --max-iterations 2000
    python -c "from train.ppo import load_ppo_policy; p = load_ppo_policy('runs/ppo/checkpoint.pt', 'cuda')"

Every config field is a flag ``--<section>.<field>`` (``--ppo.learning-rate``, ``--env.task.steps-per-object``;
generated from the dataclasses, ``--help`` lists them by section); :data:`ALIASES` are the short
spellings. A YAML ``--config`` has optional sections ``train``, ``ppo``, ``network``, ``shaping`` and
``env`` (:class:`bimanual_newton.EnvConfig`); flags override it. A bad value prints one line naming
the flag, the field, the value and the allowed range, and exits with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.models import MLPModel
from rsl_rl.runners import OnPolicyRunner
from tensordict import TensorDict

from bimanual_newton.cli import ArgumentParser, default_device, one_line_errors
from bimanual_newton.config_flags import add_config_flags, config_values, field_names, merge, plain, typed_flags
from bimanual_newton.config_flags import with_flag as cli_with_flag
from bimanual_newton.config import EnvConfig, config_from_dict
from bimanual_newton.config import _check_range as _check  # the project's range check and message
from bimanual_newton.contract import Observation
from bimanual_newton.vecenv import OBS_GROUPS
from scenes.spaces import ACTION_DIM, policy_dim

from .checkpoint import load_checkpoint_file
from .config import ConfigTree, TrainConfig
from .metrics import MetricsWriter, success_scalars
from .ppo_env import PPOVecEnv, ShapingConfig
from .sac import SACConfig

PROG = "python -m train.ppo"
ALGORITHM = "ppo"
"""The checkpoint's ``"algorithm"`` key (train.sac's checkpoints have none)."""
CHECKPOINT_NAME = "checkpoint.pt"
ACTIVATIONS = ("elu", "relu", "selu", "tanh", "lrelu", "gelu")


@dataclass(frozen=True)
class PPOTrainConfig:
    """The run: scale, limits, logging."""

    num_envs: int = 4096
    """Parallel worlds."""
    device: str | None = TrainConfig.device
    """cpu, cuda, cuda:N; None: CUDA when available (as train.sac's ``TrainConfig.device``)."""
    seed: int = TrainConfig.seed
    """Seeds the env's episodes and torch (network init, action sampling)."""
    max_minutes: float = TrainConfig.max_minutes
    """Stop after this much training wall-clock, counted over resumes (0: no limit)."""
    max_iterations: int = TrainConfig.max_iterations
    """Stop at this iteration count, counted over resumes (0: no limit)."""
    log_dir: str = "runs/ppo"
    """metrics.jsonl, TensorBoard scalars and ``checkpoint.pt``."""
    num_steps_per_env: int = 24
    """Env steps of every world per PPO iteration (rsl-rl's rollout length)."""
    log_every: int = 10
    """Iterations between host reads: progress line, metrics.jsonl."""
    checkpoint_minutes: float = TrainConfig.checkpoint_minutes
    """Minutes between checkpoints (as train.sac's)."""
    random_start: bool = True
    """Start a fresh run's worlds at random episode steps (rsl-rl's ``init_at_random_ep_len``), so
    episodes do not all end together; the cut episodes stay out of the success statistics."""

    def __post_init__(self):
        _check("PPOTrainConfig", "num_envs", self.num_envs, 1, 1 << 20)
        _check("PPOTrainConfig", "num_steps_per_env", self.num_steps_per_env, 1, 10_000)
        _check("PPOTrainConfig", "log_every", self.log_every, 1, 1 << 30)
        for name in ("max_minutes", "max_iterations", "checkpoint_minutes"):
            _check("PPOTrainConfig", name, getattr(self, name), 0, float("inf"))


@dataclass(frozen=True)
class PPOConfig:
    """rsl-rl PPO's hyperparameters (its ``algorithm`` section; defaults: rsl-rl's, gamma train.sac's)."""

    num_learning_epochs: int = 5
    """Passes over each iteration's rollout per update."""
    num_mini_batches: int = 4
    """Mini-batches each pass splits the rollout into."""
    clip_param: float = 0.2
    """Clip range of the policy probability ratio."""
    gamma: float = SACConfig.gamma
    """Discount per env step: train.sac's (``SACConfig.gamma``), so the two compare on one objective."""
    lam: float = 0.95
    """GAE lambda."""
    value_loss_coef: float = 1.0
    """Weight of the value loss."""
    entropy_coef: float = 0.005
    """Weight of the entropy bonus."""
    learning_rate: float = 1e-3
    """Adam learning rate (the start value under the adaptive schedule)."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip."""
    schedule: str = "adaptive"
    """adaptive (learning rate follows desired_kl) or fixed."""
    desired_kl: float = 0.01
    """KL divergence per update the adaptive schedule aims at."""

    def __post_init__(self):
        _check("PPOConfig", "num_learning_epochs", self.num_learning_epochs, 1, 1000)
        _check("PPOConfig", "num_mini_batches", self.num_mini_batches, 1, 1 << 16)
        for name in ("clip_param", "gamma", "lam"):
            _check("PPOConfig", name, getattr(self, name), 0.0, 1.0)
        for name in ("value_loss_coef", "entropy_coef", "max_grad_norm"):
            _check("PPOConfig", name, getattr(self, name), 0.0, 1e6)
        _check("PPOConfig", "learning_rate", self.learning_rate, 1e-8, 1.0)
        _check("PPOConfig", "desired_kl", self.desired_kl, 1e-6, 10.0)
        if self.schedule not in ("adaptive", "fixed"):
            raise ValueError(f"PPOConfig.schedule must be 'adaptive' or 'fixed', got {self.schedule!r}")


@dataclass(frozen=True)
class PPONetworkConfig:
    """rsl-rl MLPs of actor and critic."""

    hidden_dims: tuple[int, ...] = (256, 256, 128)
    """Hidden layer widths of the actor and the critic."""
    activation: str = "elu"
    """Activation of the hidden layers (rsl-rl's names)."""
    init_std: float = 1.0
    """Initial standard deviation of the Gaussian actor (actions are clipped to [-1, 1] by the env)."""
    obs_normalization: bool = True
    """Normalise observations by running statistics (part of the actor's and the critic's state)."""

    def __post_init__(self):
        if not self.hidden_dims or any(not 1 <= d <= 65536 for d in self.hidden_dims):
            raise ValueError(f"PPONetworkConfig.hidden_dims must be 1 or more widths in [1, 65536], got {self.hidden_dims}")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"PPONetworkConfig.activation must be one of {ACTIVATIONS}, got {self.activation!r}")
        _check("PPONetworkConfig", "init_std", self.init_std, 1e-4, 10.0)


SECTIONS = {"train": PPOTrainConfig, "ppo": PPOConfig, "network": PPONetworkConfig, "shaping": ShapingConfig}


@dataclass(frozen=True)
class PPORunConfig(ConfigTree):
    """Every setting of one PPO run; a checkpoint stores its :meth:`~train.config.ConfigTree.sections`."""

    train: PPOTrainConfig = field(default_factory=PPOTrainConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    network: PPONetworkConfig = field(default_factory=PPONetworkConfig)
    shaping: ShapingConfig = field(default_factory=ShapingConfig)
    env: EnvConfig = field(default_factory=EnvConfig)

    @classmethod
    def from_sections(cls, data: dict) -> PPORunConfig:
        """From plain sections (YAML, a checkpoint's); the env's seed defaults to ``train.seed``."""
        sections = {name: config_from_dict(kind, data.get(name) or {}, kind.__name__) for name, kind in SECTIONS.items()}
        return cls(**sections, env=EnvConfig.from_dict({"seed": sections["train"].seed, **(data.get("env") or {})}))


class LoggedPPO(PPO):
    """rsl-rl's PPO, keeping the loss dict of its last update (the runner passes it only to a writer)."""

    last_losses: dict[str, float] = {}

    def update(self) -> dict[str, float]:
        self.last_losses = super().update()
        return self.last_losses


def actor_config(network: PPONetworkConfig) -> dict:
    """rsl-rl's ``actor`` section (MLPModel with a Gaussian head)."""
    return {"class_name": "MLPModel", "hidden_dims": list(network.hidden_dims), "activation": network.activation,
            "obs_normalization": network.obs_normalization,
            "distribution_cfg": {"class_name": "GaussianDistribution", "init_std": network.init_std}}


def rsl_rl_config(train: PPOTrainConfig, ppo: PPOConfig, network: PPONetworkConfig) -> dict:
    """The ``train_cfg`` dict of ``OnPolicyRunner`` (rsl-rl 5.5 keys)."""
    critic = {k: v for k, v in actor_config(network).items() if k != "distribution_cfg"}
    return {
        "num_steps_per_env": train.num_steps_per_env,
        "save_interval": 1 << 30,  # this module writes the checkpoints
        "obs_groups": {"actor": ["policy"], "critic": ["critic"]},
        "algorithm": {"class_name": LoggedPPO, **dataclasses.asdict(ppo)},
        "actor": actor_config(network),
        "critic": critic,
    }


def observation_dict(policy: torch.Tensor) -> TensorDict:
    """The observation groups rsl-rl's models read (:data:`bimanual_newton.vecenv.OBS_GROUPS`)."""
    return TensorDict({group: policy for group in OBS_GROUPS}, batch_size=[policy.shape[0]], device=policy.device)


class PPOTrainer:
    """rsl-rl's ``OnPolicyRunner`` one iteration at a time, with our logging, limits and checkpoints."""

    def __init__(self, config: PPORunConfig):
        self.config = config
        self.train = config.train
        torch.manual_seed(self.train.seed)
        device = default_device(self.train.device)
        from bimanual_newton import make_env

        self.env = make_env(self.train.num_envs, device, config.env)
        self.vec_env = PPOVecEnv(self.env, config.shaping)
        self.device = self.env.torch_device
        self.runner = OnPolicyRunner(self.vec_env, rsl_rl_config(self.train, config.ppo, config.network),
                                     log_dir=None, device=str(self.device))
        self.writer = MetricsWriter(self.train.log_dir)
        self.iteration = self.env_steps = 0
        self.train_seconds = 0.0
        self._stop = False

    # --- loop -------------------------------------------------------------------------
    def run(self) -> dict:
        """Train until a limit, SIGINT or SIGTERM; checkpoint; return the last logged scalars."""
        cfg, steps_per_iteration = self.train, self.train.num_envs * self.train.num_steps_per_env
        previous = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        random_start = cfg.random_start and self.iteration == 0
        start = last_log = last_ckpt = time.perf_counter()
        base_seconds, log_steps, scalars = self.train_seconds, self.env_steps, {}
        self.env.clear_episode_stats()
        try:
            while not self._stop and not self._limit_reached(self.train_seconds):
                self.runner.current_learning_iteration = self.iteration
                self.runner.learn(1, init_at_random_ep_len=random_start)
                random_start = False
                self.iteration += 1
                self.env_steps += steps_per_iteration
                now = time.perf_counter()
                self.train_seconds = base_seconds + now - start
                if self.iteration % cfg.log_every == 0 or self._limit_reached(self.train_seconds):
                    scalars = self.log((self.env_steps - log_steps) / max(now - last_log, 1e-9))
                    last_log, log_steps = now, self.env_steps
                if cfg.checkpoint_minutes > 0 and now - last_ckpt > 60 * cfg.checkpoint_minutes:
                    self.save()
                    last_ckpt = now
        finally:
            self.save()
            self.writer.close()
            for s, handler in previous.items():
                signal.signal(s, handler)
        return scalars

    def _on_signal(self, signum, frame):
        self._stop = True  # finish the iteration, then checkpoint and exit

    def _limit_reached(self, seconds: float) -> bool:
        cfg = self.train
        return ((cfg.max_iterations > 0 and self.iteration >= cfg.max_iterations)
                or (cfg.max_minutes > 0 and seconds >= 60 * cfg.max_minutes))

    def log(self, steps_per_s: float) -> dict:
        """Scalars since the last log (names as train.sac's), to metrics.jsonl and one progress line."""
        alg = self.runner.alg
        scalars = success_scalars(self.env.episode_stats.clone())
        self.env.clear_episode_stats()
        cur = self.env.curriculum_values
        scalars.update({f"curriculum/{key}": value for key, value in cur.items()})
        scalars.update({f"loss/{key}": float(value) for key, value in alg.last_losses.items()})
        scalars.update({"ppo/learning_rate": float(alg.learning_rate),
                        "ppo/action_std": float(alg.get_policy().output_std.detach().mean()),
                        "reward/mean_per_step": self.vec_env.take_mean_reward(),
                        "perf/env_steps_per_s": steps_per_s, "time/train_seconds": self.train_seconds})
        self.writer.write(self.env_steps, scalars)
        eta = ""
        if self.train.max_minutes > 0:
            left = max(60 * self.train.max_minutes - self.train_seconds, 0)
            eta = f" | ETA {int(left // 60)}:{int(left % 60):02d}"
        episodes = int(sum(v for k, v in scalars.items() if k.startswith("episodes/")))
        print(f"it {self.iteration} | steps {self.env_steps:,} | {steps_per_s:,.0f} steps/s"
              f" | success {scalars['success/all']:.3f} ({episodes} ep) | reward {scalars['reward/mean_per_step']:.3f}"
              f" | gap {cur['table_gap']:.2f} opp {cur['opposite_goal_prob']:.2f} obj {cur['object_count']:.2f}"
              f" | std {scalars['ppo/action_std']:.3f} lr {scalars['ppo/learning_rate']:.1e}{eta}", flush=True)
        return scalars

    # --- checkpoints --------------------------------------------------------------------
    def state_dict(self) -> dict:
        cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
        return {
            "algorithm": ALGORITHM,
            "configs": self.config.sections(),
            "rsl_rl": self.runner.alg.save(),
            "counters": {"iteration": self.iteration, "env_steps": self.env_steps, "train_seconds": self.train_seconds},
            "curriculum": self.env.curriculum.detach().cpu().clone(),
            "curriculum_stats": self.env.curriculum_stats.detach().cpu().clone(),
            "rng": {"torch": torch.get_rng_state(), "cuda": cuda},
        }

    def save(self, path: str | None = None) -> str:
        """Write the checkpoint atomically (temporary file, then ``os.replace``)."""
        path = path or os.path.join(self.train.log_dir, CHECKPOINT_NAME)
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        tmp = f"{path}.tmp"
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)  # a crash mid-write never leaves a half checkpoint
        return path

    def load(self, path: str, state: dict | None = None):
        """Continue from a checkpoint (``state``: it, already read by :func:`read_ppo_checkpoint`):
        networks, optimiser, learning rate, curriculum, counters, RNG."""
        state = state if state is not None else read_ppo_checkpoint(path, self.device)
        self.runner.alg.load(state["rsl_rl"], None, strict=True)
        c = state["counters"]
        self.iteration, self.env_steps, self.train_seconds = c["iteration"], c["env_steps"], c["train_seconds"]
        with torch.no_grad():
            self.env.curriculum.copy_(state["curriculum"])
            self.env.curriculum_stats.copy_(state["curriculum_stats"])
        torch.set_rng_state(state["rng"]["torch"].cpu())
        if state["rng"]["cuda"] is not None and torch.cuda.is_available():
            torch.cuda.set_rng_state_all([s.cpu() for s in state["rng"]["cuda"]])


def read_ppo_checkpoint(path: str, device="cpu") -> dict:
    """A train.ppo checkpoint read safely (:func:`train.checkpoint.load_checkpoint_file`); ValueError
    (one line) for one of another algorithm."""
    return checked_ppo_state(load_checkpoint_file(path, device), path)


def checked_ppo_state(state: dict, path: str) -> dict:
    """``state``, or ValueError (one line) when it is no train.ppo checkpoint."""
    if state.get("algorithm") != ALGORITHM:
        raise ValueError(f"{path} is not a train.ppo checkpoint (algorithm {state.get('algorithm')!r})")
    return state


def load_ppo_policy(path: str, device: str | torch.device = "cpu") -> Callable[[Observation], torch.Tensor]:
    """A train.ppo checkpoint's actor as ``policy(obs) -> (N, 8)`` actions in [-1, 1].

    Deterministic: the Gaussian's mean (after the stored observation normaliser), clipped to
    [-1, 1] as the env clips. Rebuilt from the checkpoint's configs, so it needs no trainer."""
    return ppo_policy_from_state(load_checkpoint_file(path, device), device, path)


def ppo_policy_from_state(state: dict, device: str | torch.device = "cpu",
                          path: str = "checkpoint") -> Callable[[Observation], torch.Tensor]:
    """:func:`load_ppo_policy` of a checkpoint already read (``path`` names it in errors)."""
    saved = PPORunConfig.from_sections(checked_ppo_state(state, path)["configs"])
    k = saved.env.scene.max_objects
    cfg = actor_config(saved.network)
    cfg.pop("class_name")
    example = observation_dict(torch.zeros(1, policy_dim(k), device=device))
    actor = MLPModel(example, {"actor": ["policy"], "critic": ["critic"]}, "actor", ACTION_DIM, **cfg).to(device)
    actor.load_state_dict(state["rsl_rl"]["actor_state_dict"])
    actor.eval()

    @torch.no_grad()
    def act(obs: Observation) -> torch.Tensor:
        return actor(observation_dict(obs.policy.to(device))).clamp(-1.0, 1.0)

    act.actor = actor
    return act


# --- command line ------------------------------------------------------------------------
ALIASES = {  # short flag: the field it sets (the same flag as --<section>.<field>)
    "--num-envs": "train.num_envs", "--device": "train.device", "--seed": "train.seed",
    "--max-minutes": "train.max_minutes", "--max-iterations": "train.max_iterations", "--log-dir": "train.log_dir",
    "--steps-per-env": "train.num_steps_per_env", "--log-every": "train.log_every",
    "--checkpoint-minutes": "train.checkpoint_minutes", "--shaping": "shaping.enabled",
}
SWITCHES = ("--shaping",)
"""Aliases of bool fields that take no value (store_true: on)."""


def parse_args(argv=None) -> argparse.Namespace:
    """Every config field as ``--<section>.<field>`` (:func:`bimanual_newton.config_flags.add_config_flags`),
    the :data:`ALIASES`, ``--resume`` and ``--config``."""
    p = ArgumentParser(prog=PROG, description=plain(__doc__.split("\n")[0]))
    p.add_argument("--resume", metavar="PATH", help="continue from a train.ppo checkpoint")
    p.add_argument("--config", metavar="YAML", help=f"sections {', '.join([*SECTIONS, 'env'])}")
    add_config_flags(p, {**SECTIONS, "env": EnvConfig}, ALIASES, SWITCHES)
    return p.parse_args(argv)


def load_config(args: argparse.Namespace) -> PPORunConfig:
    """The run's settings: the YAML with the flags over it (flags win)."""
    data = {}
    if args.config:
        import yaml

        with open(args.config) as f:
            data = yaml.safe_load(f) or {}
        unknown = sorted(set(data) - set(SECTIONS) - {"env"})
        if unknown:
            raise ValueError(f"unknown config sections {unknown}; known: {sorted(SECTIONS) + ['env']}")
    return PPORunConfig.from_sections(merge(data, config_values(args)))


def with_flag(message: str, args: argparse.Namespace) -> str:
    """A config error prefixed with the flag of the field it names (the one typed, else the alias)."""
    flags = {dest: flag for flag, dest in ALIASES.items()}
    return cli_with_flag(message, field_names({**SECTIONS, "env": EnvConfig}), flags, typed_flags(args))


def main(argv=None) -> PPOTrainer:
    args = parse_args(argv)
    with one_line_errors(PROG):
        try:
            config = load_config(args)
            resume = read_ppo_checkpoint(args.resume) if args.resume else None  # before the env is built
        except (ValueError, TypeError) as e:
            raise type(e)(with_flag(str(e), args)) from None
    trainer = PPOTrainer(config)
    if args.resume:
        trainer.load(args.resume, resume)
        print(f"resumed {args.resume} at iteration {trainer.iteration}, {trainer.env_steps:,} env steps", flush=True)
    trainer.run()
    print(f"checkpoint {os.path.join(trainer.train.log_dir, CHECKPOINT_NAME)} at iteration {trainer.iteration}",
          flush=True)
    return trainer


if __name__ == "__main__":
    main()
