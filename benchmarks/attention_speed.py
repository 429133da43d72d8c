"""Masked self-attention over K <= 8 slots: forward + backward time per implementation.

The learner's attention core alone, at the update's shapes: qkv (N, K, 3W) from the qkv layer in,
(N, K, W) into the output projection out, random key masks (at least one key per row), gradients
into qkv. Each candidate is checked against the by-hand softmax (fp32, max abs difference) before
it is timed; a candidate that fails to build reports its error instead of a time. One JSON line
per (candidate, K).

    python -m benchmarks.attention_speed --rows 8192 --slots 2 3 8
"""

from __future__ import annotations

import argparse
import json

import torch

from train import networks


def random_attend(rows: int, slots: int, device) -> torch.Tensor:
    attend = torch.rand(rows, slots, device=device) < 0.7
    attend[:, 0] = True
    return attend


def by_hand(qkv, attend, heads):
    n, k, three_w = qkv.shape
    w = three_w // 3
    q, key, v = qkv.view(n, k, 3, heads, w // heads).permute(2, 0, 3, 1, 4)
    scores = (q @ key.transpose(-2, -1)) * (q.shape[-1] ** -0.5)
    y = scores.masked_fill(~attend[:, None, None, :], float("-inf")).softmax(-1) @ v
    return y.transpose(1, 2).reshape(n, k, w)


PLANS = {}


def flex_plan(n: int, k: int, device):
    """Per (N, K): the key-mask buffer, a score_mod reading it, and the block-diagonal BlockMask."""
    from torch.nn.attention.flex_attention import create_block_mask

    if (n, k) not in PLANS:
        keys = torch.ones(n * k, dtype=torch.bool, device=device)

        def score_mod(score, b, h, q_idx, kv_idx):
            return torch.where(keys[kv_idx], score, float("-inf"))

        def same_row(b, h, q_idx, kv_idx):
            return q_idx // k == kv_idx // k

        PLANS[n, k] = keys, score_mod, create_block_mask(same_row, None, None, n * k, n * k, device=device)
    return PLANS[n, k]


_FLEX = []


def compiled_flex():
    from torch.nn.attention.flex_attention import flex_attention

    if not _FLEX:
        _FLEX.append(torch.compile(flex_attention, dynamic=False) if torch.cuda.is_available() else flex_attention)
    return _FLEX[0]


def candidates(heads: int) -> dict:
    def sdpa(qkv, attend, heads=heads):
        n, k, three_w = qkv.shape
        q, key, v = qkv.view(n, k, 3, heads, three_w // 3 // heads).permute(2, 0, 3, 1, 4)
        y = torch.nn.functional.scaled_dot_product_attention(q, key, v, attn_mask=attend[:, None, None, :])
        return y.transpose(1, 2).reshape(n, k, three_w // 3)

    def broadcast(qkv, attend, heads=heads):
        n, k, three_w = qkv.shape
        w = three_w // 3
        q, key, v = qkv.view(n, k, 3, heads, w // heads).unbind(2)  # (N, K, H, d) views
        scores = (q.unsqueeze(2) * key.unsqueeze(1)).sum(-1) * (w // heads) ** -0.5  # (N, Kq, Kk, H)
        p = scores.masked_fill(~attend[:, None, :, None], float("-inf")).softmax(2)
        return (p.unsqueeze(-1) * v.unsqueeze(1)).sum(2).reshape(n, k, w)

    def flex(qkv, attend, heads=heads):
        n, k, three_w = qkv.shape
        w = three_w // 3
        keys, score_mod, block_mask = flex_plan(n, k, qkv.device)
        keys.copy_(attend.reshape(-1))
        q, key, v = qkv.view(1, n * k, 3, heads, w // heads).permute(2, 0, 3, 1, 4)  # (1, H, NK, d)
        y = compiled_flex()(q, key, v, score_mod=score_mod, block_mask=block_mask)
        return y.transpose(1, 2).reshape(n, k, w)

    found = {"by_hand": lambda qkv, attend: by_hand(qkv, attend, heads), "sdpa": sdpa,
             "flex": flex, "broadcast": broadcast, "broadcast_compiled": torch.compile(broadcast, dynamic=False)}
    if hasattr(networks, "fused_attention"):
        found["fused"] = lambda qkv, attend: networks.fused_attention(qkv, attend, heads)
    return found


def time_ms(fn, qkv, attend, grad, iters: int) -> float:
    def step():
        qkv.grad = None
        fn(qkv, attend).backward(grad)

    for _ in range(3):
        step()
    torch.cuda.synchronize()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for _ in range(iters):
        step()
    end.record()
    torch.cuda.synchronize()
    return start.elapsed_time(end) / iters


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rows", type=int, default=8192)
    p.add_argument("--width", type=int, default=256)
    p.add_argument("--heads", type=int, default=4)
    p.add_argument("--slots", type=int, nargs="+", default=[2, 3, 8])
    p.add_argument("--iters", type=int, default=50)
    p.add_argument("--tf32", default="on", choices=["on", "off"])
    args = p.parse_args(argv)
    torch.backends.cuda.matmul.allow_tf32 = args.tf32 == "on"
    device = torch.device("cuda")
    for k in args.slots:
        torch.manual_seed(0)
        qkv = torch.randn(args.rows, k, 3 * args.width, device=device, requires_grad=True)
        attend = random_attend(args.rows, k, device)
        grad = torch.randn(args.rows, k, args.width, device=device)
        reference = by_hand(qkv.double(), attend, args.heads)
        for name, fn in candidates(args.heads).items():
            row = {"bench": "attention_speed", "candidate": name, "slots": k, "rows": args.rows,
                   "width": args.width, "heads": args.heads, "tf32": args.tf32,
                   "device": torch.cuda.get_device_name()}
            try:
                row["max_abs_diff"] = float((fn(qkv, attend).double() - reference).abs().max())
                row["ms_fwd_bwd"] = round(time_ms(fn, qkv, attend, grad, args.iters), 3)
            except Exception as e:  # one failing candidate must not hide the others
                row["error"] = f"{type(e).__name__}: {e}"[:300]
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
