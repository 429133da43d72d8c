"""The SAC update replayed from a CUDA graph (``SACConfig.update_mode="cuda_graph"``).

An eager update launches some hundreds of small kernels (three Transformer passes forward and
back, three Adam steps, Polyak) and at batch 4096 the launches, not the arithmetic, bound it.
Captured once into a :class:`torch.cuda.CUDAGraph`, one replay launches them all. A graph reads
and writes fixed addresses, so every update first copies its batch into static tensors (the
sampling, relabelling and n-step returns stay eager before it: they draw from the runner's own
generator and have no host sync); the returned losses are static tensors too, overwritten by the
next update. Adam runs with ``capturable=True`` (its step count on the device).

Capture follows torch's recipe: a few warm-up updates on a side stream (cuBLAS handles, Adam's
state), then the capture. The warm-up must not train, so every learner tensor it changed is put
back in place afterwards (a fresh Adam state back to zero), and so is the CUDA RNG.

The learner runs only the token slots in use (``SAC.update``'s ``slots``, or each row group at its
own: ``SACConfig.slot_groups``), so the batch's layout changes as the object curriculum climbs: one
set of static tensors and graphs per layout (slot count, or row groups), captured the first time it
comes, all in one memory pool (they never run at once).

On the CPU the same static-buffer path runs uncaptured, so a CPU test checks it against eager.
"""

from __future__ import annotations

from dataclasses import fields

import torch

from .replay import Batch

STATIC_FIELDS = ("tokens", "next_tokens", "mask", "action", "reward", "terminated", "discount")
"""The batch fields an update reads; the others (row, world, gap, ...) stay behind."""
WARMUP_UPDATES = 3


def layout(batch: Batch) -> int | tuple:
    """What a graph is captured for: the batch's row groups, or its slot count when it has none."""
    return batch.groups if batch.groups is not None else batch.mask.shape[-1]


class GraphedUpdate:
    """``agent``'s update on static batch tensors, replayed from one CUDA graph per (slot count,
    actor/no-actor step)."""

    def __init__(self, agent):
        self.agent = agent
        self.static: dict[int | tuple, Batch] = {}
        """Batch layout (slot count, or the row groups of a slot plan) -> the static batch its graphs read."""
        self.graphs: dict[tuple[int | tuple, bool], tuple[torch.cuda.CUDAGraph, dict]] = {}
        self.pool = None

    def __call__(self, batch: Batch, with_actor: bool) -> dict[str, torch.Tensor]:
        static = self.copy_in(batch)
        if self.agent.device.type != "cuda":
            return self.agent._update(static, with_actor)
        key = (layout(static), with_actor)
        if key not in self.graphs:
            self.graphs[key] = self.capture(static, with_actor)
        graph, out = self.graphs[key]
        graph.replay()
        return out

    def copy_in(self, batch: Batch) -> Batch:
        """Copy ``batch`` into the static tensors of its layout (made on its first call); discount None is γ."""
        discount = batch.discount if batch.discount is not None else torch.full_like(batch.reward, self.agent.config.gamma)
        values = {name: getattr(batch, name) for name in STATIC_FIELDS if name != "discount"} | {"discount": discount}
        key = layout(batch)
        if key not in self.static:
            rest = {f.name: None for f in fields(Batch) if f.name not in STATIC_FIELDS}
            self.static[key] = Batch(**{name: v.detach().clone() for name, v in values.items()},
                                     **{**rest, "truncated": torch.zeros_like(batch.reward), "groups": batch.groups})
            return self.static[key]
        static = self.static[key]
        for name, value in values.items():
            target = getattr(static, name)
            if target.shape != value.shape:
                raise ValueError(f"SACConfig.update_mode 'cuda_graph' needs one batch shape: {name} was captured as "
                                 f"{tuple(target.shape)}, got {tuple(value.shape)}")
            target.copy_(value)
        return static

    def learner_tensors(self) -> list[torch.Tensor]:
        guard = self.agent.guard  # networks, target, log alpha, Adam's state, the guard's counters
        return [*guard.tensors(), guard.skipped, guard.streak, guard.peak]

    def capture(self, static: Batch, with_actor: bool):
        a = self.agent
        device = a.device
        before = {id(t): t.detach().clone() for t in self.learner_tensors()}
        rng = torch.cuda.get_rng_state(device)
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            for _ in range(WARMUP_UPDATES):
                a._update(static, with_actor)
        torch.cuda.current_stream(device).wait_stream(side)
        with torch.no_grad():  # undo the warm-up: values back in place (addresses are what the graph keeps)
            for t in self.learner_tensors():
                t.copy_(before[id(t)]) if id(t) in before else t.zero_()  # Adam state born in the warm-up
        torch.cuda.set_rng_state(rng, device)
        graph = torch.cuda.CUDAGraph()
        if self.pool is None:
            self.pool = torch.cuda.graph_pool_handle()
        with torch.cuda.graph(graph, pool=self.pool):
            out = a._update(static, with_actor)
        return graph, out
