"""Object-centric Transformer actor and critic (Li et al., ICRA 2023, Sec. IV-B).

One token per object slot, ``[robot (14), object pose (7), goal (3)]`` (``spaces``); the critic's
tokens also carry the action. A linear input layer with ReLU, a stack of pre-LayerNorm
self-attention blocks whose keys are the active slots only (``object_mask``), then a pooling
over active slots only (max for the actor, mean for the critic) and an MLP head. Inactive
slots therefore change no output, and permuting active slots changes none either.

The optional *phasic* mask (the paper's Table I baseline) hides the handover objects (goal on
the other table) from attention and pooling until every local object is at its goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from bimanual_newton.reward import far_objects
from scenes import spaces
from scenes.layout import NUM_ARMS


SYMMETRY_MODES = ("none", "actor", "critic", "both")
ATTENTION_MODES = ("auto", "sdpa", "matmul", "blocked", "broadcast")
CRITIC_TRUNKS = ("twin", "shared")


@dataclass(frozen=True)
class NetworkConfig:
    """The actor and critic: symmetry mode and sizes (defaults: the reference code's unless a field says otherwise)."""

    symmetry: str = "both"
    """none, actor (shared actor, Eq. 4), critic (symmetric critic, Eq. 3) or both."""
    width: int = 256
    """Token width after the input layer and in every attention block."""
    heads: int = 4
    """Attention heads of each Transformer block."""
    layers: int = 3
    """Self-attention blocks."""
    feedforward: int = 512
    """Hidden width of each block's feed-forward layer (the reference's is the width, 256)."""
    head_hidden: int = 256
    """Hidden width of the MLP after pooling."""
    log_std_range: tuple[float, float] = (-5.0, 2.0)
    """Clamp of the actor's log standard deviation."""
    phasic: bool = False
    """Hide handover objects until the local ones are at their goals (Table I 'phasic' baseline)."""
    relative_features: bool = True
    """Append each slot's hand-to-object and object-to-goal vectors to its token (object-centric input)."""
    position_scale: float = 10.0
    """Positions and finger widths enter the networks in units of 1 / this metre (10: decimetres)."""
    attention: str = "auto"
    """How attention is computed: auto (:func:`attention_kind`: on CUDA broadcast up to ``BROADCAST_SLOTS``
    token slots, the softmax by hand up to ``BY_HAND_SLOTS``, fused ``scaled_dot_product_attention``
    above; on the CPU by hand up to ``BY_HAND_SLOTS``; under torch.compile broadcast up to it), sdpa or
    matmul (either one at every size), or blocked (:func:`blocked_attention`: groups of rows as one
    ~128-token product per head, on the tensor cores, no copies of q, k, v; on an H200 faster at 2 slots,
    slower at 8: benchmarks/RESULTS.md), or broadcast (:func:`broadcast_attention`: the scores and the
    weighted sum as broadcast products and sums over q, k, v's views, no batched GEMM and no copy of
    q, k, v). The same function: a speed choice."""
    critic_trunk: str = "twin"
    """twin: the twin critics are two whole Q networks (encoder and head each); shared: one encoder
    feeds both heads (the reference's ``CriticTwin``: half the critic's Transformer arithmetic)."""
    hide_partner: bool = False
    """Human-robot mode (paper Sec. IV-D): the actor sees its partner arm's state as zeros. Applied
    to each of the actor's passes after the mirror map, so in the shared actor's mirrored pass too
    the arm acting is the one that sees (``TaskConfig.hide_partner_arm`` zeroes arm 1 in the env's
    observation instead, before any mirroring: the mirrored pass would see its own arm zeroed)."""

    def __post_init__(self):
        if self.symmetry not in SYMMETRY_MODES:
            raise ValueError(f"NetworkConfig.symmetry must be one of {SYMMETRY_MODES}, got {self.symmetry!r}")
        for name in ("width", "heads", "layers", "feedforward", "head_hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"NetworkConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.critic_trunk not in CRITIC_TRUNKS:
            raise ValueError(f"NetworkConfig.critic_trunk must be one of {CRITIC_TRUNKS}, got {self.critic_trunk!r}")
        if self.attention not in ATTENTION_MODES:
            raise ValueError(f"NetworkConfig.attention must be one of {ATTENTION_MODES}, got {self.attention!r}")
        if self.width % self.heads:
            raise ValueError(f"NetworkConfig.width ({self.width}) must be a multiple of heads ({self.heads})")
        if not self.position_scale > 0.0:
            raise ValueError(f"NetworkConfig.position_scale must be > 0, got {self.position_scale}")
        lo, hi = self.log_std_range
        if not lo < hi:
            raise ValueError(f"NetworkConfig.log_std_range must be (low, high) with low < high, got {(lo, hi)}")


def phasic_mask(tokens: torch.Tensor, mask: torch.Tensor, success_distance: float) -> torch.Tensor:
    """(N, K) mask keeping handover slots only once every local slot's object is at its goal.

    A slot is a handover when its object and goal lie on different tables (x of opposite sign).
    """
    pos, goal = tokens[..., spaces.TOKEN_OBJECT][..., spaces.OBJ_POS], tokens[..., spaces.TOKEN_GOAL]
    handover = (torch.sign(pos[..., 0]) != torch.sign(goal[..., 0])) & (mask > 0.5)
    local_far = far_objects(pos, goal, mask * (~handover).float(), success_distance)
    locals_done = ~local_far.any(-1, keepdim=True)
    return mask * torch.where(handover & ~locals_done, 0.0, 1.0)


class TokenFeatures(nn.Module):
    """Tokens (N, K, 24 [+ extra]) -> network input: positions rescaled and, optionally, each slot's
    hand-to-object (2 x 3) and object-to-goal (3) vectors appended; ``extra`` columns (the critic's
    action) pass unchanged.

    Why: the task turns on centimetre offsets (grasp, 5 cm success) between metre-scale positions; a
    freshly initialised layer sees a 1 cm offset in metres as ~1e-3 and takes thousands of steps to
    scale it up. A fixed function of the token, so the mirror structure (Eq. 3, 4) is untouched.
    """

    def __init__(self, config: NetworkConfig, extra: int = 0):
        super().__init__()
        self.relative = config.relative_features
        s = config.position_scale
        arm = [s] * 3 + [1.0] * 3 + [s]  # TCP position, TCP velocity (m/s), finger width
        scale = arm * NUM_ARMS + [s] * 3 + [1.0] * 4 + [s] * 3 + [1.0] * extra
        self.register_buffer("scale", torch.tensor(scale), persistent=False)
        self.position_scale = s
        self.out_dim = spaces.TOKEN_DIM + extra + (3 * NUM_ARMS + 3 if self.relative else 0)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        x = tokens * self.scale
        if not self.relative:
            return x
        robot = tokens[..., spaces.TOKEN_ROBOT].unflatten(-1, (NUM_ARMS, spaces.ARM_STATE_DIM))
        hands = robot[..., spaces.TCP_POS]
        obj = tokens[..., spaces.TOKEN_OBJECT][..., spaces.OBJ_POS]
        goal = tokens[..., spaces.TOKEN_GOAL]
        rel = torch.cat(((obj.unsqueeze(-2) - hands).flatten(-2), goal - obj), -1)
        return torch.cat((x, self.position_scale * rel), -1)


BY_HAND_SLOTS = 8
"""Up to this many token slots ``auto`` attention is the softmax by hand (or broadcast, below): the
faster one there on an H100 at batch 4096 and on the CPU (benchmarks/RESULTS.md, "The learner")."""
BROADCAST_SLOTS = 3
"""Up to this many slots ``auto`` is :func:`broadcast_attention` on CUDA: inside the CUDA-graph update
on an H200 44.2 vs 27.7 updates/s at 2 slots, 28.7 vs 25.4 at 3, even at 4, slower from 5
(its K x K product grows with K^2); under torch.compile (which fuses each product with its sum)
``auto`` is broadcast up to ``BY_HAND_SLOTS``."""


def attention_kind(mode: str, slots: int, device_type: str) -> str:
    """What computes attention over ``slots`` keys: by_hand, sdpa, blocked or broadcast."""
    if mode == "matmul":
        return "by_hand"
    if mode != "auto":
        return mode
    if slots > BY_HAND_SLOTS:
        return "sdpa"
    if torch.compiler.is_compiling() or (device_type == "cuda" and slots <= BROADCAST_SLOTS):
        return "broadcast"
    return "by_hand"


BLOCK_TOKENS = 128
"""Tokens per group of :func:`blocked_attention` (a tensor-core tile's worth of rows)."""


def block_bias(attend: torch.Tensor, group: int, dtype=torch.float32) -> torch.Tensor:
    """(N / group, group K, group K) additive mask of :func:`blocked_attention`: 0 where query and
    key are slots of the same row and the key may be attended to, -inf elsewhere."""
    n, k = attend.shape
    row = torch.arange(group * k, device=attend.device) // k
    same_row = row[:, None] == row[None, :]
    keys = attend.reshape(n // group, 1, group * k)
    return torch.where(same_row & keys, 0.0, float("-inf")).to(dtype)


def blocked_attention(qkv: torch.Tensor, bias: torch.Tensor, heads: int, out: nn.Linear) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + mask) v and the output projection, with the rows of a batch taken
    ``group`` at a time: the group's tokens (group K of them, ~``BLOCK_TOKENS``) attend as one matrix
    whose off-row blocks ``bias`` sets to -inf, so each head is two large batched GEMMs read straight
    from the qkv layer's output (strided views, no copy), and the heads enter the output projection
    as a sum of products instead of a concatenation. Exactly the per-row attention.

    qkv (N, K, 3W) with N a multiple of ``group`` = bias.shape[1] / K; returns (N, K, W)."""
    n, k, three_w = qkv.shape
    w = three_w // 3
    d = w // heads
    tokens = bias.shape[1]
    grouped = qkv.reshape(n * k // tokens, tokens, three_w)
    y = out.bias.expand(n * k, w)
    for h in range(heads):
        q = grouped[..., h * d:(h + 1) * d]
        key = grouped[..., w + h * d:w + (h + 1) * d]
        v = grouped[..., 2 * w + h * d:2 * w + (h + 1) * d]
        p = torch.baddbmm(bias, q, key.transpose(-2, -1), alpha=d ** -0.5).softmax(-1)
        y = torch.addmm(y, (p @ v).reshape(n * k, d), out.weight[:, h * d:(h + 1) * d].t())
    return y.view(n, k, w)


def attention_group(rows: int, slots: int) -> int:
    """Rows per group of :func:`blocked_attention`: ~``BLOCK_TOKENS`` tokens, dividing ``rows``."""
    group = max(1, BLOCK_TOKENS // slots)
    while rows % group:
        group -= 1
    return group


def broadcast_attention(qkv: torch.Tensor, attend: torch.Tensor, heads: int) -> torch.Tensor:
    """softmax(q k^T / sqrt(d) + mask) v for K <= 8 slots as elementwise products and sums: the
    scores (N, K, K, H) are sum_d q[n, i, h, d] k[n, j, h, d] and the output sum_j p v, read from the
    qkv layer's output through views in its own (N, K, H, d) layout. No tiny per-(row, head) GEMM
    (which cuBLAS runs without the tensor cores) and no permuted copy in or out; under torch.compile
    each product fuses with its sum. The (N, K, K, H, d) product costs K x the memory of q.

    qkv (N, K, 3W); attend (N, K) bool; returns (N, K, W)."""
    n, k, three_w = qkv.shape
    w = three_w // 3
    q, key, v = qkv.view(n, k, 3, heads, w // heads).unbind(2)
    scores = (q.unsqueeze(2) * key.unsqueeze(1)).sum(-1) * (w // heads) ** -0.5  # (N, Kq, Kk, H)
    p = scores.masked_fill(~attend[:, None, :, None], float("-inf")).softmax(2)
    return (p.unsqueeze(-1) * v.unsqueeze(1)).sum(2).view(n, k, w)


class MaskedSelfAttention(nn.Module):
    """Multi-head self-attention whose keys are restricted to active slots."""

    def __init__(self, width: int, heads: int, mode: str = "auto"):
        super().__init__()
        self.heads, self.mode = heads, mode
        self.qkv = nn.Linear(width, 3 * width)
        self.out = nn.Linear(width, width)

    def forward(self, x: torch.Tensor, attend: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, K, W); attend (N, K) bool, True for keys that may be attended to; ``bias``: the
        ``blocked`` mode's mask (:func:`block_bias`), built once for all layers (None: here)."""
        n, k, w = x.shape
        if k == 1:  # softmax over one key (always attendable, see TokenEncoder) is 1: y = v
            return self.out(F.linear(x, self.qkv.weight[2 * w :], self.qkv.bias[2 * w :]))
        kind = attention_kind(self.mode, k, x.device.type)
        if kind == "blocked":
            bias = block_bias(attend, attention_group(n, k), x.dtype) if bias is None else bias
            return blocked_attention(self.qkv(x), bias, self.heads, self.out)
        if kind == "broadcast":
            return self.out(broadcast_attention(self.qkv(x), attend, self.heads))
        q, key, v = self.qkv(x).view(n, k, 3, self.heads, w // self.heads).permute(2, 0, 3, 1, 4)
        if kind == "by_hand":  # the same softmax(q k^T / sqrt(d)) v
            scores = (q @ key.transpose(-2, -1)) * (q.shape[-1] ** -0.5)
            y = scores.masked_fill(~attend[:, None, None, :], float("-inf")).softmax(-1) @ v
        else:
            y = F.scaled_dot_product_attention(q, key, v, attn_mask=attend[:, None, None, :])
        return self.out(y.transpose(1, 2).reshape(n, k, w))


class Block(nn.Module):
    """Pre-LayerNorm Transformer block: x + attn(LN x), then x + FF(LN x)."""

    def __init__(self, width: int, heads: int, feedforward: int, attention: str = "auto"):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.attn = MaskedSelfAttention(width, heads, attention)
        self.ff = nn.Sequential(nn.Linear(width, feedforward), nn.ReLU(), nn.Linear(feedforward, width))

    def forward(self, x: torch.Tensor, attend: torch.Tensor, bias: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), attend, bias)
        return x + self.ff(self.norm2(x))


class TokenEncoder(nn.Module):
    """Tokens (N, K, D) -> pooled features (N, W) over active slots ("max" or "mean")."""

    def __init__(self, in_dim: int, config: NetworkConfig, pool: str, success_distance: float | None = None):
        super().__init__()
        if pool not in ("max", "mean"):
            raise ValueError(f"pool must be 'max' or 'mean', got {pool!r}")
        if config.phasic and success_distance is None:
            raise ValueError("NetworkConfig.phasic needs the task's success_distance")
        self.pool, self.phasic, self.success_distance = pool, config.phasic, success_distance
        self.attention = config.attention
        self.features = TokenFeatures(config, in_dim - spaces.TOKEN_DIM)
        self.embed = nn.Sequential(nn.Linear(self.features.out_dim, config.width), nn.ReLU())
        self.blocks = nn.ModuleList(Block(config.width, config.heads, config.feedforward, config.attention)
                                    for _ in range(config.layers))
        self.norm = nn.LayerNorm(config.width)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        if self.phasic:
            mask = phasic_mask(tokens[..., : spaces.TOKEN_DIM], mask, self.success_distance)
        active = mask > 0.5
        # A world with no active slot (never made by the env) attends everywhere instead of NaN.
        attend = active | ~active.any(-1, keepdim=True)
        x = self.embed(self.features(tokens))
        n, k = attend.shape
        blocked = self.attention == "blocked" and k > 1
        bias = block_bias(attend, attention_group(n, k), x.dtype) if blocked else None
        for block in self.blocks:
            x = block(x, attend, bias)
        x = self.norm(x)
        keep = attend.unsqueeze(-1)
        if self.pool == "max":
            return x.masked_fill(~keep, float("-inf")).amax(1)
        return (x * keep).sum(1) / keep.sum(1).clamp(min=1)


def head_output(head: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
    """An MLP head whose last layer runs in float32 even under bf16 autocast, so Q values (whose bf16
    step near |Q| 32-64 is 0.25, while one step of delay is worth ~0.3), means and log-stds keep full
    precision, and so does everything made from them (twin minimum, target, log pi, the losses)."""
    *hidden, last = head
    for layer in hidden:
        x = layer(x)
    with torch.autocast(x.device.type, enabled=False):
        return last(x.to(last.weight.dtype))  # the layer's own dtype: float32 unless made double


class Actor(nn.Module):
    """Tanh-Gaussian policy over ``action_dim`` actions (8 for both arms, 4 for the shared arm actor)."""

    def __init__(self, config: NetworkConfig, action_dim: int, success_distance: float | None = None):
        super().__init__()
        self.action_dim, self.log_std_range = action_dim, config.log_std_range
        self.encoder = TokenEncoder(spaces.TOKEN_DIM, config, "max", success_distance)
        self.head = nn.Sequential(nn.Linear(config.width, config.head_hidden), nn.ReLU(),
                                  nn.Linear(config.head_hidden, 2 * action_dim))

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Returns the pre-tanh mean and log std, each (N, action_dim)."""
        mean, log_std = head_output(self.head, self.encoder(tokens, mask)).chunk(2, dim=-1)
        return mean, log_std.clamp(*self.log_std_range)


def tanh_gaussian(mean: torch.Tensor, log_std: torch.Tensor, deterministic: bool = False,
                  generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Action tanh(u), u ~ N(mean, exp(log_std)) (or u = mean), and log pi(action) summed over dims (N,)."""
    if deterministic:
        u = mean
    else:
        # randn_like without a generator: torch.compile cannot trace randn(shape, generator=None).
        noise = torch.randn_like(mean) if generator is None else torch.randn(
            mean.shape, device=mean.device, dtype=mean.dtype, generator=generator)
        u = mean + log_std.exp() * noise
    gauss = -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * torch.log(torch.tensor(2 * torch.pi))
    # log(1 - tanh(u)^2) written stably: 2 (log 2 - u - softplus(-2u)).
    correction = 2.0 * (torch.log(torch.tensor(2.0)) - u - F.softplus(-2.0 * u))
    return torch.tanh(u), (gauss - correction).sum(-1)


class QNetwork(nn.Module):
    """Q(s, a, g): tokens with the action appended to every slot, mean-pooled, scalar out (N,)."""

    def __init__(self, config: NetworkConfig, success_distance: float | None = None):
        super().__init__()
        self.encoder = TokenEncoder(spaces.TOKEN_DIM + spaces.ACTION_DIM, config, "mean", success_distance)
        self.head = nn.Sequential(nn.Linear(config.width, config.head_hidden), nn.ReLU(),
                                  nn.Linear(config.head_hidden, 1))

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat((tokens, action.unsqueeze(1).expand(-1, tokens.shape[1], -1)), -1)
        return head_output(self.head, self.encoder(x, mask)).squeeze(-1)


class TwinQ(nn.Module):
    """Two independent Q networks (clipped double Q)."""

    def __init__(self, config: NetworkConfig, success_distance: float | None = None):
        super().__init__()
        self.q1, self.q2 = QNetwork(config, success_distance), QNetwork(config, success_distance)

    def forward(self, tokens, mask, action) -> tuple[torch.Tensor, torch.Tensor]:
        return self.q1(tokens, mask, action), self.q2(tokens, mask, action)


class SharedTrunkTwinQ(nn.Module):
    """Twin Q heads on one shared encoder (``NetworkConfig.critic_trunk="shared"``): the heads are
    separate parameters, so the twins still differ, while the Transformer runs once."""

    def __init__(self, config: NetworkConfig, success_distance: float | None = None):
        super().__init__()
        self.encoder = TokenEncoder(spaces.TOKEN_DIM + spaces.ACTION_DIM, config, "mean", success_distance)
        self.head1, self.head2 = (nn.Sequential(nn.Linear(config.width, config.head_hidden), nn.ReLU(),
                                                nn.Linear(config.head_hidden, 1)) for _ in range(2))

    def forward(self, tokens, mask, action) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat((tokens, action.unsqueeze(1).expand(-1, tokens.shape[1], -1)), -1)
        features = self.encoder(x, mask)
        return head_output(self.head1, features).squeeze(-1), head_output(self.head2, features).squeeze(-1)


def twin_q(config: NetworkConfig, success_distance: float | None = None) -> nn.Module:
    """The twin critics of ``config.critic_trunk``: (tokens, mask, action) -> (q1, q2), each (N,)."""
    return (SharedTrunkTwinQ if config.critic_trunk == "shared" else TwinQ)(config, success_distance)
