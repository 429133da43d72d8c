"""Data-parallel training over the GPUs of one host with torch.distributed (``torchrun``).

Each process (rank) simulates its own worlds on its own device and keeps its own replay; after
every backward pass the gradients are averaged over the ranks (one flat all-reduce per
optimiser step), so the networks stay identical; success and curriculum statistics are summed
over the ranks, so every rank's curricula advance together; only rank 0 writes logs and
checkpoints. A checkpoint holds no rank-specific state beyond rank 0's RNG, so it resumes at
any world size.

    torchrun --nproc-per-node 2 -m train.sac --num-envs 4096     # 2 GPUs, 8192 worlds in all

NCCL for CUDA devices, gloo for CPU (the tests). NVLink multicast stays off (``NCCL_NVLS_ENABLE=0``,
``TORCH_SYMM_MEM_DISABLE_MULTICAST=1``) unless the caller set them.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from bimanual_newton.cli import default_device
from scenes.layout import PACING, PACING_COUNTED


@dataclass(frozen=True)
class Distributed:
    """This process's place in the job; ``world_size == 1`` is a plain single-process run."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        """Rank 0: the one that prints, logs and checkpoints."""
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world_size > 1

    # --- collectives (no-ops in a single process) --------------------------------------
    def average_gradients(self, params):
        """Replace each parameter's gradient by its mean over the ranks (one flat all-reduce)."""
        if not self.active:
            return
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        dist.all_reduce(flat)
        flat /= self.world_size
        offset = 0
        for g in grads:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()

    def sum_(self, tensor: torch.Tensor) -> torch.Tensor:
        """All-reduce ``tensor`` in place (sum over ranks) and return it."""
        if self.active:
            dist.all_reduce(tensor)
        return tensor

    def broadcast_(self, tensors) -> None:
        """Overwrite each tensor with rank 0's copy."""
        if self.active:
            with torch.no_grad():  # parameters are leaves that require grad
                for t in tensors:
                    dist.broadcast(t, src=0)

    def agree(self, flag: bool, device) -> bool:
        """Rank 0's ``flag`` on every rank (a host sync: call it at logging points only)."""
        if not self.active:
            return flag
        t = torch.tensor([1.0 if flag else 0.0], device=device)
        dist.broadcast(t, src=0)
        return bool(t.item() > 0.5)


def learner_tensors(agent) -> list[torch.Tensor]:
    """The SAC learner's tensors that every rank must start from equal (a resume included): the
    networks, the target critic and log α (the optimisers follow from the averaged gradients)."""
    return [*agent.policy.parameters(), *agent.critic.parameters(), *agent.target_critic.parameters(),
            agent.log_alpha.data]


class CurriculumSync:
    """The curricula of several ranks advancing together: each rank's env only counts its episodes
    (``advance_curriculum_in_step`` off); after every env step :meth:`sync` adds every rank's new
    cohort episodes to :attr:`stats` and :attr:`pacing`, advances the curricula on those sums, the
    same on every rank, and hands the window's state back to each env (whose resets admit by it)."""

    def __init__(self, env, distributed: Distributed):
        self.env, self.distributed = env, distributed
        env.advance_curriculum_in_step = False
        self.stats = torch.zeros_like(env.curriculum_stats)
        """The statistics the curricula advance on: every rank's episodes summed (checkpointed)."""
        self.pacing = env.curriculum_pacing.clone()
        """The cohort window on those sums: counts summed over the ranks, the rule's state shared."""
        self._counts = [PACING[name] for name in PACING_COUNTED]
        self._state = [slot for slot in PACING.values() if slot not in self._counts]  # the rule's own slots
        self.restart()

    def restart(self):
        """A new window for every rank (after each rank's env restarted its cohort, e.g. at a full reset)."""
        self.stats.zero_()
        self.pacing.copy_(self.env.curriculum_pacing)
        self._counted = self.env.curriculum_stats.clone()  # the env's counts at the last sync
        self._counted_pacing = self.env.curriculum_pacing.clone()

    def sync(self):
        local, pacing = self.env.curriculum_stats, self.env.curriculum_pacing
        new = torch.cat([(local - self._counted).reshape(-1), (pacing - self._counted_pacing)[self._counts]])
        self.distributed.sum_(new)
        self.stats += new[: local.numel()].view_as(local)
        self.pacing[self._counts] += new[local.numel():]
        self._counted.copy_(local)
        self.env.advance_curriculum(self.stats, self.pacing)
        pacing[self._state] = self.pacing[self._state]
        self._counted_pacing.copy_(pacing)


def torchrun_world_size() -> int:
    """The job size ``torchrun`` put in the environment (WORLD_SIZE; 1: not under torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def init_distributed(device: str | None) -> tuple[Distributed, str | None]:
    """Join the ``torchrun`` job named by the environment (RANK, WORLD_SIZE, LOCAL_RANK), if any.

    Returns the rank info and the device this rank uses: ``cuda:LOCAL_RANK`` for CUDA runs,
    the given device otherwise.
    """
    world_size = torchrun_world_size()
    if world_size <= 1:
        return Distributed(), device
    rank, local_rank = int(os.environ["RANK"]), int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = default_device(device).startswith("cuda")
    if use_cuda:
        os.environ.setdefault("NCCL_NVLS_ENABLE", "0")
        os.environ.setdefault("TORCH_SYMM_MEM_DISABLE_MULTICAST", "1")
        if torch.cuda.device_count() <= local_rank:
            raise RuntimeError(f"LOCAL_RANK {local_rank} needs {local_rank + 1} CUDA devices, "
                               f"{torch.cuda.device_count()} visible")
        torch.cuda.set_device(local_rank)
        device = f"cuda:{local_rank}"
    if not dist.is_initialized():
        dist.init_process_group("nccl" if use_cuda else "gloo", rank=rank, world_size=world_size)
    return Distributed(rank, world_size, local_rank), device


def shutdown_distributed():
    if dist.is_initialized():
        dist.destroy_process_group()
