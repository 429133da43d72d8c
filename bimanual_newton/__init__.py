"""bimanual-newton: GPU simulation and learning for bimanual Panda handover and rearrangement.

Public API::

    from bimanual_newton import EnvConfig, make_env
    env = make_env(num_envs=4096, device="cuda")
    obs = env.reset()
    obs, reward, terminated, truncated, info = env.step(actions)
"""

from .arm_ik import ArmIK, IKConfig
from .config import ActionConfig, CurriculumConfig, EnvConfig, TaskConfig
from .env import BimanualEnv, Observation, make_env
from .expert import ExpertConfig, ScriptedExpert
from .sim import SimConfig, Simulation, resolve_device
from .vecenv import RslRlVecEnv

__all__ = [
    "ActionConfig",
    "ArmIK",
    "BimanualEnv",
    "CurriculumConfig",
    "EnvConfig",
    "ExpertConfig",
    "IKConfig",
    "Observation",
    "RslRlVecEnv",
    "ScriptedExpert",
    "SimConfig",
    "Simulation",
    "TaskConfig",
    "make_env",
    "resolve_device",
]
