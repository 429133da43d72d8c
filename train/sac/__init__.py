"""Symmetry-aware SAC (Li et al., ICRA 2023, Alg. 1): the losses, the update, and the CLI.

One update (:meth:`SAC.update`) makes its batch from the replay (:meth:`SAC.make_batch`: sample,
hindsight relabelling, n-step returns) and steps on it (:meth:`SAC.update_batch`) with four pure
functions named after the paper:

- :func:`critic_loss`  Eq. 1, with the (optionally symmetric, Eq. 3) twin critic: Huber of
  ``Q̄_i(s, a) - [r + γ (1 - terminated) (min_j Q̄'_j(s', a') - α log π(a'|s'))]``, a' ~ π(s');
  truncation is not termination, so cut-off episodes still bootstrap;
- :func:`actor_loss`   Eq. 2, with the (optionally shared, Eq. 4) actor: ``α log π(a|s) - min_j Q̄_j(s, a)``;
- :func:`alpha_loss`   automatic entropy tuning towards ``target_entropy`` (a total over the 8
  action dims; log α optionally clamped, as the reference: ``REFERENCE_TARGET_ENTROPY``);
- :func:`soft_update`  Polyak targets.

Every update is guarded (:class:`NonFiniteGuard`): one whose losses, parameters or optimiser
state come out non-finite is undone on the device (no host sync) and counted; the runner stops
the run after ``TrainConfig.max_nonfinite_streak`` of them in a row.

``SACConfig.update_mode="cuda_graph"`` replays the same update from a CUDA graph
(:mod:`train.graphed`); ``compile`` / ``compile_mode`` run the networks through torch.compile.

Run::

    python -m train.sac --help
    python -m train.sac --num-envs 4096 --max-minutes 10 --log-dir runs/sac      # GPU, real env
    python -m train.sac --env toy --device cpu --num-envs 256 --max-minutes 3    # CPU toy task
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from bimanual_newton.config import TaskConfig
from scenes.config import SceneConfig

from ..distributed import Distributed
from ..graphed import GraphedUpdate
from ..networks import NetworkConfig
from ..relabel import RelabelConfig, n_step, relabel
from ..replay import Batch, ReplayBuffer, trim_slots
from ..symmetry import Critic, Policy, build_networks

REFERENCE_TARGET_ENTROPY = math.log(8.0)
"""The authors' reference code: target entropy +ln 8, with log α clamped to ``REFERENCE_LOG_ALPHA_CLAMP``."""
REFERENCE_LOG_ALPHA_CLAMP = (-20.0, 2.0)
UPDATE_MODES = ("auto", "eager", "cuda_graph")
COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")


@dataclass(frozen=True)
class SACConfig:
    """SAC hyperparameters (defaults: the authors' reference code unless a field says otherwise)."""

    lr: float = 4.8e-4
    """Adam learning rate of actor, critic and alpha."""
    batch_size: int = 4096
    """Transitions per update, drawn from the replay (the demo share included)."""
    gamma: float = 0.98
    """Discount factor of the TD target."""
    tau: float = 0.005
    """Polyak weight of the online critic in each target update."""
    huber_delta: float = 1.0
    """Huber loss threshold of the critic (0: plain squared error)."""
    initial_alpha: float = 0.0035
    """Entropy temperature at the start; learned from there towards ``target_entropy``."""
    target_entropy: float = -8.0
    """Target entropy of the whole 8-dim action [nats]: the usual -|A| = -8; the reference +ln 8
    (``REFERENCE_TARGET_ENTROPY``). With the shared actor log π sums both arms' halves, so it is
    the same total."""
    log_alpha_clamp: tuple[float, float] | None = None
    """(low, high) log α is clamped to after each α step (reference (-20, 2)); None: no clamp."""
    n_step: int = 1
    """Critic targets over n env steps of the same episode (rewards recomputed after relabelling)."""
    actor_every: int = 1
    """Actor and alpha step every this many critic steps."""
    grad_clip: float = 0.0
    """Max gradient norm (0: off)."""
    compile: bool = False
    """torch.compile the networks (off on CPU; may change results, FastTD3 notes)."""
    compile_mode: str = "default"
    """torch.compile's mode when ``compile``: default, reduce-overhead (CUDA graphs of its own), ..."""
    update_mode: str = "auto"
    """auto (:func:`resolve_update_mode`: cuda_graph on one CUDA device, else eager), eager, or
    cuda_graph: the update (losses, backward passes, Adam, α, Polyak) captured once per batch layout
    (slot count, or row groups) and replayed (:mod:`train.graphed`; needs a fixed batch size and one process; on the CPU the same
    static-buffer path runs uncaptured)."""
    bf16: bool = False
    """bfloat16 autocast of the forward passes (CUDA only)."""
    tf32: bool = True
    """TF32 matmuls and convolutions on CUDA (torch's process-wide switch, set by the agent)."""
    fused_adam: bool = False
    """Fused Adam kernels (CUDA only)."""
    demo_fraction: float = 0.5
    """With a demo replay (``TrainConfig.demos``): this share of every batch's rows comes from it
    (``round(fraction x batch_size)`` rows exactly), the rest from the online replay."""
    slot_groups: bool = True
    """Each row runs at its own slot count (:func:`slot_plan`): a batch is drawn as groups of rows of
    one slot extent each, whose sizes follow the stored counts in expectation, and the networks run
    once per group on its first slots only (False: every row at the largest extent stored)."""
    slot_group_quanta: int = 16
    """Group sizes are multiples of batch rows / this (fewer distinct batch layouts, each a CUDA graph)."""
    demo_relabel_fraction: float | None = None
    """Share of the demo rows given hindsight goals (None: ``RelabelConfig.fraction``, as the online
    rows). Relabelling an expert's rows trades its successes (terminal rows) for other goals: at 0.8,
    1.9 % of demo rows are terminal before relabelling and 0.4 % after."""

    def __post_init__(self):
        for name, lo, hi in (("lr", 1e-7, 1.0), ("gamma", 0.0, 1.0), ("tau", 0.0, 1.0),
                             ("initial_alpha", 1e-8, 10.0), ("huber_delta", 0.0, 1e6), ("grad_clip", 0.0, 1e6)):
            if not lo <= getattr(self, name) <= hi:
                raise ValueError(f"SACConfig.{name} must be in [{lo}, {hi}], got {getattr(self, name)}")
        if not -100.0 <= self.target_entropy <= 100.0:
            raise ValueError(f"SACConfig.target_entropy must be in [-100, 100] nats, got {self.target_entropy}")
        if self.log_alpha_clamp is not None:
            if not (len(self.log_alpha_clamp) == 2 and self.log_alpha_clamp[0] < self.log_alpha_clamp[1]):
                raise ValueError(f"SACConfig.log_alpha_clamp must be (low, high) with low < high or None, "
                                 f"got {self.log_alpha_clamp}")
            object.__setattr__(self, "log_alpha_clamp", tuple(float(v) for v in self.log_alpha_clamp))  # YAML: a list
        if self.update_mode not in UPDATE_MODES:
            raise ValueError(f"SACConfig.update_mode must be one of {UPDATE_MODES}, got {self.update_mode!r}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"SACConfig.compile_mode must be one of {COMPILE_MODES}, got {self.compile_mode!r}")
        if self.update_mode == "cuda_graph" and self.compile and self.compile_mode == "reduce-overhead":
            raise ValueError("SACConfig.compile_mode 'reduce-overhead' makes CUDA graphs of its own: it cannot run "
                             "inside update_mode 'cuda_graph'")
        if not 0.0 <= self.demo_fraction <= 1.0:
            raise ValueError(f"SACConfig.demo_fraction must be in [0, 1], got {self.demo_fraction}")
        if self.demo_relabel_fraction is not None and not 0.0 <= self.demo_relabel_fraction <= 1.0:
            raise ValueError(f"SACConfig.demo_relabel_fraction must be in [0, 1] or None, got "
                             f"{self.demo_relabel_fraction}")
        for name in ("batch_size", "actor_every", "n_step", "slot_group_quanta"):
            if getattr(self, name) < 1:
                raise ValueError(f"SACConfig.{name} must be >= 1, got {getattr(self, name)}")


def check_one_process(config: SACConfig, distributed: bool):
    """An explicit ``cuda_graph`` update under torchrun is refused (the gradient all-reduce is not captured)."""
    if config.update_mode == "cuda_graph" and distributed:
        raise ValueError("SACConfig.update_mode 'cuda_graph' is for one process; use 'eager' or 'auto' under torchrun")


def resolve_update_mode(config: SACConfig, device: torch.device, distributed: bool) -> tuple[str, str]:
    """(the update mode that runs, why) for ``config.update_mode`` on ``device``, under torchrun or not.

    auto is the fastest exact mode measured (benchmarks/RESULTS.md): the CUDA graph on one CUDA
    device; eager on the CPU (nothing to capture), under torchrun (the gradient all-reduce is not
    captured) and with torch.compile's reduce-overhead mode (graphs of its own)."""
    check_one_process(config, distributed)
    if config.update_mode != "auto":
        return config.update_mode, "asked"
    if device.type != "cuda":
        return "eager", "auto: not on CUDA"
    if distributed:
        return "eager", "auto: torchrun"
    if config.compile and config.compile_mode == "reduce-overhead":
        return "eager", "auto: compile mode reduce-overhead makes CUDA graphs of its own"
    return "cuda_graph", "auto: one CUDA device"


def slot_plan(counts: list[int], rows: int, quanta: int, u: float) -> tuple[tuple[int, int], ...]:
    """((extent, rows), ...) of a batch part of ``rows`` rows drawn by slot extent, from ``counts``
    (stored transitions per extent, index = extent) and a uniform ``u`` in [0, 1).

    The boundaries between groups are the cumulative shares of the stored counts, rounded to a
    multiple of rows / ``quanta`` up or down at random (systematic rounding: floor(x + u)), so each
    group's expected size is exactly its share of ``rows`` and, each group being drawn uniformly
    within its extent, every stored transition is drawn as often, in expectation, as by a uniform
    draw of ``rows`` from them all. Exact when ``quanta`` divides ``rows``; groups of 0 rows are left out."""
    total = sum(counts)
    if total <= 0:  # nothing valid stored: every row at the largest extent (the non-finite guard skips it)
        return ((len(counts) - 1, rows),) if rows else ()
    last = max(i for i, c in enumerate(counts) if c > 0)
    groups, start, cumulative = [], 0, 0
    for extent, count in enumerate(counts):
        if count <= 0:
            continue
        cumulative += count
        end = rows if extent == last else (math.floor(cumulative * quanta / total + u) * rows) // quanta
        if end > start:
            groups.append((extent, end - start))
        start = max(start, end)
    return tuple(groups)


def per_group(net, groups: tuple[tuple[int, int, int], ...] | None, tokens: torch.Tensor, mask: torch.Tensor,
              *rows: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``net(tokens, mask, *rows)`` with each (start, end, slots) group of rows on its first slots
    only, the outputs (a tuple) concatenated in row order; ``groups`` None: one call on every row."""
    if groups is None:
        return net(tokens, mask, *rows)
    outs = [net(tokens[a:b, :k], mask[a:b, :k], *(r[a:b] for r in rows)) for a, b, k in groups]
    return tuple(torch.cat(parts) for parts in zip(*outs))


def td_error_loss(q: torch.Tensor, target: torch.Tensor, huber_delta: float) -> torch.Tensor:
    if huber_delta > 0.0:
        return F.huber_loss(q, target, delta=huber_delta)
    return F.mse_loss(q, target)


def critic_target(batch: Batch, policy: Policy, target_critic: Critic, alpha: torch.Tensor, gamma: float) -> torch.Tensor:
    """(B,) r + γ (1 - terminated) (min_j Q̄'_j(s', a') - α log π(a'|s')), a' ~ π(s'); no gradient."""
    with torch.no_grad():
        next_action, next_log_pi = per_group(policy, batch.groups, batch.next_tokens, batch.mask)
        q1, q2 = per_group(target_critic, batch.groups, batch.next_tokens, batch.mask, next_action)
        next_value = torch.minimum(q1, q2) - alpha * next_log_pi
        discount = gamma if batch.discount is None else batch.discount
        return batch.reward + discount * (1.0 - batch.terminated) * next_value


def critic_loss(batch: Batch, policy: Policy, critic: Critic, target_critic: Critic, alpha: torch.Tensor,
                gamma: float, huber_delta: float) -> tuple[torch.Tensor, dict]:
    """Eq. 1 (with Eq. 3 inside ``critic`` when it is symmetric): loss of both twins."""
    target = critic_target(batch, policy, target_critic, alpha, gamma)
    q1, q2 = per_group(critic, batch.groups, batch.tokens, batch.mask, batch.action)
    loss = td_error_loss(q1, target, huber_delta) + td_error_loss(q2, target, huber_delta)
    return loss, {"q": q1.detach().mean(), "target_q": target.mean()}


def actor_loss(tokens: torch.Tensor, mask: torch.Tensor, policy: Policy, critic: Critic,
               alpha: torch.Tensor, groups: tuple | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 2 (with Eq. 4 inside ``policy`` when it is shared): mean of α log π(a|s) - min_j Q̄_j(s, a).

    Returns the loss and log π (B,) of the sampled actions (for :func:`alpha_loss`); ``groups``:
    the batch's row groups (:func:`per_group`).
    """
    action, log_pi = per_group(policy, groups, tokens, mask)
    q1, q2 = per_group(critic, groups, tokens, mask, action)
    return (alpha * log_pi - torch.minimum(q1, q2)).mean(), log_pi


def alpha_loss(log_alpha: torch.Tensor, log_pi: torch.Tensor, target_entropy: float) -> torch.Tensor:
    """-log α (log π + H_target): raises α while the entropy is below the target."""
    return -(log_alpha * (log_pi.detach() + target_entropy)).mean()


@torch.no_grad()
def soft_update(target: torch.nn.Module, source: torch.nn.Module, tau: float):
    """θ' <- (1 - τ) θ' + τ θ."""
    torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)


class NonFiniteGuard:
    """Undoes an update that produced a non-finite loss, parameter or optimiser value, on the device.

    :meth:`snapshot` copies every learner tensor (networks, target critic, log α, Adam's moments and
    step counts) into one persistent flat buffer before the update; :meth:`settle` afterwards keeps
    the new values where all of them and the losses are finite, else puts the snapshot back (Adam
    state born in this update back to zeros, its fresh value), so a skipped update changes nothing
    but the counters: ``skipped`` (total), ``streak`` (in a row, now) and ``peak`` (the longest
    streak since the runner last reset it). No host sync, so it runs inside a CUDA graph too; a
    handful of multi-tensor ops whatever the networks' size (no per-tensor flatten)."""

    def __init__(self, agent: "SAC"):
        self.agent = agent
        z = lambda: torch.zeros((), dtype=torch.long, device=agent.device)  # noqa: E731
        self.skipped, self.streak, self.peak = z(), z(), z()
        self._ids: list[int] | None = None
        self._before = self._after = None  # flat float32 buffers of every learner value
        self._before_views: list[torch.Tensor] = []
        self._after_views: list[torch.Tensor] = []

    def tensors(self) -> list[torch.Tensor]:
        a = self.agent
        tensors = [*a.policy.parameters(), *a.critic.parameters(), *a.target_critic.parameters(), a.log_alpha]
        for optimizer in (a.actor_optimizer, a.critic_optimizer, a.alpha_optimizer):
            for state in optimizer.state.values():
                tensors += [v for v in state.values() if isinstance(v, torch.Tensor)]
        return tensors

    def _fit(self, tensors: list[torch.Tensor]):
        """Buffers laid out for ``tensors``; a snapshot already taken carries over, tensors new since
        (Adam's state in its first step) start at zero. Runs when the learner's tensors change only."""
        ids = [id(t) for t in tensors]
        if ids == self._ids:
            return
        sizes = [t.numel() for t in tensors]
        device = self.agent.device
        before, after = torch.zeros(sum(sizes), device=device), torch.empty(sum(sizes), device=device)
        before_views = [v.view(t.shape) for v, t in zip(before.split(sizes), tensors)]
        old = dict(zip(self._ids or [], self._before_views))
        with torch.no_grad():
            for i, view in zip(ids, before_views):
                if i in old:
                    view.copy_(old[i])
        self._ids, self._before, self._after, self._before_views = ids, before, after, before_views
        self._after_views = [v.view(t.shape) for v, t in zip(after.split(sizes), tensors)]

    @torch.no_grad()
    def snapshot(self):
        """Copy every learner value into the persistent snapshot buffer (one multi-tensor copy)."""
        tensors = self.tensors()
        self._fit(tensors)
        torch._foreach_copy_(self._before_views, tensors)

    @torch.no_grad()
    def settle(self, losses: list[torch.Tensor]) -> torch.Tensor:
        """Keep the update if every loss and learner value is finite, else restore the snapshot; returns ok."""
        tensors = self.tensors()
        self._fit(tensors)  # the first update made Adam's state: zeros before it
        torch._foreach_copy_(self._after_views, tensors)
        ok = torch.isfinite(torch.stack([loss.detach().float() for loss in losses])).all() & torch.isfinite(self._after).all()
        torch.where(ok, self._after, self._before, out=self._after)
        torch._foreach_copy_(tensors, self._after_views)
        bad = (~ok).long()
        self.streak.add_(1).mul_(bad)
        torch.maximum(self.peak, self.streak, out=self.peak)
        self.skipped.add_(bad)
        return ok


OPTIMIZER_NAMES = ("actor_optimizer", "critic_optimizer", "alpha_optimizer")
"""The learner's optimisers, as attributes of :class:`SAC` and keys of its state dict."""


def concat_batches(first: Batch, second: Batch) -> Batch:
    """The rows of ``first`` then ``second`` as one batch (a field None in both stays None; a part
    whose ``relabelled`` is None had none relabelled; row groups are not kept)."""
    values = {"groups": None}
    for f in dataclasses.fields(Batch):
        if f.name == "groups":
            continue
        a, b = getattr(first, f.name), getattr(second, f.name)
        if f.name == "relabelled" and (a is None) != (b is None):
            none = lambda part: torch.zeros(part.reward.shape[0], dtype=torch.bool, device=part.reward.device)  # noqa: E731
            a, b = (none(first) if a is None else a), (none(second) if b is None else b)
        if (a is None) != (b is None):
            raise ValueError(f"concat_batches: {f.name} is set in one part only")
        values[f.name] = None if a is None else torch.cat((a, b))
    return Batch(**values)


class SAC:
    """Networks, target critic, optimisers and α; :meth:`update` is one step of Alg. 1: a batch from
    the replay (sampled, relabelled, n-step), then one gradient step on it (:meth:`update_batch`).

    Args:
        config: SAC hyperparameters.
        network: Actor and critic, symmetry mode included.
        device: Where the learner lives.
        relabel: Hindsight relabelling of every batch (Sec. IV-C).
        task, scene: The env's reward rule and geometry, which relabelling recomputes rewards and
            draws fresh goals with.
    """

    def __init__(self, config: SACConfig, network: NetworkConfig, device, relabel: RelabelConfig | None = None,
                 task: TaskConfig | None = None, scene: SceneConfig | None = None,
                 distributed: Distributed | None = None):
        self.config, self.network_config = config, network
        self.relabel_config, self.task, self.scene = relabel or RelabelConfig(), task or TaskConfig(), scene or SceneConfig()
        self.demo_relabel_config = (self.relabel_config if config.demo_relabel_fraction is None else
                                    dataclasses.replace(self.relabel_config, fraction=config.demo_relabel_fraction))
        """How the demo rows are relabelled (``SACConfig.demo_relabel_fraction``)."""
        self.device = torch.device(device)
        success_distance = self.task.success_distance if network.phasic else None
        self.policy, self.critic = (m.to(self.device) for m in build_networks(network, success_distance))
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = torch.tensor(float(torch.log(torch.tensor(config.initial_alpha))), device=self.device,
                                      requires_grad=True)
        self.target_entropy = config.target_entropy
        # Fused kernels on CUDA when asked; else the multi-tensor path (fewer small ops, faster on CPU).
        cuda = self.device.type == "cuda"
        if cuda:
            torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = config.tf32
        fused = {"fused": True} if config.fused_adam and cuda else {"foreach": True}
        # Adam's step count on the device: a CUDA graph replays it, and the non-finite guard restores
        # it without a host sync.
        graphed = {"capturable": True} if cuda else {}
        self.actor_optimizer = torch.optim.Adam(self.policy.parameters(), lr=config.lr, **fused, **graphed)
        self.critic_optimizer = torch.optim.Adam(self.critic.parameters(), lr=config.lr, **fused, **graphed)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=config.lr, **graphed)
        self.updates = 0
        self._row_orders: dict[tuple, torch.Tensor] = {}
        """Slot plan -> the row order that puts its groups of one extent together (on the device)."""
        self.guard = NonFiniteGuard(self)
        """Skips (undoes) non-finite updates and counts them."""
        self.distributed = distributed or Distributed()
        """Under ``torchrun``: gradients are averaged over its ranks."""
        self._policy, self._critic, self._target = self.policy, self.critic, self.target_critic
        if config.compile:
            self._policy, self._critic, self._target = (torch.compile(m, mode=config.compile_mode)
                                                        for m in (self.policy, self.critic, self.target_critic))
        self.update_mode, self.update_mode_reason = resolve_update_mode(config, self.device, self.distributed.active)
        """The update mode that runs (``SACConfig.update_mode`` resolved) and why."""
        self._graphed = GraphedUpdate(self) if self.update_mode == "cuda_graph" else None

    def _autocast(self):
        enabled = self.config.bf16 and self.device.type == "cuda"
        # A graph must not keep autocast's cast-weight cache from its capture.
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=enabled,
                              cache_enabled=self._graphed is None)

    @torch.no_grad()
    def act(self, tokens: torch.Tensor, mask: torch.Tensor, deterministic: bool = False,
            slots: int | None = None) -> torch.Tensor:
        """Actions (N, 8) of the policy; ``slots``: run only the first ``slots`` token slots (every
        row's active slots must lie there: :func:`train.replay.slot_extent`; None: all)."""
        if slots is not None and slots < mask.shape[-1]:
            self._check_slots(mask, slots)
            tokens, mask = tokens[:, :slots], mask[:, :slots]
        with self._autocast():
            # A copy: a compiled policy's output buffer may be overwritten by its next replay.
            return self._policy(tokens, mask, deterministic)[0].float().clone()

    def _check_slots(self, mask: torch.Tensor, slots: int):
        """On the CPU (where a host read is cheap) refuse a ``slots`` that would drop an active slot."""
        if self.device.type == "cpu" and bool((mask[:, slots:] > 0.5).any()):
            raise ValueError(f"SAC: a row has an active slot past the first {slots} slots the learner was asked "
                             f"to run; they would be dropped")

    def _step(self, optimizer, loss, params):
        params = list(params)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.distributed.average_gradients(params)  # identical steps on every rank (no-op alone)
        if self.config.grad_clip > 0.0:
            torch.nn.utils.clip_grad_norm_(params, self.config.grad_clip)
        optimizer.step()

    def make_batch(self, replay: ReplayBuffer, generator: torch.Generator | None = None,
                   demos: ReplayBuffer | None = None, plans: tuple | None = None) -> Batch:
        """The batch one update learns from: ``batch_size`` stored transitions, hindsight goals on
        ``relabel.fraction`` of them (rewards recomputed by the env's rule), then n-step returns with
        their ``discount`` γ^k. With ``demos`` (a demo replay), ``demo_rows`` of the rows come from it,
        made by the same rule from their own replay; they follow the online rows. ``plans``: the
        (online, demo) :func:`slot_plan` groups, drawn group by group; the rows then come ordered by
        slot extent, trimmed to the largest, with their row groups (``Batch.groups``). No host sync
        (``replay.filled`` is a host int)."""
        n_demo = self.demo_rows() if demos is not None else 0
        online, demo = plans if plans is not None else (None, None)
        batch = self._part(replay, self.config.batch_size - n_demo, generator, groups=online)
        if n_demo:
            batch = concat_batches(batch, self._part(demos, n_demo, generator, self.demo_relabel_config, demo))
        if plans is None:
            return batch
        return self._by_extent(batch, online + (demo if n_demo else ()))

    def _by_extent(self, batch: Batch, groups: tuple[tuple[int, int], ...]) -> Batch:
        """``batch`` (rows in ``groups`` order, (extent, rows) each) with the rows of one extent
        together, extents ascending, cut to the largest extent and its ``groups`` set."""
        extents = sorted({extent for extent, _ in groups})
        if [extent for extent, _ in groups] != sorted(extent for extent, _ in groups):
            key = tuple(groups)
            if key not in self._row_orders:
                starts = [0]
                for _, rows in groups:
                    starts.append(starts[-1] + rows)
                order = [r for e in extents for i, (x, _) in enumerate(groups) if x == e
                         for r in range(starts[i], starts[i + 1])]
                self._row_orders[key] = torch.tensor(order, device=self.device)
            index = self._row_orders[key]
            batch = dataclasses.replace(batch, **{f.name: getattr(batch, f.name)[index] for f in dataclasses.fields(Batch)
                                                  if isinstance(getattr(batch, f.name), torch.Tensor)})
        row_groups, start = [], 0
        for e in extents:
            end = start + sum(rows for extent, rows in groups if extent == e)
            row_groups.append((start, end, e))
            start = end
        batch = dataclasses.replace(trim_slots(batch, extents[-1]), groups=tuple(row_groups))
        if self.device.type == "cpu":  # a host read is cheap here: refuse a group that would drop an active slot
            for a, b, k in batch.groups:
                self._check_slots(batch.mask[a:b], k)
        return batch

    def demo_rows(self) -> int:
        """Rows of each batch drawn from the demo replay (when there is one)."""
        return round(self.config.demo_fraction * self.config.batch_size)

    def _part(self, replay: ReplayBuffer, rows: int, generator: torch.Generator | None,
              relabel_config: RelabelConfig | None = None, groups: tuple | None = None) -> Batch:
        cfg = self.config
        if groups is not None and sum(n for _, n in groups) != rows:
            raise ValueError(f"SAC: the slot plan {groups} holds {sum(n for _, n in groups)} rows, the part {rows}")
        batch = replay.sample(rows, generator) if groups is None else replay.sample_groups(groups, generator)
        batch = relabel(batch, replay, relabel_config or self.relabel_config, self.task, self.scene, generator)
        return n_step(batch, replay, cfg.n_step, cfg.gamma, self.task)

    def update(self, replay: ReplayBuffer, generator: torch.Generator | None = None,
               slots: int | None = None, demos: ReplayBuffer | None = None,
               plans: tuple | None = None) -> dict[str, torch.Tensor]:
        """One update of Alg. 1 from ``replay`` (and ``demos``): :meth:`make_batch`, then
        :meth:`update_batch` on its first ``slots`` token slots (None: all). Every stored row's active
        slots lie in the first ``replay.slot_extent``, and inactive slots change no output, so any
        ``slots`` at or above it gives the same update (up to float reassociation) for a fraction of
        the work. With ``plans`` (:meth:`make_batch`) each row group runs at its own extent instead."""
        batch = self.make_batch(replay, generator, demos, plans)
        if plans is None and slots is not None and slots < batch.mask.shape[-1]:
            self._check_slots(batch.mask, slots)
            batch = trim_slots(batch, slots)
        return self.update_batch(batch)

    def update_batch(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One critic step (and, every ``actor_every``, actor and α steps) and a target update on ``batch``.

        Returns detached scalar tensors (no host sync here; under ``cuda_graph`` static ones that the
        next update overwrites).
        """
        with_actor = self.updates % self.config.actor_every == 0
        out = self._update(batch, with_actor) if self._graphed is None else self._graphed_update(batch, with_actor)
        self.updates += 1
        return out

    def _graphed_update(self, batch: Batch, with_actor: bool) -> dict[str, torch.Tensor]:
        try:
            return self._graphed(batch, with_actor)
        except RuntimeError as e:  # a capture that fails (a kernel that cannot be captured, memory)
            if self.config.update_mode != "auto":
                raise
            why = str(e).strip().split("\n")[0][:160]
            print(f"warning: the CUDA graph capture failed ({why}); updates run eager from here", flush=True)
            self._graphed, self.update_mode, self.update_mode_reason = None, "eager", "auto: capture failed"
            return self._update(batch, with_actor)

    def _update(self, batch: Batch, with_actor: bool) -> dict[str, torch.Tensor]:
        cfg = self.config
        self.guard.snapshot()
        alpha = self.log_alpha.detach().exp()
        with self._autocast():
            q_loss, info = critic_loss(batch, self._policy, self._critic, self._target, alpha, cfg.gamma, cfg.huber_delta)
        self._step(self.critic_optimizer, q_loss, self.critic.parameters())
        out = {"loss/critic": q_loss.detach(), "q/mean": info["q"], "q/target": info["target_q"], "alpha": alpha}
        if with_actor:
            self.critic.requires_grad_(False)  # the actor's gradient must not touch the critic
            with self._autocast():
                pi_loss, log_pi = actor_loss(batch.tokens, batch.mask, self._policy, self._critic, alpha, batch.groups)
            self.critic.requires_grad_(True)
            self._step(self.actor_optimizer, pi_loss, self.policy.parameters())
            a_loss = alpha_loss(self.log_alpha, log_pi.float(), self.target_entropy)
            self._step(self.alpha_optimizer, a_loss, [self.log_alpha])
            if cfg.log_alpha_clamp is not None:
                with torch.no_grad():
                    self.log_alpha.clamp_(*cfg.log_alpha_clamp)  # in place: no host sync
            out.update({"loss/actor": pi_loss.detach(), "loss/alpha": a_loss.detach(), "entropy": -log_pi.detach().mean()})
        soft_update(self.target_critic, self.critic, cfg.tau)
        losses = [out[k] for k in ("loss/critic", "loss/actor", "loss/alpha") if k in out]
        out["nonfinite/ok"] = self.guard.settle(losses)
        out["nonfinite/skipped"] = self.guard.skipped
        return out

    def state_dict(self) -> dict:
        return {"policy": self.policy.state_dict(), "critic": self.critic.state_dict(),
                "target_critic": self.target_critic.state_dict(), "log_alpha": self.log_alpha.detach().clone(),
                "actor_optimizer": self.actor_optimizer.state_dict(), "critic_optimizer": self.critic_optimizer.state_dict(),
                "alpha_optimizer": self.alpha_optimizer.state_dict(), "updates": self.updates,
                "nonfinite_skipped": int(self.guard.skipped)}

    def load_state_dict(self, state: dict):
        self.policy.load_state_dict(state["policy"])
        self.critic.load_state_dict(state["critic"])
        self.target_critic.load_state_dict(state["target_critic"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        for name in OPTIMIZER_NAMES:
            optimizer = getattr(self, name)
            capturable = [group.get("capturable", False) for group in optimizer.param_groups]
            optimizer.load_state_dict(state[name])
            for group, flag in zip(optimizer.param_groups, capturable):  # a CUDA run's Adam was capturable
                group["capturable"] = flag
        self.updates = int(state["updates"])
        self.guard.skipped.fill_(int(state.get("nonfinite_skipped", 0)))
        if self._graphed is not None:
            self._graphed = GraphedUpdate(self)  # Adam's state tensors are new: capture again
